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
    for option in ("--planner", "--rounds", "--seeds", "--first-seed", "--dynamics",
                   "--allow-contact", "--scenario", "--oracle-candidates", "--oracle-from"):
        assert option in text


@pytest.mark.parametrize("option, value", [("--dynamics", "mujoco"), ("--scenario", "shelf")])
def test_unknown_dynamics_or_scenario_is_a_clear_error(option, value):
    res = _run(["--planner", "heuristic", option, value])
    assert res.exit_code == 2
    assert f"Invalid value for '{option}'" in res.output and value in res.output


def test_planner_specs_are_honoured_or_refused(tmp_path):
    res = _run(["--planner", "heuristic", "--oracle-from", "packed_6dof"])
    assert res.exit_code == 2 and "--oracle-from" in res.output
    res = _run(["--planner", "nowhere:default"])
    assert res.exit_code == 1 and "no model 'nowhere'" in res.stderr
    empty = tmp_path / "not-a-model"
    empty.mkdir()
    res = _run(["--planner", str(empty), "--rounds", "1", "--n-objects", "1"])
    assert res.exit_code != 0
    assert str(empty) in res.output + str(res.exception)  # the given folder was read
    res = _run(["--planner", "heuristic", "--planner", "heuristic:default"])
    assert res.exit_code == 1 and "the same row 'heuristic:default'" in res.stderr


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
    h, o = summary["results"]["heuristic:default"], summary["results"]["oracle"]
    for key in ("gsr", "dr"):
        assert h[key]["low"] <= h[key]["estimate"] <= h[key]["high"]
    assert o["paired"]["against"] == "heuristic:default" and "gsr_difference" in o["paired"]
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


def test_preset_rows_record_their_preset_and_a_changed_preset_starts_afresh(tmp_path):
    """A row's rounds are stored under its preset's digest: a preset file changed under the
    same name runs its rounds again instead of resuming another planner's."""
    out = tmp_path / "eval.json"
    preset = tmp_path / "twin.json"

    def write(**keys):
        preset.write_text(json.dumps({"format": "sbi_grasp.planner/1", "model": "packed_6dof",
                                      "name": "twin", "extends": "checked", "twin_check": True,
                                      **keys}))

    write(twin_density=800)
    args = ["--planner", str(preset), "--planner", "heuristic", "--rounds", "1", "--n-objects",
            "1", "--out", str(out)]
    res = _run(args)
    assert res.exit_code == 0, res.output
    summary = json.loads(out.read_text())
    row = summary["planners"]["packed_6dof:twin"]
    assert row["preset"]["twin_check"] is True and row["preset"]["twin_density"] == 800
    assert summary["results"]["heuristic:default"]["paired"]["against"] == "packed_6dof:twin"
    info = [a["info"] for r in summary["results"]["packed_6dof:twin"]["seeds"][0]["rounds"]
            for a in r["attempts"]]
    assert info and all(i["seconds_twin"] > 0 for i in info)
    folders = {p.name for p in (tmp_path / "eval.rounds").iterdir() if p.is_dir()}
    assert f"packed_6dof:twin-{row['digest']}" in folders
    write(twin_density=900)
    res = _run(args)
    assert res.exit_code == 0, res.output
    again = json.loads(out.read_text())["planners"]["packed_6dof:twin"]
    assert again["digest"] != row["digest"]
    assert len({p.name for p in (tmp_path / "eval.rounds").iterdir() if p.is_dir()}) == 3


def test_the_width_check_warns_in_piles(tmp_path):
    res = _run(["--planner", "packed_6dof", "--planner", "packed_6dof:pile", "--scenario",
                "pile", "--objects", str(tmp_path / "missing")])
    assert "warning: the width check of packed_6dof:default reads" in res.output
    assert "packed_6dof:pile" not in res.output
    assert res.exit_code != 0 and "object folder not found" in res.output
