"""run_snre end to end on the smoke preset, its resumption, and the planner calls after it."""

import json
import os
import shutil

import numpy as np
import pytest
import torch

from inference.models_store import model_networks_to_run, shipped_model_dir
from inference.snre import PRESETS, RunProposal, SNREConfig, load_run, run_snre


@pytest.mark.slow
def test_smoke_run_end_to_end(smoke_run):
    result = load_run(smoke_run)
    assert len(result.estimators) == 2
    assert set(result.table_ii) == {"uniform", "p0", "p1", "p2"}
    assert all(0 <= v <= 100 for v in result.table_ii.values())
    metrics = json.loads((smoke_run / "metrics.json").read_text())
    for t in (0, 1):
        m = metrics[f"round-{t}"]
        assert m["grasps"] == 6 * 48 and 0 <= m["positives"] <= m["grasps"]
        assert (smoke_run / f"round-{t}" / "ratio.pt").exists()
    assert 0 <= metrics["occupancy"]["iou_heldout"] <= 1
    # The grasps of round 1 come from p_1 (HMC on p_0 · r̂_0): every one inside the workspace.
    from sbi_grasp.data.generate import load_dataset

    data = load_dataset(smoke_run / "round-1" / "data")
    assert np.all((data["grasps"][..., :3] >= 0) & (data["grasps"][..., :3] <= 0.3))
    np.testing.assert_allclose(np.linalg.norm(data["grasps"][..., 3:], axis=-1), 1, atol=1e-5)


@pytest.mark.slow
def test_resume_redoes_only_what_is_missing(smoke_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    (run / "round-1" / "ratio.pt").unlink()
    kept = run / "round-0" / "ratio.pt"
    before = os.stat(kept).st_mtime_ns
    result = run_snre(rounds=2, preset="smoke", run_dir=run, progress=False)
    assert (run / "round-1" / "ratio.pt").exists()
    assert os.stat(kept).st_mtime_ns == before
    assert len(result.estimators) == 2
    with pytest.raises(ValueError, match="another configuration"):
        run_snre(rounds=2, preset="smoke", run_dir=run, progress=False, seed=1)


@pytest.mark.slow
def test_posterior_for_a_new_observation(smoke_run):
    result = load_run(smoke_run)
    from sbi_grasp.data.generate import load_dataset

    points = load_dataset(smoke_run / "heldout" / "uniform")["points"][0]
    post = result.posterior(points)
    best = post.map(num_candidates=256, top_k=4, num_steps=20, seed=0, return_all=True)
    assert best["grasp"].shape == (7,) and best["grasps"].shape == (4, 7)
    assert torch.all(best["log_probs"][:-1] >= best["log_probs"][1:])
    samples = post.sample(5, num_chains=8, warmup_steps=10, seed=0)
    assert samples["x"].shape == (40, 3) and samples["q"].shape == (40, 4)
    with pytest.raises(ValueError, match="no points"):
        result.posterior(np.zeros((0, 3)))


def test_bad_settings():
    with pytest.raises(TypeError, match="unknown settings"):
        run_snre(rounds=1, preset="smoke", run_dir="/nonexistent", epoch=3)
    with pytest.raises(ValueError, match="preset"):
        run_snre(rounds=1, preset="huge")
    with pytest.raises(ValueError, match="no model file"):
        SNREConfig(model="no_such_model")


def _run_dir_of_shipped(root, model: str, rounds: int):
    """A run directory holding a shipped model's networks: what :class:`RunProposal` reads."""
    return model_networks_to_run(shipped_model_dir(model), root, rounds)


@pytest.mark.slow
def test_p1_from_a_trained_round_succeeds_more_often_than_p0(tmp_path):
    """SNRE's proposals on the same held-out scenes: p_1 = p_0 · r̂_0 (GeodesicHMC with the
    smoke preset's chains, as a run draws round 1) against p_0, with the shipped 4-DoF model's
    round-0 ensemble, every grasp executed in the simulator.

    Tolerance: one-sided Fisher exact test at α = 1e-3. The shipped model's Table II (30 scenes
    × 150 grasps) has p_0 at 3.6 % and p_1 at 27.8 %; on 4 × 40 grasps each that is about 6
    against 44 successes (p ≈ 1e-9), so the test has room for scene-to-scene spread and fails
    only when p_1 has lost most of its advantage.
    """
    from scipy.stats import fisher_exact

    from sbi_grasp.data.generate import SimulationConfig, load_dataset, simulate
    from sbi_grasp.geometry import quat_to_matrix

    run = _run_dir_of_shipped(tmp_path / "run", "topdown_4dof", rounds=1)
    config = SNREConfig(**{**PRESETS["smoke"], "model": "topdown_4dof"})
    sim = SimulationConfig(scenes=4, grasps_per_scene=40, seed=11, split="test",
                           occupancy_uniform=8, occupancy_surface=8)
    counts = {}
    for t in (0, 1):
        out = simulate(sim, tmp_path / f"p{t}", proposal=RunProposal(run, t, config),
                       progress=False)
        data = load_dataset(out)
        # Top-down grasps: the approach axis R(q) e_z points straight down.
        approach = quat_to_matrix(data["grasps"].reshape(-1, 7)[:, 3:])[:, :, 2]
        np.testing.assert_allclose(approach, np.tile([0.0, 0.0, -1.0], (len(approach), 1)),
                                   atol=1e-5)
        counts[t] = (int(data["success"].sum()), int(data["success"].size))
    (s0, n0), (s1, n1) = counts[0], counts[1]
    _, p_value = fisher_exact([[s1, n1 - s1], [s0, n0 - s0]], alternative="greater")
    assert s1 / n1 > s0 / n0 and p_value < 1e-3, (counts, p_value)


@pytest.mark.slow
def test_4dof_run_trains_a_top_down_model_that_plans(tmp_path):
    """run_snre with the 4-DoF model file (``models/topdown_4dof.py``) on tiny sizes, reusing the
    shipped occupancy network: top-down data, a ratio network that reads the xy plane only and
    takes ``(x, u)``, and a posterior whose MAP is a top-down grasp."""
    from sbi_grasp.data.generate import load_dataset
    from sbi_grasp.geometry import quat_to_matrix

    occ = shipped_model_dir("topdown_4dof") / "occupancy.pt"
    result = run_snre(rounds=1, preset="smoke", run_dir=tmp_path / "run", progress=False,
                      model="topdown_4dof", occupancy_from=str(occ), scenes_per_round=2,
                      grasps_per_scene=16, members=1, epochs=1, heldout_scenes=1,
                      heldout_grasps=8)
    assert set(result.table_ii) == {"uniform", "p0", "p1"}
    member = result.estimators[0].members[0].config
    assert (member.dof, member.planes, member.grasp_dim) == (4, ("xy",), 5)
    data = load_dataset(result.run_dir / "round-0" / "data")
    approach = quat_to_matrix(data["grasps"].reshape(-1, 7)[:, 3:])[:, :, 2]
    np.testing.assert_allclose(approach[:, 2], -1.0, atol=1e-5)
    points = load_dataset(result.run_dir / "heldout" / "uniform")["points"][0]
    best = result.posterior(points).map(num_candidates=64, top_k=2, num_steps=5, seed=0)
    assert best["grasp"].shape == (7,)
    R = quat_to_matrix(best["grasp"][3:].double())
    torch.testing.assert_close(R[:, 2], torch.tensor([0.0, 0.0, -1.0], dtype=R.dtype),
                               atol=1e-5, rtol=0)


def test_table_ii_scenes_use_a_folders_unseen_objects(tmp_path, monkeypatch):
    from pathlib import Path

    from inference.snre import _heldout_split

    monkeypatch.delenv("SBI_GRASP_OBJECTS", raising=False)
    (tmp_path / "test").mkdir()
    assert _heldout_split(str(tmp_path)) == "test"  # VGN packed's layout: its test/ split
    assert _heldout_split(None) == "test"  # the embedded set's test split
    pile = Path("/work/shared/assets/vgn/pile")
    if pile.is_dir():  # VGN pile has only train/: its committed held-out objects
        assert _heldout_split(str(pile)) == "heldout"
