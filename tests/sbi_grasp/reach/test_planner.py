"""Tests of the reachability-aware planner wrapper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sbi_grasp.evaluation import FunctionPlanner, Planner
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN, matrix_to_quat, pose_matrix, quat_angle
from sbi_grasp.reach.arm import panda_arm
from sbi_grasp.reach.ik import flip_grasp
from sbi_grasp.reach.planner import ReachablePlanner

REACHABLE = np.array([0.15, 0.15, 0.15, *TOP_DOWN])
# Approach straight up (+z) from under the table: the hand would have to be inside the table.
FROM_BELOW = np.array([0.15, 0.15, 0.10, 0.0, 0.0, 0.0, 1.0])
# Far outside the Panda's reach (1.5 m from its base).
FAR = np.array([1.1, 0.15, 0.15, *TOP_DOWN])
# A small cloud: a 4 cm cube of points under the reachable grasp.
CLOUD = np.random.default_rng(0).uniform([0.13, 0.13, TABLE_HEIGHT], [0.17, 0.17, 0.13], (300, 3))


@pytest.fixture(scope="module")
def wrapped():
    candidates = np.stack([FROM_BELOW, FAR, REACHABLE])
    planner = ReachablePlanner(FunctionPlanner("fixed", lambda points, rng: candidates))
    yield planner
    planner.close()


def test_skips_unreachable_first_candidates_and_records_them(wrapped):
    assert isinstance(wrapped, Planner)
    out = wrapped.plan(CLOUD, np.random.default_rng(1))
    assert out.shape == (1, 7)
    np.testing.assert_array_equal(out[0], REACHABLE)  # the candidate itself, unchanged
    rec = wrapped.history[-1]
    reached = rec["grasp_reached"]
    np.testing.assert_allclose(reached[:3], REACHABLE[:3])
    assert min(quat_angle(reached[3:], REACHABLE[3:]),
               quat_angle(reached[3:], flip_grasp(REACHABLE)[3:])) < 1e-6
    assert rec["first_choice_reachable"] is False
    assert rec["checked"] == 3 and rec["chosen"] == 2 and rec["reachable"] == 1
    assert rec["reasons"][0].startswith("ik_") and rec["reasons"][1] == "ik_no_solution"
    assert rec["reasons"][2] == "ok"
    # the recorded trajectory starts at home and ends at a configuration that reaches the grasp
    traj = rec["trajectory"]
    aw = wrapped.arm_world
    np.testing.assert_allclose(traj[0], aw.home)
    T = aw.tcp_pose(traj[-1])
    assert np.linalg.norm(T[:3, 3] - reached[:3]) < 1e-3
    assert quat_angle(matrix_to_quat(T[:3, :3]), reached[3:]) < math.radians(1.0)
    # the pregrasp waypoint is 5 cm back along the approach axis
    T_pre = aw.tcp_pose(traj[-6])
    np.testing.assert_allclose(T_pre[:3, 3], reached[:3] - 0.05 * pose_matrix(
        reached[:3], reached[3:])[:3, 2], atol=1e-3)


def test_does_not_draw_from_the_harness_rng(wrapped):
    # The harness's stream (viewpoints, scenes) must be the same with and without the wrapper.
    rng, ref = np.random.default_rng(9), np.random.default_rng(9)
    wrapped.plan(CLOUD, rng)
    assert rng.random() == ref.random()


def test_budget_of_candidates_and_empty_answers(wrapped):
    limited = ReachablePlanner(wrapped.planner, max_candidates=2)
    try:
        out = limited.plan(CLOUD, np.random.default_rng(0))
        assert out.shape == (0, 7)  # the paper's "unreachable in a row" failure
        assert limited.history[-1]["checked"] == 2 and limited.history[-1]["chosen"] is None
    finally:
        limited.close()
    none = ReachablePlanner(FunctionPlanner("none", lambda points, rng: np.zeros((0, 7))))
    try:
        assert none.plan(CLOUD, np.random.default_rng(0)).shape == (0, 7)
        assert none.history[-1]["first_choice_reachable"] is None
    finally:
        none.close()


def test_bad_inputs():
    with pytest.raises(ValueError, match="out of reach"):
        ReachablePlanner(FunctionPlanner("x", lambda p, r: REACHABLE[None]),
                         arm=panda_arm(base=(2.0, 0.15, 0.05)))
    bad = ReachablePlanner(FunctionPlanner("bad", lambda p, r: np.array([[0.1, 0.1, 0.1, 1, 1,
                                                                          0, 0]])))
    try:
        with pytest.raises(ValueError, match="not unit"):
            bad.plan(CLOUD, np.random.default_rng(0))
    finally:
        bad.close()
    with pytest.raises(TypeError, match="plan"):
        ReachablePlanner(object())


def test_same_seed_same_trajectory_without_a_clock():
    # The path search is bounded by iterations, not seconds: two planners with one seed give
    # the same trajectory, and the default sets no wall-clock limit at all.
    runs = []
    for _ in range(2):
        planner = ReachablePlanner(FunctionPlanner("fixed", lambda points, rng: REACHABLE[None]),
                                   seed=7)
        assert planner.path_timeout is None
        try:
            planner.plan(CLOUD, np.random.default_rng(0))
            runs.append(planner.history[-1]["trajectory"])
        finally:
            planner.close()
    np.testing.assert_array_equal(runs[0], runs[1])
