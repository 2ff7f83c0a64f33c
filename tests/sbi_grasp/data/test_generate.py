"""Dataset jobs: determinism, resumption after a kill, workers equal a serial run."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sbi_grasp.data.executors import ProcessExecutor
from sbi_grasp.data.generate import (
    DatasetMismatchError,
    SceneSimulator,
    SimulationConfig,
    load_dataset,
    simulate,
)
from sbi_grasp.data.shards import shard_path
from sbi_grasp.perception import EmptyCloudError

CFG = SimulationConfig(scenes=4, grasps_per_scene=24, seed=3, scenes_per_shard=2,
                       occupancy_uniform=256, occupancy_surface=256, n_objects=3)


def _equal(a, b):
    for k in a:
        if k == "reasons":
            assert a[k] == b[k]
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref")
    simulate(CFG, root, progress=False)
    return load_dataset(root)


def test_schema_and_content(reference):
    n, m = CFG.scenes, CFG.grasps_per_scene
    assert reference["points"].shape == (n, 2048, 3)
    assert reference["grasps"].shape == (n, m, 7)
    assert reference["success"].shape == reference["reason"].shape == (n, m)
    assert reference["occ_points"].shape == (n, 512, 3)
    assert reference["occ_labels"].any() and not reference["occ_labels"].all()
    np.testing.assert_array_equal(reference["scene_index"], np.arange(n))
    z = json.loads(reference["latent"][0])
    assert 1 <= len(z["object_names"]) <= 3 and 1 <= z["lateral_friction"] <= 2
    # successes are exactly the grasps whose reason is "success"
    np.testing.assert_array_equal(reference["success"], reference["reason"] == 0)


def test_same_seed_same_scene_and_outcomes(reference):
    sim = SceneSimulator(CFG)
    try:
        again = sim.simulate_scene(2)
    finally:
        sim.close()
    np.testing.assert_array_equal(again["points"], reference["points"][2])
    np.testing.assert_array_equal(again["success"], reference["success"][2])
    assert json.loads(again["latent"]) == json.loads(reference["latent"][2])


def test_workers_equal_serial(reference, tmp_path):
    simulate(CFG, tmp_path, executor=ProcessExecutor(2), progress=False)
    _equal(load_dataset(tmp_path), reference)


def test_killed_run_resumes_to_the_same_data(reference, tmp_path):
    cmd = [sys.executable, "-m", "sbi_grasp.cli", "simulate", "--scenes", "4",
           "--grasps-per-scene", "24", "--seed", "3", "--scenes-per-shard", "2",
           "--n-objects", "3", "--out", str(tmp_path)]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    occ = ["--occupancy-uniform", "256", "--occupancy-surface", "256"]
    proc = subprocess.Popen(cmd + occ, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not shard_path(tmp_path, 0).exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert shard_path(tmp_path, 0).exists()
    # The job died of the kill, with its last shard still to write: the rerun has work to do.
    assert proc.returncode == -signal.SIGKILL
    assert not shard_path(tmp_path, 1).exists()
    subprocess.run(cmd + occ, env=env, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    assert not list(tmp_path.glob("*.tmp"))
    _equal(load_dataset(tmp_path), reference)


def test_other_configuration_is_refused(tmp_path):
    simulate(SimulationConfig(scenes=1, grasps_per_scene=2, occupancy_uniform=8,
                              occupancy_surface=8), tmp_path, progress=False)
    with pytest.raises(DatasetMismatchError, match="grasps_per_scene"):
        simulate(SimulationConfig(scenes=1, grasps_per_scene=3, occupancy_uniform=8,
                                  occupancy_surface=8), tmp_path, progress=False)


def test_corrupted_shard_is_regenerated(reference, tmp_path):
    simulate(CFG, tmp_path, progress=False)
    path = shard_path(tmp_path, 1)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(OSError):
        load_dataset(tmp_path)
    simulate(CFG, tmp_path, progress=False)
    _equal(load_dataset(tmp_path), reference)


@pytest.mark.parametrize("bad", [dict(scenes=0), dict(grasps_per_scene=0), dict(split="val"),
                                 dict(depth_noise="gauss")])
def test_bad_configuration(bad):
    with pytest.raises(ValueError):
        SimulationConfig(**bad)


TINY = dict(scenes=1, grasps_per_scene=2, occupancy_uniform=8, occupancy_surface=8)


def test_bad_object_folders_leave_no_manifest(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "thing.urdf").write_text(
        '<robot name="thing"><link name="l"><collision><geometry>'
        '<mesh filename="thing.obj"/></geometry></collision></link></robot>')
    (broken / "thing.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    for folder, match in ((empty, "empty object set"), (tmp_path / "missing", "not found"),
                          (broken, r"thing\.obj")):
        out = tmp_path / f"out-{folder.name}"
        with pytest.raises((ValueError, FileNotFoundError), match=match):
            simulate(SimulationConfig(objects=str(folder), **TINY), out, progress=False)
        assert not (out / "dataset.json").exists(), folder.name


class _FailingExecutor:
    """Runs nothing: its first shard fails (a cluster that drops out, a crashing worker)."""

    def run_shards(self, config, proposal, shards, root):
        raise RuntimeError("worker lost")
        yield


def test_a_run_that_made_nothing_leaves_no_manifest(tmp_path):
    with pytest.raises(RuntimeError, match="worker lost"):
        simulate(SimulationConfig(**TINY), tmp_path, executor=_FailingExecutor(), progress=False)
    assert not (tmp_path / "dataset.json").exists()
    # A manifest a killed run left before its first shard gives way to other settings.
    other = SimulationConfig(**{**TINY, "grasps_per_scene": 3})
    (tmp_path / "dataset.json").write_text(json.dumps({"config": other.to_dict(),
                                                       "proposal": "uniform"}))
    simulate(SimulationConfig(**TINY), tmp_path, progress=False)
    assert json.loads((tmp_path / "dataset.json").read_text())["config"]["grasps_per_scene"] == 2
    assert load_dataset(tmp_path)["grasps"].shape == (1, 2, 7)


def test_an_empty_view_redraws_the_scene_and_other_errors_propagate(monkeypatch):
    sim = SceneSimulator(SimulationConfig(**TINY))
    real = SceneSimulator.observe
    calls = []

    def empty_first(self, rng, index=0):
        calls.append(rng)
        if len(calls) == 1:
            raise EmptyCloudError("nothing in view")
        return real(self, rng, index)

    try:
        monkeypatch.setattr(SceneSimulator, "observe", empty_first)
        record = sim.simulate_scene(0)
        assert len(calls) == 2 and record["points"].shape == (2048, 3)

        def broken(self, rng, index=0):
            raise ValueError("no points: a bug whose message happens to read like an outcome")

        monkeypatch.setattr(SceneSimulator, "observe", broken)
        with pytest.raises(ValueError, match="a bug"):
            sim.simulate_scene(0)
    finally:
        sim.close()


def test_mixed_datasets_alternate_packed_and_pile_scenes_of_the_same_streams():
    cfg = dict(TINY, scenes=2, seed=11, n_objects=2)
    mixed = SceneSimulator(SimulationConfig(**cfg, scenario="mixed"))
    pile = SceneSimulator(SimulationConfig(**cfg, scenario="pile"))
    try:
        records = [mixed.simulate_scene(i) for i in range(2)]
        pile_1 = pile.simulate_scene(1)
    finally:
        mixed.close()
        pile.close()
    assert [json.loads(r["latent"])["scenario"] for r in records] == ["packed", "pile"]
    # scene 1 of the mixed set is scene 1 of the pile set: the layout draws nothing
    assert records[1]["latent"] == pile_1["latent"]
    np.testing.assert_array_equal(records[1]["success"], pile_1["success"])


def test_unknown_dataset_scenario_is_refused():
    with pytest.raises(ValueError, match="unknown scenario 'heap'"):
        SimulationConfig(scenario="heap")
