"""Tests of the verified inverse kinematics against pybullet's forward kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sbi_grasp.geometry import (
    TOP_DOWN,
    matrix_to_quat,
    pose_matrix,
    quat_angle,
    quat_from_axis_angle,
    quat_multiply,
)
from sbi_grasp.reach.arm import ArmWorld
from sbi_grasp.reach.ik import flip_grasp, solve_ik


def _fk_tcp(aw: ArmWorld, q: np.ndarray) -> np.ndarray:
    """TCP pose read directly from pybullet (independent of ArmWorld.tcp_pose)."""
    p = aw.world.p
    for j, v in zip(aw.joint_indices, q, strict=True):
        p.resetJointState(aw.body, j, float(v))
    s = p.getLinkState(aw.body, aw.ee_index, computeForwardKinematics=True)
    return pose_matrix(s[4], s[5]) @ aw.arm.T_ee_tcp


def _check_verified(aw: ArmWorld, q: np.ndarray, h: np.ndarray) -> None:
    T = _fk_tcp(aw, q)
    assert np.linalg.norm(T[:3, 3] - h[:3]) < 1e-3
    assert quat_angle(matrix_to_quat(T[:3, :3]), h[3:]) < math.radians(1.0)
    assert np.all(q >= aw.lower) and np.all(q <= aw.upper)


def test_reachable_grasps_verified_by_forward_kinematics(panda):
    # Targets made by pybullet's FK of random configurations (so they are reachable) whose TCP
    # lies above the table and within 0.7 m of the base axis (away from the fully stretched,
    # singular edge of reach), plus tilted grasps in the workspace.
    rng = np.random.default_rng(3)
    targets = []
    while len(targets) < 6:
        q = rng.uniform(panda.lower, panda.upper)
        T = _fk_tcp(panda, q)
        reach = np.linalg.norm(T[:2, 3] - np.asarray(panda.arm.base_position[:2]))
        if T[2, 3] > 0.15 and reach < 0.7 and not panda.in_collision(q):
            targets.append(np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])]))
    tilt = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(0.5))
    targets.append(np.array([0.1, 0.2, 0.15, *quat_multiply(tilt, np.array(TOP_DOWN))]))
    targets.append(np.array([0.25, 0.05, 0.1, *TOP_DOWN]))
    for h in targets:
        r = solve_ik(panda, h, restarts=16, seed=0)
        assert r.reachable, (h, r)
        assert r.position_error < 1e-3 and r.angle_error < math.radians(1.0)
        _check_verified(panda, r.q_joints, h)


def test_pose_out_of_reach_is_reported_not_raised(panda):
    r = solve_ik(panda, np.array([1.5, 0.15, 0.2, *TOP_DOWN]), restarts=3, seed=0)
    assert not r.reachable and r.q_joints is None and r.reason == "no_solution"
    assert r.position_error > 0.3  # the arm falls about 0.7 m short


def test_solution_in_the_table_is_rejected(panda):
    # TCP 2 cm under the table top: kinematically reachable, but the hand would be in the table.
    h = np.array([0.15, 0.15, 0.03, *TOP_DOWN])
    free = solve_ik(panda, h, seed=0, check_collisions=False)
    assert free.reachable
    r = solve_ik(panda, h, seed=0)
    assert not r.reachable and r.reason == "collision"


def test_bad_grasps_raise_value_error(panda):
    with pytest.raises(ValueError, match="not unit"):
        solve_ik(panda, np.array([0.15, 0.15, 0.15, 1.0, 0.2, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        solve_ik(panda, np.array([0.15, np.nan, 0.15, *TOP_DOWN]))
    with pytest.raises(ValueError, match="shape"):
        solve_ik(panda, np.zeros(6))
    with pytest.raises(ValueError, match="rotation"):
        solve_ik(panda, np.diag([1.0, 1.0, -1.0, 1.0]))


def test_flip_is_a_half_turn_about_the_approach_axis():
    q = np.array([0.3, 0.1, 0.9, 0.2])
    h = np.array([0.1, 0.2, 0.15, *(q / np.linalg.norm(q))])
    f = flip_grasp(h)
    R, Rf = pose_matrix(h[:3], h[3:])[:3, :3], pose_matrix(f[:3], f[3:])[:3, :3]
    np.testing.assert_allclose(f[:3], h[:3])
    np.testing.assert_allclose(Rf[:, 2], R[:, 2], atol=1e-12)
    np.testing.assert_allclose(Rf[:, :2], -R[:, :2], atol=1e-12)


def test_symmetric_accepts_the_flipped_twin(panda):
    # Top-down with the fingers along x of F_S, turned so that the wrist would need joint 7
    # beyond its limit in one of the two twins; with symmetric=True a twin is returned that
    # verifies, and it is either the grasp or its flip.
    h = np.array([0.15, 0.15, 0.15, *TOP_DOWN])
    r = solve_ik(panda, h, seed=0, symmetric=True)
    assert r.reachable
    same = quat_angle(r.grasp[3:], h[3:]) < 1e-6
    flipped = quat_angle(r.grasp[3:], flip_grasp(h)[3:]) < 1e-6
    assert same or flipped
    _check_verified(panda, r.q_joints, r.grasp)


def test_seeded_restarts_are_reproducible(panda):
    h = np.array([0.05, 0.28, 0.08, *TOP_DOWN])
    a = solve_ik(panda, h, seed=7, start=panda.upper - 0.1)
    b = solve_ik(panda, h, seed=7, start=panda.upper - 0.1)
    assert a.reachable == b.reachable
    if a.reachable:
        np.testing.assert_array_equal(a.q_joints, b.q_joints)
