"""The Ray executor against a local Ray instance (skipped, with the reason, without Ray)."""

import numpy as np
import pytest

from sbi_grasp.data.generate import SimulationConfig, load_dataset, simulate

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'sbi-grasp[ray]')")

CFG = SimulationConfig(scenes=2, grasps_per_scene=8, seed=5, scenes_per_shard=1,
                       occupancy_uniform=64, occupancy_surface=64, n_objects=2)


@pytest.mark.slow
def test_ray_equals_serial(tmp_path):
    from sbi_grasp.data.executors import RayExecutor

    serial = tmp_path / "serial"
    simulate(CFG, serial, progress=False)
    try:
        simulate(CFG, tmp_path / "ray", executor=RayExecutor("local", workers=2), progress=False)
    finally:
        ray.shutdown()
    a, b = load_dataset(serial), load_dataset(tmp_path / "ray")
    for k in a:
        if k != "reasons":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_no_cluster_fails_fast_and_leaves_no_manifest(tmp_path):
    import socket
    import time

    from sbi_grasp.data.executors import RayExecutor

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match="no Ray cluster answers"):
        simulate(CFG, tmp_path, executor=RayExecutor(f"127.0.0.1:{port}"), progress=False)
    assert time.perf_counter() - t0 < 30  # Ray alone retries for minutes
    assert not (tmp_path / "dataset.json").exists()
