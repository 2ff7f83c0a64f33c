"""``sbi-grasp evaluate`` as a user runs it: options, refusals, the JSON it writes, resuming."""

import json

import pytest
from click.testing import CliRunner

from sbi_grasp.cli import evaluate, main


@pytest.fixture(autouse=True)
def _embedded_objects(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the default --out lies under the working directory
    monkeypatch.delenv("SBI_GRASP_OBJECTS", raising=False)
    monkeypatch.delenv("SBI_GRASP_HAND", raising=False)


def _run(args):
    return CliRunner().invoke(main, ["evaluate", *args])


def test_every_option_has_help():
    missing = [p.name for p in evaluate.params if not getattr(p, "help", None)]
    assert missing == []
    text = _run(["--help"]).output
    for option in ("--model-dir", "--model-dir-4dof", "--model-dir-topdown", "--rounds",
                   "--seeds", "--first-seed", "--dynamics", "--allow-contact", "--scenario",
                   "--oracle-candidates", "--oracle-from"):
        assert option in text


@pytest.mark.parametrize("option, value", [("--dynamics", "mujoco"), ("--scenario", "shelf")])
def test_unknown_dynamics_or_scenario_is_a_clear_error(option, value):
    res = _run(["--planner", "heuristic", option, value])
    assert res.exit_code == 2
    assert f"Invalid value for '{option}'" in res.output and value in res.output


def test_model_folders_are_honoured_or_refused(tmp_path):
    res = _run(["--planner", "heuristic", "--model-dir", str(tmp_path)])
    assert res.exit_code == 2
    assert "--model-dir" in res.output and "no requested planner" in res.output
    # the reported case: map6-topdown reads --model-dir-topdown, so --model-dir alone is refused
    res = _run(["--planner", "map6-topdown", "--model-dir", str(tmp_path)])
    assert res.exit_code == 2 and "map6-topdown" in res.output and "--model-dir" in res.output
    res = _run(["--planner", "heuristic", "--oracle-from", "map6"])
    assert res.exit_code == 2 and "--oracle-from" in res.output
    empty = tmp_path / "not-a-model"
    empty.mkdir()
    res = _run(["--planner", "map6-topdown", "--model-dir-topdown", str(empty), "--rounds", "1",
                "--n-objects", "1"])
    assert res.exit_code != 0
    assert str(empty) in res.output + str(res.exception)  # the given folder was read


def test_paired_run_writes_every_attempt_and_resumes(tmp_path):
    out = tmp_path / "eval.json"
    args = ["--planner", "heuristic", "--planner", "oracle", "--oracle-candidates", "8",
            "--rounds", "1", "--seeds", "2", "--first-seed", "5", "--n-objects", "1",
            "--dynamics", "prior", "--allow-contact", "--out", str(out)]
    res = _run(args)
    assert res.exit_code == 0, res.output
    assert "dynamics prior, contact rule allow-contact" in res.output
    summary = json.loads(out.read_text())
    assert summary["seeds"] == [5, 6]
    assert (summary["dynamics"], summary["contact_rule"]) == ("prior", "allow-contact")
    h, o = summary["results"]["heuristic"], summary["results"]["oracle"]
    for key in ("gsr", "dr"):
        assert h[key]["low"] <= h[key]["estimate"] <= h[key]["high"]
    assert o["paired"]["against"] == "heuristic" and "gsr_difference" in o["paired"]
    for i in range(2):
        ha = h["seeds"][i]["rounds"][0]["attempts"]
        oa = o["seeds"][i]["rounds"][0]["attempts"]
        assert ha and oa
        assert len(ha[0]["camera_pose"]) == 7 and len(ha[0]["grasp"]) == 7
        assert ha[0]["camera_pose"] == oa[0]["camera_pose"]  # the same first view
        assert {"outcome", "reason", "lifted", "plan_seconds"} <= set(ha[0])
    again = _run(args)
    assert again.exit_code == 0 and json.loads(out.read_text()) == summary
    changed = _run([a if a != "prior" else "vgn" for a in args])
    assert changed.exit_code == 1
    assert "protocol.dynamics: 'prior' there, 'vgn' now" in changed.output


def test_checked_only_and_the_twin_rows(tmp_path):
    res = _run(["--planner", "heuristic", "--checked-only"])
    assert res.exit_code == 2 and "--checked-only is an option of --collision-check" in res.output
    res = _run(["--planner", "map6", "--twin-check"])
    assert res.exit_code == 2 and "--twin-check is an option of --collision-check" in res.output
    res = _run(["--planner", "map6", "--collision-check", "--twin-density", "900"])
    assert res.exit_code == 2 and "--twin-density is an option of --twin-check" in res.output
    out = tmp_path / "eval.json"
    res = _run(["--planner", "map6", "--planner", "heuristic", "--collision-check",
                "--checked-only", "--twin-check", "--twin-density", "800", "--rounds", "1",
                "--n-objects", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(out.read_text())
    # Each planner's most checked row only; the heuristic has no completed shapes for a twin.
    assert set(summary["results"]) == {"map6+cc+twin", "heuristic+cc"}
    assert summary["results"]["heuristic+cc"]["paired"]["against"] == "map6+cc+twin"
    assert summary["models"]["twin"] == {"voxel": 0.0075, "density": 800.0}
    info = [a["info"] for r in summary["results"]["map6+cc+twin"]["seeds"][0]["rounds"]
            for a in r["attempts"]]
    assert info and all(isinstance(i["chosen_twin"], bool) and i["twin_bodies"] >= 1
                        for i in info)
    assert all("chosen" not in i for i in info)  # the check's own first choice is not it


def test_width_check_needs_the_collision_check_and_warns_in_piles(tmp_path):
    res = _run(["--planner", "heuristic", "--width-check"])
    assert res.exit_code == 2 and "--width-check is an option of --collision-check" in res.output
    res = _run(["--planner", "heuristic", "--collision-check", "--width-check", "--scenario",
                "pile", "--objects", str(tmp_path / "missing")])
    assert "warning: --width-check" in res.output and "pile scenes" in res.output
    assert res.exit_code != 0 and "object folder not found" in res.output


def test_empty_check_needs_the_collision_check_and_is_stamped(tmp_path):
    res = _run(["--planner", "heuristic", "--empty-check"])
    assert res.exit_code == 2 and "--empty-check is an option of --collision-check" in res.output
    out = tmp_path / "eval.json"
    res = _run(["--planner", "heuristic", "--collision-check", "--checked-only", "--empty-check",
                "--rounds", "1", "--n-objects", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(out.read_text())
    assert summary["models"]["empty_check"] == {"min_points": 1}
    info = [a["info"] for r in summary["results"]["heuristic+cc"]["seeds"][0]["rounds"]
            for a in r["attempts"]]
    assert info and all(i["passed"] <= i["free"] + i["backed_off"] for i in info)
