"""SBC ranks and sign-invariant orientation statistics.

Uniformity is tested with Pearson's χ² over 20 bins of rank values (m = 99 samples, so 100 rank
values, 5 per bin) with n = 1000 observations (50 expected per bin). Under calibration each
p-value is uniform, so requiring p > 1e-3 fails a calibrated statistic with probability 1e-3;
with the 11 statistics checked together, at most 1.1 % of seeds would fail falsely.
"""

import numpy as np
import pytest
import torch
from scipy import stats

from diagnostics.sbc import (
    ORIENTATION_STATISTICS,
    orientation_statistics,
    sbc_ranks,
    sbc_uniformity,
)
from sbi_grasp.geometry import (
    TOP_DOWN,
    quat_from_axis_angle,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
    random_quat,
)

N, M = 1000, 99


def _gaussian_sbc(width, rng):
    """Prior N(0, I₃), likelihood N(θ, diag(σ²)); the estimator is the posterior with sd × width."""
    sigma = np.array([0.3, 1.0, 2.0])
    theta = rng.standard_normal((N, 3))
    x = theta + sigma * rng.standard_normal((N, 3))
    mean = x / (1 + sigma**2)
    sd = np.sqrt(sigma**2 / (1 + sigma**2)) * width
    samples = mean[:, None, :] + sd * rng.standard_normal((N, M, 3))
    return theta, samples


def _orientation_sbc(kappa_scale, rng):
    """Prior uniform on S³, a noisy observation y ~ vMF(q, κ) of the rotation, and samples.

    With a uniform prior the posterior given y is ½ vMF(y, κ) + ½ vMF(-y, κ) (both signs of y are
    the same rotation); the estimator uses concentration κ × ``kappa_scale``.
    """
    kappa = 20.0
    q_true = random_quat(N, rng)
    samples = np.empty((N, M, 4))
    for i in range(N):
        y = stats.vonmises_fisher(q_true[i], kappa).rvs(1, random_state=rng)[0]
        qs = stats.vonmises_fisher(y, kappa * kappa_scale).rvs(M, random_state=rng)
        samples[i] = qs * rng.choice([-1.0, 1.0], size=(M, 1))
    return q_true, samples


def test_exact_posterior_ranks_are_uniform():
    rng = np.random.default_rng(0)
    theta, samples = _gaussian_sbc(1.0, rng)
    q_true, q_samples = _orientation_sbc(1.0, rng)
    truth = np.concatenate([theta, orientation_statistics(q_true)], -1)
    draws = np.concatenate([samples, orientation_statistics(q_samples)], -1)
    ranks = sbc_ranks(truth, draws)
    assert ranks.shape == (N, 3 + len(ORIENTATION_STATISTICS)) and ranks.dtype == np.int64
    assert ranks.min() >= 0 and ranks.max() <= M
    result = sbc_uniformity(ranks, M)
    assert result["bins"] == 20 and result["counts"].shape == (ranks.shape[1], 20)
    assert np.all(result["counts"].sum(-1) == N)
    assert np.all(result["p_value"] > 1e-3), result["p_value"]


def test_narrow_posterior_ranks_are_u_shaped_and_wide_ones_humped():
    # Rejection is checked at p < 1e-6 (measured p-values are far smaller). A U shape puts more
    # than the expected count in both end bins and fewer in the middle ones; a hump the reverse.
    narrow = sbc_uniformity(sbc_ranks(*_gaussian_sbc(0.5, np.random.default_rng(1))), M)
    wide = sbc_uniformity(sbc_ranks(*_gaussian_sbc(2.0, np.random.default_rng(2))), M)
    for result, sign in ((narrow, 1), (wide, -1)):
        assert np.all(result["p_value"] < 1e-6)
        ends = result["counts"][:, [0, -1]] - result["expected"][[0, -1]]
        middle = result["counts"][:, 8:12] - result["expected"][8:12]
        assert np.all(sign * ends > 0) and np.all(sign * middle < 0)
    q_true, q_samples = _orientation_sbc(4.0, np.random.default_rng(3))
    ranks = sbc_ranks(orientation_statistics(q_true), orientation_statistics(q_samples))
    result = sbc_uniformity(ranks, M)
    assert np.all(result["p_value"] < 1e-6)


def test_orientation_statistics_ignore_quaternion_sign():
    rng = np.random.default_rng(4)
    q = random_quat(200, rng)
    np.testing.assert_array_equal(orientation_statistics(q), orientation_statistics(-q))
    qt = torch.tensor(q, dtype=torch.float32)
    st = orientation_statistics(qt)
    assert isinstance(st, torch.Tensor) and st.dtype == torch.float32 and st.shape == (200, 8)
    assert torch.equal(st, orientation_statistics(-qt))
    np.testing.assert_allclose(st.numpy(), orientation_statistics(q), atol=1e-3)
    batched = orientation_statistics(q.reshape(4, 50, 4))
    np.testing.assert_allclose(batched.reshape(200, 8), orientation_statistics(q))


def test_orientation_statistics_meaning():
    rng = np.random.default_rng(5)
    q = random_quat(100, rng)
    s = orientation_statistics(q)
    name = {n: k for k, n in enumerate(ORIENTATION_STATISTICS)}
    approach = quat_rotate(q, np.array([0.0, 0.0, 1.0]))
    fingers = quat_rotate(q, np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(s[:, [name["approach_x"], name["approach_y"], name["approach_z"]]],
                               approach, atol=1e-12)
    np.testing.assert_allclose(s[:, [name["fingers_x"], name["fingers_y"], name["fingers_z"]]],
                               fingers, atol=1e-12)
    cos = approach @ np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(np.cos(s[:, name["approach_angle"]]), cos, atol=1e-12)
    # The two columns recover the whole rotation (the first column is their cross product).
    R = np.stack([np.cross(fingers, approach), fingers, approach], -1)
    np.testing.assert_allclose(R, quat_to_matrix(q), atol=1e-12)
    # Top-down has both angles 0; tilting it by 0.7 rad about x of F_S moves both to 0.7; a yaw
    # about the approach axis leaves the approach angle at 0 and changes the full angle only.
    top = np.array(TOP_DOWN)
    tilt = quat_multiply(quat_from_axis_angle(np.array([1.0, 0, 0]), np.array(0.7)), top)
    yaw = quat_multiply(top, quat_from_axis_angle(np.array([0.0, 0, 1]), np.array(0.7)))
    st = orientation_statistics(np.stack([top, tilt, yaw]))
    np.testing.assert_allclose(st[:, :2], [[0, 0], [0.7, 0.7], [0, 0.7]], atol=1e-7)


def test_ties_need_an_rng_and_are_broken_uniformly():
    # Discrete parameter: θ ~ Poisson(3) with its exact "posterior" (the prior itself, no data):
    # truth and samples tie often; random tie-breaking keeps the ranks uniform (same χ² test).
    rng = np.random.default_rng(6)
    truth = rng.poisson(3.0, size=(N, 1)).astype(float)
    samples = rng.poisson(3.0, size=(N, M, 1)).astype(float)
    with pytest.raises(ValueError, match="tie"):
        sbc_ranks(truth, samples)
    ranks = sbc_ranks(truth, samples, rng=np.random.default_rng(7))
    assert sbc_uniformity(ranks, M)["p_value"][0] > 1e-3
    # Counting only the samples strictly below instead is biased and rejected.
    strict = (samples < truth[:, None, :]).sum(1)
    assert sbc_uniformity(strict, M)["p_value"][0] < 1e-6


def test_uneven_bins_have_matching_expectations():
    # m = 9 gives 10 rank values in 3 bins of 3, 3 and 4 values: the expected counts follow.
    rng = np.random.default_rng(8)
    ranks = rng.integers(0, 10, size=(600, 2))
    result = sbc_uniformity(ranks, 9, bins=3)
    np.testing.assert_allclose(result["expected"], [180, 180, 240])
    assert np.all(result["p_value"] > 1e-3)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"\(n, d\)"):
        sbc_ranks(np.zeros(5), np.zeros((5, 3, 1)))
    with pytest.raises(ValueError, match=r"\(n, m, d\)"):
        sbc_ranks(np.zeros((5, 2)), np.zeros((5, 3, 1)))
    with pytest.raises(ValueError, match="finite"):
        sbc_ranks(np.full((2, 1), np.nan), np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="lie in"):
        sbc_uniformity(np.full((100, 1), 11), 10)
    with pytest.raises(TypeError, match="integers"):
        sbc_uniformity(np.zeros((100, 1)), 10)
    with pytest.raises(ValueError, match="too few"):
        sbc_uniformity(np.zeros((5, 1), dtype=int), 10)
    with pytest.raises(ValueError, match="expected per bin"):
        sbc_uniformity(np.zeros((30, 1), dtype=int), 10, bins=10)
    with pytest.raises(ValueError, match="bins"):
        sbc_uniformity(np.zeros((100, 1), dtype=int), 3, bins=5)
    with pytest.raises(ValueError, match=r"\(\*, 4\)"):
        orientation_statistics(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="unit"):
        orientation_statistics(np.array([[1.0, 1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="NaN"):
        orientation_statistics(np.array([[np.nan, 0.0, 0.0, 1.0]]))
