"""Tests of the bounded RRT-Connect path and the Cartesian approach."""

from __future__ import annotations

import numpy as np
import pytest

from sbi_grasp.geometry import TOP_DOWN, pose_matrix
from sbi_grasp.reach.arm import ArmWorld
from sbi_grasp.reach.ik import solve_ik
from sbi_grasp.reach.path import approach_path, edge_free, interpolate, plan_path

GOAL = np.array([0.28, 0.30, 0.12, *TOP_DOWN])  # off to the side: joint 1 turns


@pytest.fixture()
def blocked(panda):
    """A home → goal sweep of joint 1 with an 8 cm box where the hand passes half-way."""
    goal = panda.home.copy()
    goal[0] += 1.6
    mid = panda.tcp_pose(0.5 * (panda.home + goal))[:3, 3]
    box = panda.add_box((0.04, 0.04, 0.04), mid)
    yield goal, box
    panda.clear_boxes()


def _min_distance(aw: ArmWorld, q: np.ndarray, body: int) -> float:
    aw.set_config(q)
    pts = aw.world.p.getClosestPoints(aw.body, body, 0.5)
    return min(pt[8] for pt in pts) if pts else np.inf


def test_interpolate_bounds_the_joint_step():
    path = np.array([[0.0, 0.0], [1.0, -0.5], [1.0, 0.2]])
    dense = interpolate(path, 0.1)
    assert np.abs(np.diff(dense, axis=0)).max() <= 0.1 + 1e-12
    for w in path:  # every waypoint is kept
        assert np.isclose(np.abs(dense - w).sum(1), 0).any()
    with pytest.raises(ValueError, match="resolution"):
        interpolate(path, 0.0)


def test_path_goes_around_a_box_without_contact(panda, blocked):
    goal, box = blocked
    assert not panda.in_collision(panda.home) and not panda.in_collision(goal)
    assert not edge_free(panda, panda.home, goal, 0.02)  # the direct segment is blocked
    r = plan_path(panda, panda.home, goal, seed=0, timeout=5.0)
    assert r.success, r
    np.testing.assert_allclose(r.path[0], panda.home)
    np.testing.assert_allclose(r.path[-1], goal)
    # Every configuration along the path (finer than the planner's own checks), measured
    # directly with pybullet's getClosestPoints against the box and the table.
    for q in interpolate(r.path, 0.005):
        assert _min_distance(panda, q, box) >= 0.0
        assert panda.within_limits(q)
    table_links = [pt for q in interpolate(r.path, 0.02)
                   for pt in panda.contacts(q) if pt[0] == "table"]
    assert not table_links


def test_same_seed_same_path(panda, blocked):
    goal, _ = blocked
    a = plan_path(panda, panda.home, goal, seed=5, timeout=5.0)
    b = plan_path(panda, panda.home, goal, seed=5, timeout=5.0)
    assert a.success and b.success
    np.testing.assert_array_equal(a.path, b.path)


def test_timeout_is_reported_not_hung(panda, blocked):
    goal, _ = blocked
    r = plan_path(panda, panda.home, goal, seed=0, timeout=1e-3)
    assert not r.success and r.reason == "timeout" and r.path is None
    assert r.seconds < 0.5


def test_goal_in_collision_is_reported(panda):
    goal = solve_ik(panda, GOAL, seed=0).q_joints
    panda.add_box((0.02, 0.02, 0.02), panda.tcp_pose(goal)[:3, 3] + [0.0, 0.0, 0.15])
    try:
        r = plan_path(panda, panda.home, goal, seed=0)
        assert not r.success and r.reason == "goal_in_collision"
    finally:
        panda.clear_boxes()
    with pytest.raises(ValueError, match="joint limits"):
        plan_path(panda, panda.home, panda.upper + 1.0)


def test_approach_is_straight_and_verified(panda):
    q = solve_ik(panda, GOAL, seed=0).q_joints
    r = approach_path(panda, q, GOAL, distance=0.05, step=0.01)
    assert r.success and len(r.path) == 6
    T_goal = pose_matrix(GOAL[:3], GOAL[3:])
    offsets = []
    for qk in r.path:
        T = panda.tcp_pose(qk)
        d = T_goal[:3, 3] - T[:3, 3]
        # on the approach axis (within 1 mm), orientation kept
        assert np.linalg.norm(d - T_goal[:3, 2] * (d @ T_goal[:3, 2])) < 1e-3
        assert np.allclose(T[:3, :3], T_goal[:3, :3], atol=0.02)
        offsets.append(d @ T_goal[:3, 2])
    np.testing.assert_allclose(offsets, np.linspace(0.05, 0.0, 6), atol=1e-3)
