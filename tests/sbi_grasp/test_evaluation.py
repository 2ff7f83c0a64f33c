"""Bookkeeping of the clutter-removal protocol on scripted grasp outcomes.

The scene, camera and point clouds are real; only the grasp execution is scripted, because the
bookkeeping (GSR, DR, stop conditions) is what is under test.
"""

import numpy as np
import pytest

from sbi_grasp.evaluation import ClutterConfig, FunctionPlanner, run_round, summarize_rounds
from sbi_grasp.sim.assets import object_set
from sbi_grasp.sim.world import World

PLANNER = FunctionPlanner("fixed", lambda points, rng: np.array([[0.15, 0.15, 0.1, 1, 0, 0, 0]]))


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


def test_successes_clear_the_table(world):
    cfg = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200)
    rec = run_round(world, PLANNER, object_set(None, "test"), np.random.default_rng(0), cfg,
                    execute=_scripted([True] * 10))
    assert rec.stop == "cleared"
    assert rec.attempts == rec.successes == rec.removed == rec.placed
    assert len(rec.plan_seconds) == rec.attempts


def test_consecutive_failures_end_a_round(world):
    cfg = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200, max_consecutive_failures=2)
    rec = run_round(world, PLANNER, object_set(None, "test"), np.random.default_rng(1), cfg,
                    execute=_scripted([True, False, False, True]))
    assert rec.placed >= 2
    assert rec.stop == "failures"
    assert (rec.attempts, rec.successes, rec.removed) == (3, 1, 1)
    cfg3 = ClutterConfig(n_objects=3, rounds=1, placement_attempts=200, max_consecutive_failures=3)
    rec3 = run_round(world, PLANNER, object_set(None, "test"), np.random.default_rng(1), cfg3,
                     execute=_scripted([False, False, True, False, False, False]))
    assert rec3.stop == "failures" and rec3.attempts == 6 and rec3.successes == 1
    # the same outcomes with a budget of 2 failures stop after the first two attempts
    rec2 = run_round(world, PLANNER, object_set(None, "test"), np.random.default_rng(1), cfg,
                     execute=_scripted([False, False, True]))
    assert rec2.stop == "failures" and rec2.attempts == 2 and rec2.successes == 0


def test_no_grasp_ends_a_round(world):
    empty = FunctionPlanner("none", lambda points, rng: np.zeros((0, 7)))
    rec = run_round(world, empty, object_set(None, "test"), np.random.default_rng(2),
                    ClutterConfig(n_objects=2, rounds=1), execute=_scripted([]))
    assert rec.stop == "no_grasp" and rec.attempts == 0


def test_summary_pools_rounds():
    from sbi_grasp.evaluation import RoundRecord

    rounds = [RoundRecord(placed=5, attempts=4, successes=3, removed=3, plan_seconds=[1.0]),
              RoundRecord(placed=3, attempts=3, successes=3, removed=3, plan_seconds=[3.0])]
    s = summarize_rounds(rounds)
    assert s.gsr == pytest.approx(6 / 7) and s.dr == pytest.approx(6 / 8)
    assert s.plan_seconds_median == pytest.approx(2.0)
    assert summarize_rounds([]).gsr == 0.0
