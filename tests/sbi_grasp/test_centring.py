"""Centring grasps along the fingers' width over what they close on."""

from __future__ import annotations

import numpy as np
import pytest

from sbi_grasp.centring import CentredPlanner, centre_grasps
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN, quat_to_matrix

TOP = TABLE_HEIGHT + 0.06


def _bar(x0, x1, y=0.15, width=0.03, spacing=0.002):
    """Points on the top face of a bar from x0 to x1 (a top-down camera's view of it)."""
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1e-9, spacing),
                         np.arange(y - width / 2, y + width / 2 + 1e-9, spacing))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, TOP)], 1)


def _grasp(x, y=0.15, depth=0.012):
    # TOP_DOWN: the hand's x axis along the world's x, closing along the world's y
    return np.array([x, y, TOP - depth, *TOP_DOWN])


def test_hand_axes_of_the_fixture():
    R = quat_to_matrix(np.array(TOP_DOWN)[None])[0]
    np.testing.assert_allclose(np.abs(R[:, 0]), [1, 0, 0], atol=1e-12)


def test_a_grasp_near_one_end_moves_to_the_middle_of_the_bar():
    cloud = _bar(0.10, 0.16)  # middle at 0.13
    g = np.stack([_grasp(0.15), _grasp(0.13), _grasp(0.105)])
    out, shift = centre_grasps(cloud, g, max_shift=0.03)
    np.testing.assert_allclose(out[:, 0], 0.13, atol=1e-9)
    np.testing.assert_allclose(shift, [-0.02, 0.0, 0.025], atol=1e-9)
    np.testing.assert_array_equal(out[:, 1:], g[:, 1:])  # only along the hand's x axis


def test_the_run_under_the_grasp_is_the_one_centred_on():
    """Two bars 2 cm apart along x: each grasp centres on its own bar, not on both."""
    cloud = np.concatenate([_bar(0.05, 0.09), _bar(0.11, 0.17)])
    out, _ = centre_grasps(cloud, np.stack([_grasp(0.085), _grasp(0.115)]), max_shift=0.03)
    np.testing.assert_allclose(out[:, 0], [0.07, 0.14], atol=1e-9)


def test_limits_leave_grasps_in_place_or_bounded():
    cloud = _bar(0.00, 0.30)  # the middle is 0.13 away from a grasp at 0.02 ...
    out, shift = centre_grasps(cloud, _grasp(0.02)[None], window=0.3, max_shift=0.03)
    assert shift[0] == 0.0  # ... farther than max_shift: left where it is
    assert centre_grasps(cloud, _grasp(0.02)[None], window=0.3, max_shift=0.2)[1][0] == (
        pytest.approx(0.13))
    far = _grasp(0.15, y=0.25)[None]  # nothing between the fingers
    out, shift = centre_grasps(cloud, far)
    assert shift[0] == 0.0 and np.array_equal(out, far)
    # points above the palm or beside the fingers are not between them
    high = _grasp(0.15, depth=-0.05)[None]
    assert centre_grasps(_bar(0.10, 0.14), high)[1][0] == 0.0


def test_bad_input_is_refused():
    g = _grasp(0.1)[None]
    with pytest.raises(ValueError, match="points"):
        centre_grasps(np.zeros((5, 2)), g)
    with pytest.raises(ValueError, match="max_shift"):
        centre_grasps(_bar(0.1, 0.2), g, max_shift=0.0)
    with pytest.raises(ValueError, match="shape"):
        centre_grasps(_bar(0.1, 0.2), g[:, :6])


def test_centred_planner_keeps_the_ranking_and_the_inner_planner_reachable():
    class Fixed:
        name = "fixed"

        def plan(self, points, rng):
            return np.stack([_grasp(0.15), _grasp(0.105)])

        def occupancy_probability(self, points, queries):
            return np.zeros(len(queries))

    planner = CentredPlanner(Fixed(), max_shift=0.03)
    out = planner.plan(_bar(0.10, 0.16), None)
    np.testing.assert_allclose(out[:, 0], [0.13, 0.13], atol=1e-9)
    assert planner.last["centre_shift"] == pytest.approx(-0.02)
    assert planner.name == "fixed, centred"
    assert planner.occupancy_probability(None, np.zeros((3, 3))).shape == (3,)
