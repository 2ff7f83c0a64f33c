"""The clutter-removal protocol: bookkeeping, random streams, planner errors, resuming.

The scene, camera and point clouds are real. Where the bookkeeping is what is under test the
grasp execution is scripted; the resume and oracle tests execute grasps in the simulator.
"""

import json

import numpy as np
import pytest

from sbi_grasp.evaluation import (
    PLANNER_ERROR,
    ClutterConfig,
    ConfigMismatchError,
    FunctionPlanner,
    OraclePlanner,
    RoundRecord,
    RoundStreams,
    Variant,
    run_evaluation,
    run_round,
    summarize_rounds,
)
from sbi_grasp.evaluation.protocol import AttemptRecord
from sbi_grasp.evaluation.store import store_folder
from sbi_grasp.heuristic import top_down_candidates
from sbi_grasp.sim.assets import object_set
from sbi_grasp.sim.world import World

GRASP = np.array([[0.15, 0.15, 0.1, 1, 0, 0, 0]])
PLANNER = FunctionPlanner("fixed", lambda points, rng: GRASP)


def _scripted(outcomes):
    script = iter(outcomes)

    def execute(scene, grasp):
        ok = next(script)
        body = scene.object_ids[0] if ok else -1
        return ok, "success" if ok else "slipped", body
    return execute


@pytest.fixture(scope="module")
def world():
    with World() as w:
        yield w


@pytest.fixture(scope="module")
def objects():
    return object_set(None, "test")


def test_successes_clear_the_table(world, objects):
    cfg = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200)
    rec = run_round(world, PLANNER, objects, RoundStreams(0, 0), cfg,
                    execute=_scripted([True] * 10))
    assert rec.stop == "cleared"
    assert rec.n_attempts == rec.successes == rec.removed == rec.placed
    assert len(rec.plan_seconds) == rec.n_attempts
    assert all(a.lifted is not None and len(a.camera_pose) == 7 for a in rec.attempts)


def test_consecutive_failures_end_a_round(world, objects):
    cfg = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200, max_consecutive_failures=2)
    rec = run_round(world, PLANNER, objects, RoundStreams(1, 0), cfg,
                    execute=_scripted([True, False, False, True]))
    assert rec.placed >= 2
    assert rec.stop == "failures"
    assert (rec.n_attempts, rec.successes, rec.removed) == (3, 1, 1)
    cfg3 = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200, max_consecutive_failures=3)
    rec3 = run_round(world, PLANNER, objects, RoundStreams(1, 0), cfg3,
                     execute=_scripted([False, False, True, False, False, False]))
    assert rec3.stop == "failures" and rec3.n_attempts == 6 and rec3.successes == 1
    # the same outcomes with a budget of 2 failures stop after the first two attempts
    rec2 = run_round(world, PLANNER, objects, RoundStreams(1, 0), cfg,
                     execute=_scripted([False, False, True]))
    assert rec2.stop == "failures" and rec2.n_attempts == 2 and rec2.successes == 0


def test_no_grasp_ends_a_round(world, objects):
    empty = FunctionPlanner("none", lambda points, rng: np.zeros((0, 7)))
    rec = run_round(world, empty, objects, RoundStreams(2, 0),
                    ClutterConfig(n_objects=2, rounds=1), execute=_scripted([]))
    assert rec.stop == "no_grasp" and rec.n_attempts == 0


def _attempt(ok: bool) -> AttemptRecord:
    return AttemptRecord(camera_pose=[0.0] * 7, grasp=None, outcome="success" if ok else "failure",
                         reason="", lifted=None, plan_seconds=1.0)


def test_summary_pools_rounds():
    rounds = [RoundRecord(placed=5, attempts=[_attempt(True)] * 3 + [_attempt(False)]),
              RoundRecord(placed=3, attempts=[_attempt(True)] * 3)]
    s = summarize_rounds(rounds)
    assert s.gsr == pytest.approx(6 / 7) and s.dr == pytest.approx(6 / 8)
    assert summarize_rounds([]).gsr == 0.0
    assert RoundRecord.from_dict(json.loads(json.dumps(rounds[0].to_dict()))) == rounds[0]


class _Recorder:
    """Records what it was shown; draws ``draws`` numbers from its generator per call."""

    def __init__(self, name, draws):
        self.name, self.draws, self.seen = name, draws, []

    def plan(self, points, rng):
        self.seen.append((points.copy(), rng.random(max(self.draws, 1))))
        return GRASP


def test_planners_share_scenes_views_and_noise_but_not_their_draws(world, objects):
    """Common random numbers: a planner that draws many numbers does not move the views."""
    cfg = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200,
                        max_consecutive_failures=3)
    quiet, greedy = _Recorder("quiet", 1), _Recorder("greedy", 10_000)
    recs = [run_round(world, p, objects, RoundStreams(5, 3), cfg,
                      execute=_scripted([False] * 3)) for p in (quiet, greedy)]
    poses = [[a.camera_pose for a in r.attempts] for r in recs]
    assert len(poses[0]) == 3 and poses[0] == poses[1]
    assert len({tuple(p) for p in poses[0]}) == 3  # a new view per attempt
    for (pa, _), (pb, _) in zip(quiet.seen, greedy.seen, strict=True):
        np.testing.assert_array_equal(pa, pb)  # same depth noise and resampling
    # each attempt's planner stream is its own: the same first draw for both planners
    assert [d[0] for _, d in quiet.seen] == [d[0] for _, d in greedy.seen]
    assert len({d[0] for _, d in quiet.seen}) == 3
    other = run_round(world, quiet, objects, RoundStreams(5, 4), cfg,
                      execute=_scripted([False] * 3))
    assert other.attempts[0].camera_pose != poses[0][0]  # another round, another view


def test_a_planner_error_is_an_attempt_and_the_round_goes_on(world, objects):
    calls = []

    def flaky(points, rng):
        calls.append(1)
        if len(calls) == 1:
            raise ValueError("0 of 4096 samples accepted")
        return GRASP

    cfg = ClutterConfig(n_objects=2, rounds=1, placement_attempts=200)
    rec = run_round(world, FunctionPlanner("flaky", flaky), objects, RoundStreams(0, 1), cfg,
                    execute=_scripted([True] * 5))
    first = rec.attempts[0]
    assert first.outcome == PLANNER_ERROR and "0 of 4096 samples accepted" in first.reason
    assert first.grasp is None and rec.attempts[1].outcome == "success"
    assert rec.stop == "cleared" and rec.successes == rec.placed

    def broken(points, rng):
        raise RuntimeError("no luck")

    rec = run_round(world, FunctionPlanner("broken", broken), objects, RoundStreams(0, 1), cfg,
                    execute=_scripted([]))
    assert rec.stop == "failures" and rec.n_attempts == cfg.max_consecutive_failures
    assert {a.outcome for a in rec.attempts} == {PLANNER_ERROR}


def test_pile_rounds(world, objects):
    cfg = ClutterConfig(n_objects=2, rounds=1, scenario="pile")
    rec = run_round(world, PLANNER, objects, RoundStreams(0, 0), cfg,
                    execute=_scripted([True] * 3))
    assert rec.placed >= 1 and rec.stop == "cleared"
    packed = run_round(world, PLANNER, objects, RoundStreams(0, 0),
                       ClutterConfig(n_objects=2, rounds=1), execute=_scripted([True] * 3))
    assert rec.attempts[0].camera_pose == packed.attempts[0].camera_pose  # same view stream


def test_unknown_dynamics_or_scenario_is_refused():
    with pytest.raises(ValueError, match="unknown dynamics 'mujoco'"):
        ClutterConfig(dynamics="mujoco")
    with pytest.raises(ValueError, match="unknown scenario 'shelf'"):
        ClutterConfig(scenario="shelf")


# ------------------------------------------------------------------ resumable runs


class _Interrupt(BaseException):
    pass


def _heuristic_factory(calls, interrupt_at=None):
    def make(variant):
        def plan(points, rng):
            calls.append(variant.key)
            if interrupt_at is not None and len(calls) == interrupt_at:
                raise _Interrupt  # a kill: not an Exception, so not a planner error
            return top_down_candidates(points)
        return FunctionPlanner(variant.key, plan)
    return make


def _decided(summary):
    """What the simulator decided (timings differ between runs)."""
    out = {}
    for key, r in summary["results"].items():
        out[key] = {k: v for k, v in r.items() if k not in ("plan_seconds_median", "seeds")}
        out[key]["rounds"] = [
            [{**d, "attempts": [{f: a[f] for f in a if f != "plan_seconds"}
                                for a in d["attempts"]]} for d in s["rounds"]]
            for s in r["seeds"]]
    return out


def test_a_killed_run_resumes_to_the_same_totals(tmp_path):
    cfg = ClutterConfig(n_objects=2, rounds=2, placement_attempts=50)
    variants = [Variant("a", "heuristic"), Variant("b", "heuristic")]
    full_calls = []
    full = run_evaluation(variants, cfg, [0], _heuristic_factory(full_calls),
                          out=tmp_path / "full.json", progress=False)
    n_full = len(full_calls)
    assert full["results"]["a"]["rounds"] == 2 and n_full >= 4

    out = tmp_path / "killed.json"
    with pytest.raises(_Interrupt):
        run_evaluation(variants, cfg, [0], _heuristic_factory([], interrupt_at=n_full - 2),
                       out=out, progress=False)
    stored = sorted(p.name for p in store_folder(out).rglob("round*.json"))
    assert 1 <= len(stored) < 4  # the kill came after some rounds, before the last
    resumed_calls = []
    resumed = run_evaluation(variants, cfg, [0], _heuristic_factory(resumed_calls), out=out,
                             progress=False)
    assert 0 < len(resumed_calls) < n_full  # only the unfinished rounds ran again
    assert _decided(resumed) == _decided(full)
    assert json.loads(out.read_text())["results"]["b"]["gsr"] == full["results"]["b"]["gsr"]
    # a rerun with everything finished runs nothing and writes the same file
    before = out.read_text()
    again = []
    run_evaluation(variants, cfg, [0], _heuristic_factory(again), out=out, progress=False)
    assert again == [] and out.read_text() == before
    # the paired difference of two copies of one planner is exactly zero
    d = resumed["results"]["b"]["paired"]["gsr_difference"]
    assert d["estimate"] == d["low"] == d["high"] == 0.0
    with pytest.raises(ConfigMismatchError, match="protocol.n_objects: 2 there, 3 now"):
        run_evaluation(variants, ClutterConfig(n_objects=3, rounds=2, placement_attempts=50),
                       [0], _heuristic_factory([]), out=out, progress=False)


def test_the_oracle_is_a_ceiling_for_the_heuristic(tmp_path):
    """Same rounds: the oracle tries the heuristic's grasp first, in the same first view.

    Tolerance: none on the first attempt of a round (same scene, view and noise; the oracle's
    trial restores the simulator's state, and pybullet replays a restored state exactly), and
    a trial that lifted an object must lift it again when executed.
    """
    cfg = ClutterConfig(n_objects=2, rounds=2, placement_attempts=50)
    variants = [Variant("heuristic", "heuristic"), Variant("oracle", "oracle")]

    def make(variant):
        if variant.planner == "oracle":
            return OraclePlanner(20)
        return FunctionPlanner("heuristic", lambda p, rng: top_down_candidates(p))

    s = run_evaluation(variants, cfg, [3], make, out=tmp_path / "o.json", progress=False)
    h_rounds = s["results"]["heuristic"]["seeds"][0]["rounds"]
    o_rounds = s["results"]["oracle"]["seeds"][0]["rounds"]
    for h, o in zip(h_rounds, o_rounds, strict=True):
        assert h["attempts"][0]["camera_pose"] == o["attempts"][0]["camera_pose"]
        if h["attempts"][0]["outcome"] == "success":
            assert o["attempts"][0]["outcome"] == "success"
        for a in o["attempts"]:
            if a["info"].get("found"):
                assert a["outcome"] == "success"
    assert s["results"]["oracle"]["gsr"]["estimate"] >= s["results"]["heuristic"]["gsr"]["estimate"]
    found = [a for o in o_rounds for a in o["attempts"] if a["info"].get("found")]
    assert found and s["results"]["oracle"]["successes"] >= len(found)


def test_the_oracle_tries_a_given_planners_candidates_first():
    rng = np.random.default_rng(0)
    points = rng.uniform([0.12, 0.12, 0.05], [0.16, 0.15, 0.11], (2048, 3))
    mine = np.array([[0.14, 0.13, 0.09, 1, 0, 0, 0], [0.14, 0.13, 0.08, 0, 1, 0, 0]], float)
    tried = []

    def trial(grasps):  # lifts an object with the sixth candidate only
        start = sum(len(t) for t in tried)
        tried.append(grasps)
        return np.arange(start, start + len(grasps)) == 5

    oracle = OraclePlanner(12, batch=4, planner=FunctionPlanner("mine", lambda p, r: mine))
    out = oracle.plan_with_trials(points, np.random.default_rng(1), trial)
    np.testing.assert_array_equal(tried[0][:2], mine)
    np.testing.assert_array_equal(out[0], np.concatenate(tried)[5])
    assert oracle.last_info == {"tried": 6, "found": True} and len(out) == 12
    assert [len(t) for t in tried] == [4, 8]


def test_a_stored_run_replays_to_the_same_views_and_outcomes(tmp_path):
    from sbi_grasp.evaluation.protocol import replay_run

    cfg = ClutterConfig(n_objects=3, rounds=3, placement_attempts=50)
    summary = run_evaluation([Variant("heuristic", "heuristic")], cfg, [4],
                             _heuristic_factory([]), out=tmp_path / "run.json", progress=False)
    summary = json.loads((tmp_path / "run.json").read_text())  # as a user reloads it
    recorded = [a for r in summary["results"]["heuristic"]["seeds"][0]["rounds"]
                for a in r["attempts"]]
    assert len(recorded) >= 3
    seen, differ = [], []

    def returning(gen):
        differ.append((yield from gen))

    for rep in returning(replay_run(summary)):
        assert rep.row == "heuristic" and rep.seed == 4 and rep.attempt == recorded[len(seen)]
        # the same view: the deterministic heuristic plans the recorded grasp from it again
        np.testing.assert_allclose(top_down_candidates(rep.points)[0], rep.attempt["grasp"],
                                   atol=1e-9)
        seen.append(rep.index)
    assert len(seen) == len(recorded) and differ == [0]
