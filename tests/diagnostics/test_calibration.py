"""Coverage workflow: known answers on hand-built posteriors, and real grasp posteriors.

Known answers. Each scene's true posterior is x ~ N(μ, σ² I₃) with q uniform on S³; the
estimator is N(μ, (wσ)² I₃) × uniform. The density ranks samples by their distance to μ, so the
credibility level of a truth is ℓ = F(Y / w²) with Y = |x* - μ|² / σ² ~ χ²₃ and F the χ²₃ cdf,
and with m samples the number above the truth is k ~ Binomial(m, ℓ). The exact expected curve
for finite m is therefore E_Y E_k[clip((m + 1) α - k, 0, 1)] (the estimator of
diagnostics.coverage), computed below by quadrature on 4000 quantiles of Y. The estimate is a
mean over n_scenes independent scenes of values in [0, 1] (the truths of one scene share its
samples, so scenes, not truths, are the independent units), hence its standard error is at most
sqrt(c (1 - c) / n_scenes); each level may deviate by 4 of those plus 0.01 for the quadrature
(probability below 1e-4 per level, under 1 % over the 21 levels by the union bound).
"""

import json
import math

import numpy as np
import pytest
import torch
from scipy import stats

from diagnostics.calibration import (
    SBC_STATISTICS,
    grasp_statistics,
    posterior_coverage,
    select_truths,
)
from sbi_grasp.geometry import random_quat

torch.set_num_threads(1)
LEVELS = np.linspace(0, 1, 21)


class GaussianPosterior:
    """Hand-built posterior: x ~ N(mu, (width sigma)^2 I) exactly, q uniform on S^3."""

    dof = 6

    def __init__(self, mu: np.ndarray, sigma: float, width: float):
        self.mu, self.sd = mu, sigma * width
        self.calls = 0

    def sample(self, num_samples, *, num_chains, warmup_steps, num_steps, seed):
        self.calls += 1
        rng = np.random.default_rng(seed)
        n = num_samples * num_chains
        x = self.mu + self.sd * rng.standard_normal((n, 3))
        return {"x": torch.as_tensor(x), "q": torch.as_tensor(random_quat(n, rng))}

    def log_prob(self, x, q):
        x = np.asarray(x, dtype=np.float64)
        return torch.as_tensor(stats.norm.logpdf(x, self.mu, self.sd).sum(-1))


def _problem(n_scenes, per_scene, width, seed, sigma=0.02):
    rng = np.random.default_rng(seed)
    posts, truths = [], []
    for _ in range(n_scenes):
        mu = rng.uniform(0.08, 0.22, 3)
        x = mu + sigma * rng.standard_normal((per_scene, 3))
        truths.append(np.concatenate([x, random_quat(per_scene, rng)], 1))
        posts.append(GaussianPosterior(mu, sigma, width))
    return posts, truths


def _exact_curve(width: float, m: int, levels: np.ndarray) -> np.ndarray:
    y = stats.chi2.ppf((np.arange(4000) + 0.5) / 4000, 3)
    ell = stats.chi2.cdf(y / width**2, 3)  # (Q,)
    k = np.arange(m + 1)
    pk = stats.binom.pmf(k[None, :], m, ell[:, None])  # (Q, m+1)
    inside = np.clip((m + 1) * levels[None, :] - k[:, None], 0, 1)  # (m+1, L)
    return (pk @ inside).mean(0)


@pytest.mark.parametrize("width", [1.0, 2.0, 0.5], ids=["exact", "too-wide", "too-narrow"])
def test_known_answers(width):
    n_scenes, per_scene, m = 150, 2, 40
    posts, truths = _problem(n_scenes, per_scene, width, seed=1)
    res = posterior_coverage({"ensemble": posts}, truths, m_samples=m, num_chains=8, seed=3,
                             levels=LEVELS)
    assert res["n_truths"] == n_scenes * per_scene
    assert all(p.calls == 1 for p in posts)  # one sampler run per scene, shared by its truths
    cov = np.asarray(res["variants"]["ensemble"]["coverage"])
    expected = _exact_curve(width, m, LEVELS)
    tol = 4 * np.sqrt(np.maximum(expected * (1 - expected), 1e-4) / n_scenes) + 0.01
    np.testing.assert_array_less(np.abs(cov - expected), tol)
    area = res["variants"]["ensemble"]["summary"]["area"]
    if width == 1.0:
        assert abs(area) < 0.05
    elif width > 1:
        assert area > 0.1  # conservative: the exact curve's area is about +0.35
    else:
        assert area < -0.1  # overconfident: about -0.34


def test_variants_shapes_monotone_and_json():
    posts_wide, truths = _problem(30, 3, 1.5, seed=2)
    posts_narrow, _ = _problem(30, 3, 0.7, seed=2)
    res = posterior_coverage({"ensemble": posts_wide, "member-0": posts_narrow}, truths,
                             m_samples=25, num_chains=5, seed=0, levels=LEVELS)
    assert res["levels"] == LEVELS.tolist()
    assert set(res["variants"]) == {"ensemble", "member-0"}
    for v in res["variants"].values():
        cov = np.asarray(v["coverage"])
        assert cov.shape == LEVELS.shape
        assert cov[0] == 0 and cov[-1] == 1
        assert (np.diff(cov) >= 0).all() and ((cov >= 0) & (cov <= 1)).all()
        lower, upper = np.asarray(v["band"]["lower"]), np.asarray(v["band"]["upper"])
        assert ((lower <= cov + 1e-12) & (cov <= upper + 1e-12)).all()
        ranks = np.asarray(v["sbc"]["ranks"])
        assert ranks.shape == (90, len(SBC_STATISTICS))
        assert ranks.min() >= 0 and ranks.max() <= 25
        assert len(v["sbc"]["p_value"]) == len(SBC_STATISTICS)
    assert (res["variants"]["ensemble"]["summary"]["area"]
            > res["variants"]["member-0"]["summary"]["area"])
    assert json.loads(json.dumps(res)) == res


def test_sbc_ranks_flag_an_overconfident_position():
    # Position SBC ranks of a much too narrow posterior pile at both ends: a χ² test rejects.
    posts, truths = _problem(120, 1, 0.3, seed=4)
    res = posterior_coverage({"ensemble": posts}, truths, m_samples=30, num_chains=6, seed=1,
                             levels=LEVELS)
    p = np.asarray(res["variants"]["ensemble"]["sbc"]["p_value"])
    assert (p[:3] < 1e-3).all()


def test_select_truths_spreads_over_scenes():
    success = np.zeros((5, 20), bool)
    success[0, [1, 2, 3, 4]] = True
    success[2, [7]] = True
    success[4, [0, 9, 19]] = True
    chosen = select_truths(success, 4, per_scene=2, rng=np.random.default_rng(0))
    assert len(chosen) == 4
    assert all(success[i, j] for i, j in chosen)
    scenes = [i for i, _ in chosen]
    assert set(scenes) == {0, 2, 4}  # round-robin reaches every scene with a success
    assert max(scenes.count(i) for i in set(scenes)) <= 2
    everything = select_truths(success, 100, per_scene=10, rng=np.random.default_rng(1))
    assert len(everything) == int(success.sum())
    assert select_truths(np.zeros((3, 4), bool), 5, rng=np.random.default_rng(0)) == []


def test_grasp_statistics_sign_invariant():
    rng = np.random.default_rng(0)
    g = np.concatenate([rng.uniform(0, 0.3, (6, 3)), random_quat(6, rng)], 1)
    flipped = g.copy()
    flipped[:, 3:] *= -1
    s = grasp_statistics(g)
    assert s.shape == (6, len(SBC_STATISTICS))
    np.testing.assert_allclose(s, grasp_statistics(flipped), atol=1e-12)
    np.testing.assert_allclose(s[:, :3], g[:, :3])


def test_bad_inputs():
    posts, truths = _problem(2, 1, 1.0, seed=0)
    with pytest.raises(ValueError, match="variants"):
        posterior_coverage({}, truths)
    with pytest.raises(ValueError, match="posteriors for"):
        posterior_coverage({"ensemble": posts[:1]}, truths)
    with pytest.raises(ValueError, match=r"shape \(k, 7\)"):
        posterior_coverage({"ensemble": posts}, [t[:, :3] for t in truths])
    with pytest.raises(ValueError, match="truths is empty"):
        posterior_coverage({"ensemble": []}, [])
    with pytest.raises(TypeError, match="m_samples"):
        posterior_coverage({"ensemble": posts}, truths, m_samples=2.5)
    with pytest.raises(ValueError, match="success"):
        select_truths(np.ones(4, bool), 2, rng=np.random.default_rng(0))


def test_real_grasp_posteriors_members_and_ensemble():
    """GraspPosterior with real (untrained) networks: GeodesicHMC samples, densities, curves."""
    from inference.posterior import GraspPosterior
    from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig
    from sbi_grasp.nets.ratio import RatioConfig, RatioEnsemble, RatioEnsembleConfig

    occ_cfg = ConvONetConfig.tiny()
    occ = ConvOccupancyNet(occ_cfg, seed=0)
    member = RatioConfig.for_occupancy(occ_cfg, conv_channels=(4, 4, 4), hidden=(16, 16))
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(member, n_members=2), seed=0)
    rng = np.random.default_rng(0)
    clouds = [np.concatenate([rng.uniform(0.1, 0.2, (256, 2)), rng.uniform(0.05, 0.12, (256, 1))],
                             1) for _ in range(2)]
    truths = [np.concatenate([rng.uniform(0.1, 0.2, (2, 3)), random_quat(2, rng)], 1)
              for _ in range(2)]
    variants = {"ensemble": [GraspPosterior(c, occ, [ens]) for c in clouds]}
    for i, mem in enumerate(ens.members):
        variants[f"member-{i}"] = [GraspPosterior(c, occ, [mem]) for c in clouds]
    res = posterior_coverage(variants, truths, m_samples=16, num_chains=8, warmup_steps=6,
                             num_steps=2, seed=0, levels=LEVELS)
    assert set(res["variants"]) == {"ensemble", "member-0", "member-1"}
    assert res["n_truths"] == 4
    for v in res["variants"].values():
        cov = np.asarray(v["coverage"])
        assert (np.diff(cov) >= 0).all() and cov[0] == 0 and cov[-1] == 1
        assert len(v["log_prob_truth"]) == 4
        assert all(math.isfinite(x) or x == -math.inf for x in v["log_prob_truth"])
    # The members are different networks, so their densities at the truths differ.
    assert res["variants"]["member-0"]["log_prob_truth"] != \
        res["variants"]["member-1"]["log_prob_truth"]
