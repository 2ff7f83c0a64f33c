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
