"""The command-line paths that the end-to-end CLI tests leave out: ``--threads``, ``train``,
``--model`` with ``load_trained`` / ``export_run``, and the model planners of ``evaluate``.

Commands run in-process through click's runner on small sizes with the shipped models (the
planners) or the session's smoke run (``train``, ``--model``).
"""

import json
import os
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from inference.models_store import export_run, load_trained
from sbi_grasp.cli import main


@pytest.fixture
def cli(monkeypatch):
    """Invoke the CLI in-process; the torch thread count the commands set is restored after."""
    threads = torch.get_num_threads()
    for var in ("SBI_GRASP_THREADS", "SBI_GRASP_DEBUG"):
        monkeypatch.delenv(var, raising=False)
    runner = CliRunner()
    yield lambda *args, **kw: runner.invoke(main, [str(a) for a in args], **kw)
    torch.set_num_threads(threads)


def test_threads_option_sets_the_torch_threads(cli):
    res = cli("--threads", 3, "report", "--help")
    assert res.exit_code == 0, res.output
    assert torch.get_num_threads() == 3
    res = cli("report", "--help", env={"SBI_GRASP_THREADS": "2"})
    assert res.exit_code == 0, res.output
    assert torch.get_num_threads() == 2
    res = cli("--threads", 0, "report", "--help")
    assert res.exit_code == 2 and "--threads" in res.output
    assert torch.get_num_threads() == 2


def _state_dicts_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.slow
def test_train_resumes_a_finished_run_and_refuses_other_settings(cli, smoke_run, tmp_path):
    from inference.snre import load_run

    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    kept = [run / f"round-{t}" / "ratio.pt" for t in (0, 1)] + [run / "occupancy" / "net.pt"]
    before = [os.stat(p).st_mtime_ns for p in kept]
    res = cli("train", "--preset", "smoke", "--rounds", 2, "--run-dir", run)
    assert res.exit_code == 0, res.output
    # Nothing was left to do: no network retrained, and Table II is the run's.
    assert [os.stat(p).st_mtime_ns for p in kept] == before
    table = load_run(run).table_ii
    assert set(table) == {"uniform", "p0", "p1", "p2"}
    for name, gsr in table.items():
        assert f"GSR of {name:>8}: {gsr:6.2f} %" in res.output
    res = cli("train", "--preset", "smoke", "--rounds", 2, "--run-dir", run, "--seed", 1)
    assert res.exit_code != 0 and "another configuration" in res.output


@pytest.mark.slow
def test_export_run_and_load_trained_give_the_run_networks(smoke_run, tmp_path):
    from inference.snre import load_run

    dest = export_run(smoke_run, tmp_path / "model", info={"note": "test"})
    assert sorted(p.name for p in dest.iterdir()) == [
        "model.json", "occupancy.pt", "ratio-0.pt", "ratio-1.pt"]
    from_run, exported = load_trained(smoke_run), load_trained(dest)
    assert from_run.model == exported.model == "packed_6dof"
    assert _state_dicts_equal(from_run.occupancy, exported.occupancy)
    assert len(exported.ratios) == len(from_run.ratios) == 2
    assert all(_state_dicts_equal(a, b)
               for a, b in zip(from_run.ratios, exported.ratios, strict=True))
    assert exported.info["table_ii"] == load_run(smoke_run).table_ii
    assert exported.info["note"] == "test"
    # Exporting again replaces the folder whole, leaving no temporary folders beside it.
    export_run(smoke_run, dest)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]
    assert "note" not in load_trained(dest).info
    with pytest.raises(FileNotFoundError, match="no trained model"):
        load_trained(tmp_path)


@pytest.mark.slow
def test_plan_reads_the_model_dir(cli, smoke_run, tmp_path):
    rng = np.random.default_rng(0)
    np.save(tmp_path / "cloud.npy", rng.uniform([0.12, 0.12, 0.05], [0.18, 0.16, 0.12], (2048, 3)))
    model = export_run(smoke_run, tmp_path / "model")
    grasps = {}
    for name, args in [("run", ["--model", smoke_run]), ("exported", ["--model", model]),
                       ("shipped", [])]:
        out = tmp_path / f"{name}.npz"
        res = cli("plan", tmp_path / "cloud.npy", "--preset", "map", "--seed", 0, "--out", out,
                  *args)
        assert res.exit_code == 0, res.output
        grasps[name] = np.load(out)["grasp"]
    # The same networks from a run directory and from its export plan the same grasp; the
    # shipped model (no --model) is another network and plans another one.
    np.testing.assert_array_equal(grasps["run"], grasps["exported"])
    assert not np.allclose(grasps["run"], grasps["shipped"], atol=1e-3)
    res = cli("plan", tmp_path / "cloud.npy", "--model", tmp_path / "none")
    assert res.exit_code != 0 and "no model" in res.output


@pytest.mark.parametrize("planner", ["topdown_4dof", "packed_6dof_topdown", "packed_6dof:sample",
                                     "packed_6dof:best-of-uniform", "packed_6dof:best-of-p0"])
def test_evaluate_runs_each_model_planner(cli, tmp_path, planner):
    """One clutter-removal round of one object: the planner is built from its shipped model and
    preset, plans, and its grasps are executed."""
    out = tmp_path / "eval.json"
    res = cli("evaluate", "--planner", planner, "--rounds", 1, "--n-objects", 1,
              "--max-failures", 1, "--out", out)
    assert res.exit_code == 0, res.output
    key = planner if ":" in planner else f"{planner}:default"
    result = json.loads(out.read_text())["results"][key]
    assert result["planner"] == key and result["spec"] == planner
    assert result["rounds"] == 1 and result["placed"] == 1
    assert 1 <= result["attempts"] and 0 <= result["successes"] <= result["attempts"]
    assert result["plan_seconds_median"] > 0


def test_best_uniform_candidates_lie_above_the_table():
    """``best-of-uniform`` ranks candidates of the package's one uniform proposal: positions
    above the table (``uniform_positions``), never in the table or below it."""
    from inference.pipeline import GraspPlanner, resolve_planner
    from sbi_grasp.geometry import TABLE_HEIGHT

    preset = resolve_planner("packed_6dof", "best-of-uniform").preset
    preset = type(preset)(**{**preset.to_dict(), "candidates": 400, "top_k": 400})
    planner = GraspPlanner(preset, load_trained(None, model="packed_6dof"))
    rng = np.random.default_rng(1)
    cloud = rng.uniform([0.12, 0.12, TABLE_HEIGHT + 0.02], [0.18, 0.16, 0.12], (2048, 3))
    grasps = planner.plan(cloud, rng).candidates
    assert grasps.shape == (400, 7)  # the prior density is finite over the whole cube
    assert grasps[:, 2].min() >= TABLE_HEIGHT
    assert grasps[:, 2].max() <= 0.3
