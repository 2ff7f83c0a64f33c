"""The command line as a user runs it, on a machine without the shared VGN assets."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def _run(args, cwd, timeout=600):
    env = {k: v for k, v in os.environ.items()
           if k not in ("SBI_GRASP_OBJECTS", "SBI_GRASP_HAND")}
    env["PYTHONWARNINGS"] = "ignore"
    return subprocess.run([sys.executable, "-m", "sbi_grasp.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_demo_plans_with_the_shipped_model(tmp_path):
    out = tmp_path / "demo"
    res = _run(["demo", "--out", str(out), "--seed", "1"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "MAP of the 6-DoF model packed_6dof_topdown" in res.stdout
    assert "grasp 0:" in res.stdout
    png = out / "scene.png"
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_short_evaluation_with_the_shipped_model(tmp_path):
    out = tmp_path / "eval.json"
    res = _run(["evaluate", "--planner", "map6", "--planner", "heuristic", "--rounds", "2",
                "--n-objects", "2", "--collision-check", "--out", str(out)], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    results = json.loads(out.read_text())["results"]
    assert results["heuristic+cc"]["planner"].endswith("+ cloud check")
    for name in ("map6", "heuristic", "map6+cc", "heuristic+cc"):
        r = results[name]
        rounds = r["seeds"][0]["rounds"]
        assert len(rounds) == 2
        attempts = sum(x["attempts"] for x in rounds)
        successes = sum(x["successes"] for x in rounds)
        assert r["gsr_mean"] == pytest.approx(100 * successes / max(attempts, 1))
        assert all(x["removed"] <= x["placed"] for x in rounds)


@pytest.mark.slow
def test_plan_a_point_cloud(tmp_path):
    rng = np.random.default_rng(0)
    cloud = rng.uniform([0.12, 0.12, 0.05], [0.18, 0.16, 0.12], (2048, 3))
    np.save(tmp_path / "cloud.npy", cloud)
    res = _run(["plan", str(tmp_path / "cloud.npy"), "--samples", "32", "--out",
                str(tmp_path / "plan.npz")], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    plan = np.load(tmp_path / "plan.npz")
    assert plan["grasp"].shape == (7,) and plan["samples"].shape == (32, 7)
    assert np.all((plan["samples"][:, :3] >= 0) & (plan["samples"][:, :3] <= 0.3))
    bad = tmp_path / "empty.npy"
    np.save(bad, np.zeros((0, 3)))
    res = _run(["plan", str(bad)], cwd=tmp_path)
    assert res.returncode != 0 and "no points" in res.stderr


@pytest.mark.slow
def test_evaluation_workers_give_the_same_results(tmp_path):
    records = {}
    for workers in (1, 2):
        out = tmp_path / f"eval-{workers}.json"
        res = _run(["evaluate", "--planner", "heuristic", "--collision-check", "--rounds", "2",
                    "--seeds", "2", "--n-objects", "3", "--workers", str(workers), "--out",
                    str(out)], cwd=tmp_path)
        assert res.returncode == 0, res.stderr[-2000:]
        results = json.loads(out.read_text())["results"]
        assert set(results) == {"heuristic", "heuristic+cc"}
        # Timings differ between runs; everything the simulator decided must not.
        records[workers] = {k: [[{f: r[f] for f in ("placed", "attempts", "successes",
                                                    "removed", "stop", "reasons")}
                                 for r in seed["rounds"]] for seed in v["seeds"]]
                            for k, v in results.items()}
        assert all(len(v) == 2 for v in records[workers].values())
    assert records[1] == records[2]
