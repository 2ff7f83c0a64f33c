import numpy as np
import pytest
import torch

from sbi_grasp import geometry as g


def test_matrix_round_trip_ignores_sign():
    rng = np.random.default_rng(0)
    q = g.random_quat(500, rng)
    R = g.quat_to_matrix(q)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    q2 = g.matrix_to_quat(R)
    assert np.allclose(np.abs((q * q2).sum(-1)), 1.0, atol=1e-10)
    assert np.allclose(g.quat_to_matrix(-q), R)


def test_torch_matches_numpy_and_has_gradients():
    rng = np.random.default_rng(1)
    q = g.random_quat(10, rng)
    qt = torch.tensor(q, requires_grad=True)
    R = g.quat_to_matrix(qt)
    assert np.allclose(R.detach().numpy(), g.quat_to_matrix(q))
    R.sum().backward()
    assert torch.isfinite(qt.grad).all()
    assert np.allclose(g.matrix_to_quat(R.detach()).numpy(), g.matrix_to_quat(g.quat_to_matrix(q)))


def test_multiply_composes_rotations():
    rng = np.random.default_rng(2)
    a, b = g.random_quat(20, rng), g.random_quat(20, rng)
    lhs = g.quat_to_matrix(g.quat_multiply(a, b))
    rhs = g.quat_to_matrix(a) @ g.quat_to_matrix(b)
    assert np.allclose(lhs, rhs, atol=1e-12)
    assert np.allclose(g.quat_angle(g.quat_multiply(a, g.quat_conjugate(a)),
                                    np.array([0, 0, 0, 1.0])), 0, atol=1e-6)


def test_top_down_points_down():
    z = g.quat_to_matrix(np.array(g.TOP_DOWN))[:, 2]
    assert np.allclose(z, [0, 0, -1])


def test_random_quat_is_uniform_chi2():
    # χ² test on the distribution of |w| (uniform on S³ ⇒ density of w ∝ sqrt(1 - w²)); the
    # cell probabilities come from the exact CDF. 10 cells, p-value threshold 1e-3.
    from scipy import stats
    rng = np.random.default_rng(3)
    w = np.abs(g.random_quat(20000, rng)[:, 3])
    edges = np.linspace(0, 1, 11)
    cdf = (2 / np.pi) * (edges * np.sqrt(1 - edges**2) + np.arcsin(edges))
    expected = np.diff(cdf) * len(w)
    observed, _ = np.histogram(w, edges)
    assert stats.chisquare(observed, expected).pvalue > 1e-3


def test_pose_inverse():
    rng = np.random.default_rng(4)
    T = g.pose_matrix(rng.normal(size=3), g.random_quat(1, rng)[0])
    assert np.allclose(T @ g.pose_inverse(T), np.eye(4))


@pytest.mark.parametrize("h, msg", [
    (np.zeros((3, 6)), "shape"),
    (np.array([[0.1, 0.1, 0.1, 0, 0, 0, np.nan]]), "NaN"),
    (np.array([[0.1, 0.1, 0.1, 0, 0, 0, 0.0]]), "zero quaternion"),
    (np.array([[0.1, 0.1, 0.1, 0, 0, 0, 2.0]]), "not unit"),
    (np.array([[0.5, 0.1, 0.1, 0, 0, 0, 1.0]]), "outside the workspace"),
])
def test_check_grasps_names_the_problem(h, msg):
    with pytest.raises(ValueError, match=msg):
        g.check_grasps(h, g.Workspace())


def test_yaw_zero_is_top_down_and_yaw_rotates_about_z():
    q0 = g.yaw_to_quat(np.array([1.0, 0.0]))
    assert g.quat_angle(q0, np.array(g.TOP_DOWN)) < 1e-7
    th = 0.7
    q = g.yaw_to_quat(np.array([np.cos(th), np.sin(th)]))
    assert abs(g.quat_angle(q, q0) - th) < 1e-7
    R = g.yaw_to_matrix(torch.tensor([[np.cos(th), np.sin(th)]]))
    assert torch.allclose(R[0, :, 2], torch.tensor([0, 0, -1.0], dtype=R.dtype))


@pytest.mark.parametrize("dof", [6, 4])
def test_random_grasps_are_uniform_unit_grasps(dof):
    h = g.random_grasps(3000, np.random.default_rng(5), dof, low=0.02, high=0.28)
    assert h.shape == (3000, 7 if dof == 6 else 5)
    assert h[:, :3].min() >= 0.02 and h[:, :3].max() <= 0.28
    np.testing.assert_allclose(np.linalg.norm(h[:, 3:], axis=-1), 1, atol=1e-12)
    # Orientations uniform: their mean is 0 (each coordinate's sd is at most 1/sqrt(2); 5 standard
    # errors of a 3000-draw mean allowed).
    assert np.abs(h[:, 3:].mean(0)).max() < 5 * 0.71 / np.sqrt(3000)
    with pytest.raises(ValueError, match="dof"):
        g.random_grasps(3, np.random.default_rng(0), dof=5)


def test_vertical_copies_point_straight_down_and_keep_tcp_and_closing_direction():
    rng = np.random.default_rng(0)
    # grasps tilted 0-40 degrees from straight down about random horizontal axes, random yaw
    n = 200
    tilt = rng.uniform(0, np.radians(40), n)
    axis = np.concatenate([rng.normal(size=(n, 2)), np.zeros((n, 1))], 1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    yaw = g.yaw_to_quat(np.stack([np.cos(u := rng.uniform(0, 2 * np.pi, n)), np.sin(u)], 1))
    q = g.quat_multiply(g.quat_from_axis_angle(axis, tilt), yaw)
    h = np.concatenate([rng.uniform(0, 0.3, (n, 3)), q], 1)
    copies, index = g.vertical_copies(h, np.radians(25))
    np.testing.assert_array_equal(index, np.flatnonzero(tilt <= np.radians(25) + 1e-9))
    assert 0 < len(index) < n
    R, R0 = g.quat_to_matrix(copies[:, 3:]), g.quat_to_matrix(h[index, 3:])
    np.testing.assert_allclose(R[:, :, 2], np.tile([0, 0, -1.0], (len(index), 1)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-9)
    np.testing.assert_array_equal(copies[:, :3], h[index, :3])
    y0 = R0[:, :, 1] * [1, 1, 0]
    y0 /= np.linalg.norm(y0, axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, :, 1], y0, atol=1e-9)  # the same closing direction
    # a grasp already straight down is its own copy (as a rotation)
    same, _ = g.vertical_copies(np.concatenate([h[:5, :3], yaw[:5]], 1), 0.0)
    np.testing.assert_allclose(g.quat_to_matrix(same[:, 3:]), g.quat_to_matrix(yaw[:5]),
                               atol=1e-9)
    with pytest.raises(ValueError, match="max_tilt"):
        g.vertical_copies(h, np.pi / 2)
