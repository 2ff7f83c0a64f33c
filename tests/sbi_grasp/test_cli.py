"""The command line as a user runs it, on a machine without the shared VGN assets."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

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
    assert "planner: packed_6dof:default" in res.stdout
    assert "grasp 0:" in res.stdout and "passed the checks" in res.stdout
    png = out / "scene.png"
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_short_evaluation_with_the_shipped_model(tmp_path):
    out = tmp_path / "eval.json"
    res = _run(["evaluate", "--planner", "packed_6dof:checked", "--planner", "heuristic",
                "--planner", "heuristic:bare", "--rounds", "2", "--n-objects", "2", "--out",
                str(out)], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(out.read_text())
    results = summary["results"]
    assert list(results) == ["packed_6dof:checked", "heuristic:default", "heuristic:bare"]
    assert summary["planners"]["heuristic:default"]["preset"]["backoff"] == 0.03
    assert results["heuristic:bare"]["preset"]["collision_check"] is False
    checked = [a["info"] for x in results["packed_6dof:checked"]["seeds"][0]["rounds"]
               for a in x["attempts"]]
    assert checked and all(i["chosen_stage"] == "map" for i in checked)
    # the chosen candidate passed the checks, or none did (the flagged fallback)
    assert all(i["chosen_reason"] == "passed" or i["passed"] == 0 for i in checked)
    for name in results:
        r = results[name]
        rounds = r["seeds"][0]["rounds"]
        assert len(rounds) == 2
        attempts = sum(len(x["attempts"]) for x in rounds)
        successes = sum(a["outcome"] == "success" for x in rounds for a in x["attempts"])
        assert r["gsr"]["estimate"] == pytest.approx(100 * successes / max(attempts, 1))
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
        res = _run(["evaluate", "--planner", "heuristic:bare", "--planner", "heuristic",
                    "--rounds", "2", "--seeds", "2", "--n-objects", "3", "--workers",
                    str(workers), "--out", str(out)], cwd=tmp_path)
        assert res.returncode == 0, res.stderr[-2000:]
        results = json.loads(out.read_text())["results"]
        assert set(results) == {"heuristic:bare", "heuristic:default"}
        # Timings differ between runs; everything the simulator decided must not.
        records[workers] = {k: [[{**r, "attempts": [{f: a[f] for f in a if f != "plan_seconds"}
                                                    | {"info": _untimed(a["info"])}
                                                    for a in r["attempts"]]}
                                 for r in seed["rounds"]] for seed in v["seeds"]]
                            for k, v in results.items()}
        assert all(len(v) == 2 for v in records[workers].values())
    assert records[1] == records[2]


def _untimed(info: dict) -> dict:
    return {k: v for k, v in info.items() if not k.startswith("seconds")}


# ----------------------------------------------------------------------------- errors


def _invoke(args, env=None):
    from click.testing import CliRunner

    from sbi_grasp.cli import main

    return CliRunner(env=env).invoke(main, args)


def _one_error_line(res) -> str:
    """The single stderr line of a failed command (what a user sees)."""
    assert res.exit_code != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    return lines[0]


def test_every_command_error_is_one_line_and_debug_shows_the_traceback(tmp_path):
    import click

    from sbi_grasp.cli import main

    @click.command()
    def boom():
        raise KeyError("missing thing")

    main.add_command(boom)  # a command added later by anyone gets the same treatment
    try:
        line = _one_error_line(_invoke(["boom"]))
        assert "KeyError" in line and "missing thing" in line and "--debug" in line
        for args, env in ((["--debug", "boom"], None), (["boom"], {"SBI_GRASP_DEBUG": "1"})):
            res = _invoke(args, env)
            assert isinstance(res.exception, KeyError)
    finally:
        del main.commands["boom"]
    # The same through a real process: one line, exit status 1, no traceback.
    (tmp_path / "notes.npy").write_text("x y z")
    res = _run(["plan", str(tmp_path / "notes.npy")], cwd=tmp_path)
    assert res.returncode == 1 and res.stderr == (
        f"Error: {tmp_path / 'notes.npy'} is not a .npy array (numpy.save's format)\n")
    res = _run(["--debug", "plan", str(tmp_path / "notes.npy")], cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" in res.stderr


def test_plan_refuses_clouds_it_cannot_plan_on(tmp_path):
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(0, 0.3, (4000, 2)), np.full(4000, 0.052)]
    few = np.concatenate([table, rng.uniform([0.1, 0.1, 0.07], [0.2, 0.2, 0.1], (40, 3))])
    cases = {"table.npy": (table, "nothing above the table"),
             "few.npy": (few, "holds 40 distinct object points above the table; planning "
                              "needs at least 256"),
             "flat.npy": (np.ones((10, 2)), "a point cloud is (N, 3)"),
             "objects.npy": (np.array([None, 1], dtype=object), "holds Python objects")}
    for name, (array, message) in cases.items():
        np.save(tmp_path / name, array, allow_pickle=True)
        assert message in _one_error_line(_invoke(["plan", str(tmp_path / name)])), name
    np.savez(tmp_path / "cloud.npz", points=table)
    assert ".npz archive" in _one_error_line(_invoke(["plan", str(tmp_path / "cloud.npz")]))
    assert "--depth needs --intrinsics and --camera-pose" in _invoke(
        ["plan", "--depth", str(tmp_path / "table.npy")]).stderr
    assert "expected 4 comma-separated numbers" in _invoke(
        ["plan", "--depth", str(tmp_path / "table.npy"), "--intrinsics", "1,2,3",
         "--camera-pose", "0,0,1,1,0,0,0"]).stderr


def test_plan_names_a_corrupted_model_file(tmp_path):
    import shutil

    from inference.models_store import shipped_model_dir

    models = tmp_path / "model"
    shutil.copytree(shipped_model_dir("packed_6dof"), models)
    occ = models / "occupancy.pt"
    data = bytearray(occ.read_bytes())
    for i in range(16):
        data[len(data) // 2 + 101 * i] ^= 0xFF
    occ.write_bytes(bytes(data))
    rng = np.random.default_rng(0)
    np.save(tmp_path / "cloud.npy", rng.uniform([0.12, 0.12, 0.07], [0.18, 0.16, 0.12],
                                                (2048, 3)))
    line = _one_error_line(_invoke(["plan", str(tmp_path / "cloud.npy"), "--model",
                                    str(models)]))
    assert str(occ) in line and "corrupted" in line


def test_demo_gui_without_a_display_fails_at_once(tmp_path):
    line = _one_error_line(_invoke(["demo", "--gui", "--out", str(tmp_path)],
                                   env={"DISPLAY": None}))
    assert "$DISPLAY is not set" in line
    line = _one_error_line(_invoke(["demo", "--gui", "--model", "heuristic", "--out",
                                    str(tmp_path)], env={"DISPLAY": ":87"}))
    assert "no X server answers at $DISPLAY=':87'" in line
    assert not (tmp_path / "scene.png").exists()


def test_every_option_says_what_it_does():
    import click

    from sbi_grasp.cli import main

    for name in ("simulate", "train", "plan", "demo", "evaluate", "report"):
        for param in main.commands[name].params:
            if isinstance(param, click.Option):
                assert param.help and len(param.help) > 10, f"{name} {param.opts}"
    for param in main.params:
        assert not isinstance(param, click.Option) or param.help, param.opts
    text = _invoke(["train", "--help"]).output
    assert "0 trains the occupancy network only" in " ".join(text.split())


def test_simulate_progress_names_the_folder_and_pybullet_is_quiet(tmp_path):
    res = _run(["simulate", "--scenes", "1", "--grasps-per-scene", "2", "--n-objects", "1",
                "--occupancy-uniform", "8", "--occupancy-surface", "8", "--out", "D"],
               cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "simulate D:" in res.stderr and "simulate /D" not in res.stderr
    assert "argv[0]" not in res.stdout + res.stderr
    assert (tmp_path / "D" / "dataset.json").exists()
    # A corrected rerun after a failed one is not refused: the failure left no manifest.
    res = _run(["simulate", "--scenes", "1", "--objects", str(tmp_path / "nowhere"), "--out",
                "E"], cwd=tmp_path)
    assert res.returncode == 1 and res.stderr.startswith("Error: object folder not found")
    assert len(res.stderr.splitlines()) == 1, res.stderr[-2000:]
    assert not (tmp_path / "E" / "dataset.json").exists()


@pytest.mark.slow
def test_plan_returns_the_grasp_evaluate_picks_for_the_demo_view(tmp_path):
    """End to end: `sbi-grasp plan` on the view `demo --save-view` wrote returns exactly the
    grasp that evaluate's planner for the same preset picks on that view with the same seed,
    and that grasp is the best-scored passed candidate; from the depth image it is the one
    `load_planner(...).plan_depth` returns."""
    from inference.pipeline import EvaluationPlanners, load_planner

    view = tmp_path / "view"
    res = _run(["demo", "--model", "heuristic", "--out", str(tmp_path / "demo"),
                "--save-view", str(view)], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    res = _run(["plan", str(view / "cloud.npy"), "--seed", "3", "--out",
                str(tmp_path / "cloud.npz")], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    with np.load(tmp_path / "cloud.npz") as f:
        plan = dict(f)
    for key in ("grasp", "candidates", "passed", "reason", "score", "preset", "preset_json"):
        assert key in plan, key
    assert str(plan["preset"]) == "default" and json.loads(str(plan["preset_json"]))["ranker"]
    c = int(plan["chosen"])
    np.testing.assert_array_equal(plan["grasp"], plan["candidates"][c])
    assert plan["passed"][c] and str(plan["reason"][c]) == "passed"
    assert plan["score"][c] == np.nanmax(plan["score"][plan["passed"]])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the command runs
    try:
        evaluated = EvaluationPlanners().build("packed_6dof")
        picked = evaluated.plan(np.load(view / "cloud.npy"), np.random.default_rng(3))[0]
        np.testing.assert_array_equal(picked, plan["grasp"])
        intrinsics = (view / "intrinsics.txt").read_text().strip()
        pose = (view / "camera_pose.txt").read_text().strip()
        expected = load_planner().plan_depth(
            np.load(view / "depth.npy"), [float(v) for v in intrinsics.split(",")],
            [float(v) for v in pose.split(",")], seed=3)
        for depth in ("depth.npy", "depth.png"):
            res = _invoke(["plan", "--depth", str(view / depth), "--intrinsics", intrinsics,
                           f"--camera-pose={pose}", "--seed", "3", "--out",
                           str(tmp_path / "depth.npz")])
            assert res.exit_code == 0, res.output
            with np.load(tmp_path / "depth.npz") as f:
                got = dict(f)
            assert got["points"].shape == (2048, 3)
            if depth == "depth.npy":
                np.testing.assert_array_equal(got["grasp"], expected.grasp)
            # the grasp is near the objects the camera saw (within the hand's reach of 10 cm)
            assert np.linalg.norm(got["points"] - got["grasp"][:3], axis=1).min() < 0.1
    finally:
        torch.set_num_threads(threads)


def test_demo_picture_is_readable():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from sbi_grasp.demo import scene_figure

    rng = np.random.default_rng(0)
    top_down = [0.15, 0.15, 0.1, 1.0, 0.0, 0.0, 0.0]
    samples = np.tile(top_down, (20, 1))
    samples[:, :3] += rng.normal(0, 0.01, (20, 3))
    fig = scene_figure(np.zeros((48, 64, 3), np.uint8),
                       rng.uniform([0.1, 0.1, 0.06], [0.2, 0.2, 0.12], (2048, 3)),
                       rng.uniform(0.5, 0.6, (48, 64)), np.array([top_down, top_down]),
                       np.array([True, False]), "MAP of the 6-DoF model packed_6dof_topdown", 3,
                       samples)
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        titles = [ax.title for ax in fig.axes if ax.title.get_text()]
        assert len(titles) == 3
        for title in titles:  # every title lies inside the picture
            ext = title.get_window_extent(renderer)
            assert fig.bbox.x0 <= ext.x0 and ext.x1 <= fig.bbox.x1 and ext.y1 <= fig.bbox.y1, \
                title.get_text()
        cloud = next(ax for ax in fig.axes if hasattr(ax, "get_zlabel"))
        assert all("[m]" in label for label in (cloud.get_xlabel(), cloud.get_ylabel(),
                                                cloud.get_zlabel()))
        legend = cloud.get_legend()
        for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True):
            if "grasp" in text.get_text() or "grippers" in text.get_text():
                # grippers are drawn as lines: so are their legend entries
                assert isinstance(handle, Line2D) and handle.get_linestyle() not in ("None", ""), \
                    text.get_text()
                assert handle.get_marker() in ("None", "", None), text.get_text()
    finally:
        plt.close(fig)


@pytest.mark.slow
def test_train_with_zero_rounds_trains_the_prior_alone(tmp_path):
    res = _run(["train", "--preset", "smoke", "--rounds", "0", "--run-dir", "r0"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert [line.split(":")[0] for line in res.stdout.splitlines() if line.startswith("GSR")] \
        == ["GSR of  uniform", "GSR of       p0"]
    assert "no SNRE round trained" in res.stdout
    assert (tmp_path / "r0" / "occupancy" / "net.pt").exists()
    assert not list((tmp_path / "r0").glob("round-*"))
