"""Expected coverage on three known answers: exact (diagonal), too wide, too narrow.

Tolerances. For a posterior whose true coverage at level α is c, the estimated curve is a mean of
n per-observation values in [0, 1] with mean c, so its standard error is at most
sqrt(c (1 - c) / n). Every pointwise check allows 4 of these standard errors (two-sided
probability 6e-5 per level; under 1 % for all 101 levels together by the union bound).
"""

import numpy as np
import pytest
import torch
from scipy import stats

from diagnostics.coverage import (
    coverage_band,
    coverage_summary,
    expected_coverage,
    truth_credibility,
)


def _mc_tolerance(c, n):
    return 4 * np.sqrt(c * (1 - c) / n)


def _conjugate_gaussian(n, m, width, rng):
    """Prior N(0, 1), likelihood N(θ, 0.5²); the estimator is the posterior with sd × width."""
    sigma = 0.5
    theta = rng.standard_normal(n)
    x = theta + sigma * rng.standard_normal(n)
    mean = x / (1 + sigma**2)
    sd = np.sqrt(sigma**2 / (1 + sigma**2)) * width
    samples = mean[:, None] + sd * rng.standard_normal((n, m))
    return (stats.norm.logpdf(theta, mean, sd),
            stats.norm.logpdf(samples, mean[:, None], sd))


def test_exact_gaussian_posterior_is_diagonal():
    rng = np.random.default_rng(0)
    n = 1000
    lpt, lps = _conjugate_gaussian(n, 200, 1.0, rng)
    levels, cov = expected_coverage(lpt, lps)
    assert levels.shape == cov.shape == (101,)
    assert levels[0] == 0 and levels[-1] == 1
    assert np.all(np.abs(cov - levels) <= _mc_tolerance(levels, n) + 1e-12)
    assert np.all(np.diff(cov) >= 0)
    # |area| <= max gap; the largest 4σ gap is 4 * 0.5 / sqrt(n) = 0.063.
    assert abs(coverage_summary(levels, cov)["area"]) < 0.063


@pytest.mark.parametrize("width", [2.0, 0.5])
def test_misscaled_gaussian_matches_analytic_curve(width):
    # A Gaussian estimator with the right mean and sd × k puts the truth inside its level-α HPD
    # interval with probability 2 Φ(k Φ⁻¹((1 + α) / 2)) - 1. Estimating each truth's level from
    # m samples smooths the curve by O(sqrt(α (1 - α) / m)) = 0.011 at most for m = 2000; the
    # allowance 0.01 + 4σ covers that bias.
    rng = np.random.default_rng(1)
    n = 1000
    lpt, lps = _conjugate_gaussian(n, 2000, width, rng)
    levels, cov = expected_coverage(lpt, lps)
    analytic = 2 * stats.norm.cdf(width * stats.norm.ppf((1 + levels) / 2)) - 1
    assert np.all(np.abs(cov - analytic) <= _mc_tolerance(analytic, n) + 0.01)
    summary = coverage_summary(levels, cov)
    analytic_area = np.trapezoid(analytic - levels, levels)
    assert abs(summary["area"] - analytic_area) < 0.02
    if width > 1:  # conservative at every level
        assert np.all(cov >= levels - _mc_tolerance(levels, n))
        assert summary["area"] > 0.15 and summary["worst_gap"] > 0.25
    else:  # overconfident at every level
        assert np.all(cov <= levels + _mc_tolerance(levels, n))
        assert summary["area"] < -0.15 and summary["worst_gap"] < -0.25


def _antipodal_vmf_logpdf(q, mu, kappa):
    """Density on S³ of ½ vMF(μ, κ) + ½ vMF(-μ, κ): a distribution of rotations (sign-free)."""
    d = stats.vonmises_fisher(mu, kappa)
    return np.logaddexp(d.logpdf(q), d.logpdf(-q)) - np.log(2)


def _sample_antipodal_vmf(mu, kappa, size, rng):
    q = stats.vonmises_fisher(mu, kappa).rvs(size, random_state=rng)
    return q * rng.choice([-1.0, 1.0], size=(size, 1))


def _grasp_problem(n, m, sd_scale, kappa_scale, rng):
    """Per observation, a posterior on R³ × S³: N(x̄, s² I₃) × antipodal vMF(μ, κ).

    The truth is drawn from it; the estimator keeps the centres but has sd × ``sd_scale`` and
    concentration × ``kappa_scale``. Log densities of the estimator are returned.
    """
    lpt, lps = np.empty(n), np.empty((n, m))
    for i in range(n):
        xbar = rng.uniform(0.0, 0.3, 3)
        s = rng.uniform(0.005, 0.03)
        mu = rng.standard_normal(4)
        mu /= np.linalg.norm(mu)
        kappa = rng.uniform(5.0, 50.0)
        x_true = xbar + s * rng.standard_normal(3)
        q_true = _sample_antipodal_vmf(mu, kappa, 1, rng)
        s_hat, kappa_hat = s * sd_scale, kappa * kappa_scale
        xs = xbar + s_hat * rng.standard_normal((m, 3))
        qs = _sample_antipodal_vmf(mu, kappa_hat, m, rng)
        gauss = stats.multivariate_normal(xbar, s_hat**2 * np.eye(3))
        lpt[i] = gauss.logpdf(x_true) + _antipodal_vmf_logpdf(q_true, mu, kappa_hat)[0]
        lps[i] = gauss.logpdf(xs) + _antipodal_vmf_logpdf(qs, mu, kappa_hat)
    return lpt, lps


def test_exact_posterior_on_grasp_space_is_diagonal():
    rng = np.random.default_rng(2)
    n = 600
    lpt, lps = _grasp_problem(n, 200, 1.0, 1.0, rng)
    levels, cov = expected_coverage(lpt, lps)
    assert np.all(np.abs(cov - levels) <= _mc_tolerance(levels, n) + 1e-12)


def test_wide_and_narrow_posteriors_on_grasp_space():
    # Wider in both factors (sd × 1.5, κ / 3) the truth's density rank is stochastically lower
    # than a sample's, hence conservative at every level; narrower (sd / 1.5, κ × 3) the reverse.
    # The area thresholds are a third of the areas measured with these seeds (≈ ±0.35).
    n = 600
    levels_w, wide = expected_coverage(*_grasp_problem(n, 200, 1.5, 1 / 3,
                                                       np.random.default_rng(3)))
    levels_n, narrow = expected_coverage(*_grasp_problem(n, 200, 1 / 1.5, 3.0,
                                                         np.random.default_rng(4)))
    assert np.all(wide >= levels_w - _mc_tolerance(levels_w, n))
    assert np.all(narrow <= levels_n + _mc_tolerance(levels_n, n))
    assert coverage_summary(levels_w, wide)["area"] > 0.12
    assert coverage_summary(levels_n, narrow)["area"] < -0.12


def test_ties_are_broken_uniformly():
    # A uniform exact posterior (constant density on S³) ties every sample with the truth:
    # random tie-breaking makes the truth's level uniform, so the curve is the diagonal exactly.
    n, m = 50, 30
    lpt = np.full(n, -np.log(np.pi**2 * 2))
    lps = np.full((n, m), -np.log(np.pi**2 * 2))
    levels, cov = expected_coverage(lpt, lps)
    np.testing.assert_allclose(cov, levels, atol=1e-12)
    np.testing.assert_allclose(truth_credibility(lpt, lps), 0.5)
    # Coarsely quantised log densities of an exact posterior (many ties) stay calibrated.
    rng = np.random.default_rng(5)
    n = 1000
    lpt, lps = _conjugate_gaussian(n, 100, 1.0, rng)
    levels, cov = expected_coverage(np.round(lpt), np.round(lps))
    assert np.all(np.abs(cov - levels) <= _mc_tolerance(levels, n) + 1e-12)


def test_credibility_is_uniform_for_exact_posterior():
    # KS test on n = 1000 values; p > 1e-3 fails a calibrated estimator once in a thousand seeds.
    rng = np.random.default_rng(6)
    lpt, lps = _conjugate_gaussian(1000, 200, 1.0, rng)
    ell = truth_credibility(lpt, lps)
    assert np.all((ell > 0) & (ell < 1))
    assert stats.kstest(ell, "uniform").pvalue > 1e-3


def test_torch_input_custom_levels_and_truth_outside_support():
    rng = np.random.default_rng(7)
    lpt, lps = _conjugate_gaussian(40, 20, 1.0, rng)
    levels = np.array([0.1, 0.5, 0.9])
    lv, cov = expected_coverage(torch.tensor(lpt), torch.tensor(lps), levels=torch.tensor(levels))
    lv2, cov2 = expected_coverage(lpt, lps, levels)
    assert isinstance(cov, np.ndarray)
    np.testing.assert_allclose(cov, cov2)
    np.testing.assert_allclose(lv, levels)
    # Zero estimated density at the truth ranks it below all m = 20 samples: outside every
    # region of level up to m / (m + 1).
    lpt[:10] = -np.inf
    _, cov3 = expected_coverage(lpt, lps, [20 / 21])
    assert cov3[0] <= 30 / 40 + 1e-12


def test_clopper_pearson_band_covers_at_its_confidence():
    # Clopper–Pearson intervals cover at least their confidence; over 2000 binomial draws the
    # empirical rate has sd sqrt(0.95 * 0.05 / 2000) = 0.005, so 0.93 is a 4σ margin.
    rng = np.random.default_rng(8)
    n, p = 200, 0.3
    cov = rng.binomial(n, p, size=2000) / n
    lower, upper = coverage_band(cov, n, confidence=0.95)
    assert np.all(lower <= cov) and np.all(cov <= upper)
    assert np.mean((lower <= p) & (p <= upper)) >= 0.93
    lower, upper = coverage_band(np.array([0.0, 1.0]), n)
    assert lower[0] == 0 and upper[1] == 1 and upper[0] > 0 and lower[1] < 1


def test_summary_of_known_curves():
    levels = np.linspace(0, 1, 101)
    flat = coverage_summary(levels, levels)
    assert flat["area"] == pytest.approx(0) and flat["abs_area"] == pytest.approx(0)
    # Conservative curve √α: ∫ (√α − α) dα = 1/6, largest gap 1/4 at α = 1/4.
    s = coverage_summary(levels, np.sqrt(levels))
    assert s["area"] == pytest.approx(1 / 6, abs=0.005)
    assert s["abs_area"] == pytest.approx(s["area"])
    assert s["worst_level"] == pytest.approx(0.25) and s["worst_gap"] == pytest.approx(0.25)
    # Overconfident curve α²: signed area -1/6, absolute area +1/6.
    s = coverage_summary(levels, levels**2)
    assert s["area"] == pytest.approx(-1 / 6, abs=0.005)
    assert s["abs_area"] == pytest.approx(1 / 6, abs=0.005) and s["worst_gap"] < 0


def test_bad_inputs_raise():
    lps = np.zeros((3, 5))
    with pytest.raises(ValueError, match=r"shape \(n,\)"):
        expected_coverage(np.zeros((3, 1)), lps)
    with pytest.raises(ValueError, match="observations"):
        expected_coverage(np.zeros(4), lps)
    with pytest.raises(ValueError, match="NaN"):
        expected_coverage(np.array([0.0, np.nan, 0.0]), lps)
    bad = lps.copy()
    bad[1, 2] = np.inf
    with pytest.raises(ValueError, match=r"log_prob_samples\[1, 2\]"):
        expected_coverage(np.zeros(3), bad)
    with pytest.raises(ValueError, match="levels"):
        expected_coverage(np.zeros(3), lps, levels=[0.5, 1.5])
    with pytest.raises(TypeError):
        expected_coverage(["a", "b", "c"], lps)
    with pytest.raises(ValueError, match="increasing"):
        coverage_summary([0.5, 0.2], [0.5, 0.2])
    with pytest.raises(ValueError, match="match"):
        coverage_summary([0.0, 1.0], [0.0, 0.5, 1.0])
    with pytest.raises(TypeError, match="integer"):
        coverage_band([0.5], 10.0)
    with pytest.raises(ValueError, match="confidence"):
        coverage_band([0.5], 10, confidence=1.0)
