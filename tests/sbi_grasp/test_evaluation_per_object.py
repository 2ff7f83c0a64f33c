"""Per-object removal rates: which objects the planners remove, and which never.

Real scenes and real grasp execution in pybullet (tiny rounds); the records of old runs
without the placed objects' names are reported as such, not guessed.
"""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from sbi_grasp.cli import main
from sbi_grasp.evaluation import (
    ClutterConfig,
    FunctionPlanner,
    Variant,
    binomial_interval,
    format_per_object,
    per_object_removal,
    run_evaluation,
    summarize,
)
from sbi_grasp.heuristic import top_down_candidates

# a grasp high above the table's corner: it closes on air, never lifts anything
AIR = np.array([[0.02, 0.02, 0.28, 1, 0, 0, 0]])


def _make(variant):
    if variant.planner == "air":
        return FunctionPlanner("air", lambda points, rng: AIR)
    return FunctionPlanner("heuristic", lambda points, rng: top_down_candidates(points))


def _rounds(summary, key):
    return [d for s in summary["results"][key]["seeds"] for d in s["rounds"]]


def test_per_object_counts_follow_the_executed_grasps(tmp_path):
    cfg = ClutterConfig(n_objects=3, rounds=3, placement_attempts=50)
    variants = [Variant("heuristic", "heuristic"), Variant("air", "air")]
    s = run_evaluation(variants, cfg, [2], _make, out=tmp_path / "e.json", progress=False)
    h, air = s["results"]["heuristic"], s["results"]["air"]
    # both planners met the same scenes, so the same objects were placed
    placed_h = [d["objects"] for d in _rounds(s, "heuristic")]
    assert placed_h == [d["objects"] for d in _rounds(s, "air")]
    assert [len(o) for o in placed_h] == [d["placed"] for d in _rounds(s, "heuristic")]

    po = h["per_object"]
    assert po["rounds"] == 3
    assert sum(o["placed"] for o in po["objects"].values()) == h["placed"]
    assert sum(o["removed"] for o in po["objects"].values()) == h["removed"] == h["successes"]
    lifted = {a["lifted"] for d in _rounds(s, "heuristic") for a in d["attempts"]
              if a["outcome"] == "success"}
    assert lifted and lifted <= set(po["objects"])  # the heuristic lifts something in 3 rounds
    assert po["never_removed"] == sorted(set(po["objects"]) - lifted)
    for o in po["objects"].values():
        r = o["rate"]
        assert r["low"] <= r["estimate"] == pytest.approx(100 * o["removed"] / o["placed"])
        assert r["estimate"] <= r["high"]

    # a planner grasping the air removes nothing: every placed object is never removed
    assert air["successes"] == 0
    assert {a["outcome"] for d in _rounds(s, "air") for a in d["attempts"]} == {"failure"}
    assert air["per_object"]["never_removed"] == sorted({n for o in placed_h for n in o})
    assert all(o["removed"] == 0 for o in air["per_object"]["objects"].values())

    # every executed grasp names the object it was aimed at, one of its round's objects; a
    # lifted object is the one aimed at; the failures aimed at the objects add up
    for key in ("heuristic", "air"):
        for d in _rounds(s, key):
            for a in d["attempts"]:
                assert a["aimed"] in d["objects"]
                if a["outcome"] == "success":
                    assert a["aimed"] == a["lifted"]
        failed = sum(a["outcome"] != "success" for d in _rounds(s, key) for a in d["attempts"])
        po_k = s["results"][key]["per_object"]
        assert po_k["unaimed_failures"] == 0
        assert sum(sum(o["failures"].values()) for o in po_k["objects"].values()) == failed
    assert sum(sum(o["failures"].values()) for o in air["per_object"]["objects"].values()) \
        == air["attempts"] > 0

    text = "\n".join(format_per_object(s))
    assert "never removed by air (" in text
    assert "failures aimed at, air (the most of " in text
    for name in po["objects"]:
        assert name in text
    # the summary file holds the same per-object figures
    assert json.loads((tmp_path / "e.json").read_text())["results"]["heuristic"][
        "per_object"] == po


def test_the_cli_prints_the_per_object_table(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SBI_GRASP_OBJECTS", raising=False)
    monkeypatch.delenv("SBI_GRASP_HAND", raising=False)
    args = ["evaluate", "--planner", "heuristic", "--rounds", "1", "--n-objects", "2",
            "--out", str(tmp_path / "c.json")]
    res = CliRunner().invoke(main, [*args, "--per-object"])
    assert res.exit_code == 0, res.output
    po = json.loads((tmp_path / "c.json").read_text())["results"]["heuristic:default"]["per_object"]
    for name, o in po["objects"].items():
        assert f"{o['removed']}/{o['placed']}" in next(
            line for line in res.output.splitlines() if line.startswith(name))
    assert "never removed by heuristic" in res.output
    # without the flag the table is not printed; the JSON has it all the same
    plain = CliRunner().invoke(main, args)
    assert plain.exit_code == 0 and "never removed by" not in plain.output


def _record(objects, lifted, **extra):
    d = {"variant": "v", "planner": "p", "seed": 0, "round": 0, "placed": 2,
         "n_attempts": len(lifted), "successes": sum(x is not None for x in lifted),
         "removed": sum(x is not None for x in lifted), "stop": "failures",
         "attempts": [{"outcome": "failure" if x is None else "success", "lifted": x,
                       "reason": "slipped" if x is None else "success", "plan_seconds": 0.1,
                       "camera_pose": [0.0] * 7, "grasp": None, "info": {}} for x in lifted],
         **extra}
    if objects is not None:
        d["objects"] = objects
    return d


def test_rounds_without_names_are_reported_and_bad_records_refused():
    cfg = ClutterConfig(n_objects=2, rounds=2)
    v = [Variant("v", "p")]
    old = {("v", 0, 0): _record(None, ["a", None]), ("v", 0, 1): _record(None, [None])}
    s = summarize(v, cfg, [0], old)
    po = s["results"]["v"]["per_object"]
    assert po["objects"] is None and "2 of 2 rounds" in po["unavailable"]
    assert s["results"]["v"]["gsr"]["estimate"] == pytest.approx(100 / 3)  # the rest still reads
    assert "no per-object figures" in format_per_object(s)[0]

    # an object placed twice and removed twice is fine; lifted more often than placed is not
    ok = per_object_removal([_record(["a", "a"], ["a", "a"]), _record(["a", "b"], [None])])
    assert ok["objects"]["a"]["placed"] == 3 and ok["objects"]["a"]["removed"] == 2
    assert ok["never_removed"] == ["b"]
    # records without an aim (older runs) count their failures apart, not against an object
    assert ok["unaimed_failures"] == 0  # the failed attempt has no grasp: neither
    aimed = _record(["a", "b"], [None, None])
    aimed["attempts"][0].update(grasp=[0.0] * 7, aimed="b")
    aimed["attempts"][1].update(grasp=[0.0] * 7)
    two = per_object_removal([aimed])
    assert two["objects"]["b"]["failures"] == {"slipped": 1}
    assert two["objects"]["a"]["failures"] == {} and two["unaimed_failures"] == 1
    with pytest.raises(ValueError, match="more often than it placed"):
        per_object_removal([_record(["a", "b"], ["a", "a"])])


def test_the_binomial_interval_is_exact_at_the_edges():
    # 0 of n: the upper bound solves (1 - p)^n = 0.025; n of n mirrors it
    for n in (1, 6, 40):
        top = 1 - 0.025 ** (1 / n)
        assert binomial_interval(0, n).high == pytest.approx(top, rel=1e-9)
        assert binomial_interval(n, n).low == pytest.approx(1 - top, rel=1e-9)
    i = binomial_interval(3, 7)
    assert 0 < i.low < 3 / 7 < i.high < 1
    with pytest.raises(ValueError, match="successes <= trials"):
        binomial_interval(4, 3)
