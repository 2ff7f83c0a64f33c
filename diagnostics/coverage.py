r"""Expected coverage of highest-density credible regions.

A posterior estimator :math:`\hat p(\theta \mid x)` is *calibrated* when its credible regions
contain the true parameter as often as they claim (Hermans et al. 2022, "A crisis in
simulation-based inference?"; the paper's ensembles, Eq. 11, are meant to be conservative). With
pairs :math:`(\theta^*_i, x_i) \sim p(\theta, x)`, :math:`i = 1..n`, and :math:`m` samples
:math:`\theta_{ij} \sim \hat p(\theta \mid x_i)`, the *credibility level of the truth* is the mass
of the highest-density region whose boundary passes through :math:`\theta^*_i`:

.. math::

    \ell_i = \hat P\big(\hat p(\theta \mid x_i) > \hat p(\theta^*_i \mid x_i)\big)
           \approx \frac{1}{m} \#\{j : \log \hat p(\theta_{ij}) > \log \hat p(\theta^*_i)\}.

The truth lies inside the level-:math:`\alpha` region iff :math:`\ell_i < \alpha`, and the
expected coverage curve is :math:`c(\alpha) = \frac1n \sum_i \mathbb 1[\ell_i < \alpha]`. Only
densities are compared, so the same code serves :math:`\mathbb R^n`, :math:`\mathbb S^3` and the
grasp space :math:`\mathbb R^3 \times \mathbb S^3`. A calibrated estimator gives the diagonal
:math:`c(\alpha) = \alpha`; a curve above it is conservative (regions too wide), below it
overconfident (regions too narrow).

Finite samples and ties. With :math:`k^>_i` samples of strictly higher density than the truth and
:math:`k^=_i` of equal density, the truth takes one of the positions
:math:`k^>_i, \dots, k^>_i + k^=_i` among the :math:`m + 1` values ranked by decreasing density,
each equally likely (tied values are exchangeable). Spreading each position uniformly over its
slot of width :math:`1 / (m + 1)` makes :math:`(m+1)\,\ell_i` uniform on
:math:`[k^>_i,\; k^>_i + k^=_i + 1)`, so

.. math::

    c(\alpha) = \frac1n \sum_i \operatorname{clip}\!\Big(
        \frac{(m + 1)\alpha - k^>_i}{k^=_i + 1}, 0, 1\Big),

the expectation of the curve over uniform random tie-breaking. It is deterministic, gives
:math:`c(0) = 0` and :math:`c(1) = 1`, and for an exact posterior satisfies
:math:`\mathbb E[c(\alpha)] = \alpha` exactly for every :math:`m`, with or without ties.

Monte Carlo error. Each observation contributes a value in [0, 1] with mean :math:`c(\alpha)`, so
the standard error of the curve is at most :math:`\sqrt{c(1-c)/n}` (the Bernoulli case);
:func:`coverage_band` turns this into Clopper–Pearson intervals.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from diagnostics.arrays import as_numpy

__all__ = [
    "expected_coverage",
    "coverage_contributions",
    "bootstrap_coverage",
    "truth_credibility",
    "coverage_summary",
    "coverage_band",
    "DEFAULT_LEVELS",
]

#: Number of points of the default level grid on [0, 1] (0 and 1 included).
DEFAULT_LEVELS = 101




def _counts(log_prob_truth, log_prob_samples) -> tuple[np.ndarray, np.ndarray, int]:
    """Validate inputs and count samples above (``k_gt``) and tied with (``k_eq``) the truth."""
    lpt = as_numpy(log_prob_truth, "log_prob_truth")
    lps = as_numpy(log_prob_samples, "log_prob_samples")
    if lpt.ndim != 1 or lpt.shape[0] < 1:
        raise ValueError(f"log_prob_truth must have shape (n,) with n >= 1, got {lpt.shape}")
    if lps.ndim != 2 or lps.shape[1] < 1:
        raise ValueError(f"log_prob_samples must have shape (n, m) with m >= 1, got {lps.shape}")
    if lps.shape[0] != lpt.shape[0]:
        raise ValueError(
            f"log_prob_truth has {lpt.shape[0]} observations but log_prob_samples has "
            f"{lps.shape[0]} (shape (n, m) expected)")
    if np.isnan(lpt).any() or np.isposinf(lpt).any():
        i = int(np.flatnonzero(np.isnan(lpt) | np.isposinf(lpt))[0])
        raise ValueError(f"log_prob_truth[{i}] = {lpt[i]}: NaN or +inf log density")
    if not np.isfinite(lps).all():
        i, j = np.argwhere(~np.isfinite(lps))[0]
        raise ValueError(
            f"log_prob_samples[{i}, {j}] = {lps[i, j]}: posterior samples must have finite "
            "log density")
    k_gt = (lps > lpt[:, None]).sum(1)
    k_eq = (lps == lpt[:, None]).sum(1)
    return k_gt, k_eq, lps.shape[1]


def _levels(levels) -> np.ndarray:
    if levels is None:
        return np.linspace(0.0, 1.0, DEFAULT_LEVELS)
    lv = as_numpy(levels, "levels")
    if lv.ndim != 1 or lv.size < 1:
        raise ValueError(f"levels must be a non-empty 1-D array, got shape {lv.shape}")
    if not np.isfinite(lv).all() or (lv < 0).any() or (lv > 1).any():
        raise ValueError("levels must be finite credibility levels in [0, 1]")
    return lv


def expected_coverage(log_prob_truth, log_prob_samples,
                      levels=None) -> tuple[np.ndarray, np.ndarray]:
    """Expected coverage curve of highest-density regions (module docstring for the maths).

    Args:
        log_prob_truth: ``(n,)`` log density of the estimated posterior at each observation's
            true parameter (NumPy array or tensor). ``-inf`` is allowed: a truth outside the
            estimator's support ranks below every sample.
        log_prob_samples: ``(n, m)`` log density at ``m`` samples of that posterior, all finite.
        levels: ``(L,)`` credibility levels in [0, 1]; ``None`` gives ``DEFAULT_LEVELS`` evenly
            spaced points including 0 and 1.

    Returns:
        ``(levels, coverage)``, both NumPy ``(L,)``: ``coverage[k]`` is the fraction of
        observations whose truth lies inside the ``levels[k]`` region, ties broken uniformly at
        random in expectation.

    Raises:
        ValueError: shapes that disagree, NaN or infinite log densities, levels outside [0, 1].
        TypeError: non-numeric inputs.
    """
    lv, inside = coverage_contributions(log_prob_truth, log_prob_samples, levels)
    return lv, inside.mean(0)


def coverage_contributions(log_prob_truth, log_prob_samples,
                           levels=None) -> tuple[np.ndarray, np.ndarray]:
    """Each truth's term of the expected coverage curve (its mean over truths is the curve).

    Same arguments as :func:`expected_coverage`; returns ``(levels (L,), terms (n, L))`` with
    values in [0, 1], for intervals that resample truths or scenes
    (:func:`bootstrap_coverage`).
    """
    k_gt, k_eq, m = _counts(log_prob_truth, log_prob_samples)
    lv = _levels(levels)
    inside = ((m + 1) * lv[None, :] - k_gt[:, None]) / (k_eq[:, None] + 1.0)
    return lv, np.clip(inside, 0.0, 1.0)


def bootstrap_coverage(terms, groups, *, weighting: str = "truth", n_boot: int = 1000,
                       confidence: float = 0.95,
                       rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Coverage curve with a bootstrap interval over groups (scenes) of truths.

    Truths of one scene share that scene's posterior samples, so they are not independent:
    the interval resamples whole scenes with replacement.

    Args:
        terms: ``(n, L)`` from :func:`coverage_contributions`.
        groups: ``(n,)`` scene label of each truth.
        weighting: ``"truth"`` — every truth counts once, so a scene weighs as many truths as
            it has (with all successful grasps as truths: scenes weighted by their success
            rate, the expectation over successful grasps); ``"scene"`` — the mean over scenes of
            each scene's own curve (every scene with a truth weighs the same).
        n_boot: bootstrap replicates (``>= 1``).
        confidence: two-sided level of the percentile interval.
        rng: the random stream (default: seed 0).

    Returns:
        ``{"coverage": (L,), "low": (L,), "high": (L,), "scenes": S}``.
    """
    t = np.asarray(terms, dtype=np.float64)
    g = np.asarray(groups)
    if t.ndim != 2 or g.shape != (t.shape[0],) or t.shape[0] < 1:
        raise ValueError(f"terms must be (n, L) and groups (n,) with n >= 1, got {t.shape} "
                         f"and {g.shape}")
    if weighting not in ("truth", "scene"):
        raise ValueError(f"weighting must be 'truth' or 'scene', got {weighting!r}")
    if n_boot < 1 or not 0 < confidence < 1:
        raise ValueError(f"need n_boot >= 1 and 0 < confidence < 1, got {n_boot}, {confidence}")
    rng = rng or np.random.default_rng(0)
    labels, inverse = np.unique(g, return_inverse=True)
    sums = np.zeros((len(labels), t.shape[1]))
    np.add.at(sums, inverse, t)
    counts = np.bincount(inverse, minlength=len(labels)).astype(np.float64)

    def curve(idx):
        if weighting == "truth":
            return sums[idx].sum(0) / counts[idx].sum()
        return (sums[idx] / counts[idx, None]).mean(0)

    full = curve(np.arange(len(labels)))
    reps = np.stack([curve(rng.integers(0, len(labels), len(labels))) for _ in range(n_boot)])
    a = (1 - confidence) / 2
    return {"coverage": full, "low": np.quantile(reps, a, axis=0),
            "high": np.quantile(reps, 1 - a, axis=0), "scenes": len(labels)}


def truth_credibility(log_prob_truth, log_prob_samples) -> np.ndarray:
    """Credibility level of each truth: the expected :math:`\\ell_i` under random tie-breaking.

    Args:
        log_prob_truth: ``(n,)`` as in :func:`expected_coverage`.
        log_prob_samples: ``(n, m)`` as in :func:`expected_coverage`.

    Returns:
        ``(n,)`` values in (0, 1): ``(k_gt + (k_eq + 1) / 2) / (m + 1)``. Uniform on (0, 1) for a
        calibrated posterior; piled near 1 for an overconfident one (histograms of it show where
        the truths fall).
    """
    k_gt, k_eq, m = _counts(log_prob_truth, log_prob_samples)
    return (k_gt + (k_eq + 1) / 2) / (m + 1)


def coverage_summary(levels, coverage) -> dict[str, float]:
    """Scalar summaries of a coverage curve.

    Args:
        levels: ``(L,)`` strictly increasing levels in [0, 1], ``L >= 2``.
        coverage: ``(L,)`` coverage at those levels, in [0, 1].

    Returns:
        ``area``: signed area between the curve and the diagonal over the levels' range,
        :math:`\\int (c(\\alpha) - \\alpha)\\,d\\alpha` by the trapezoidal rule (positive =
        conservative, negative = overconfident; in [-0.5, 0.5] on the full grid);
        ``abs_area``: :math:`\\int |c(\\alpha) - \\alpha|\\,d\\alpha` (trapezoidal rule on the
        absolute gaps; 0 only for a calibrated curve);
        ``worst_level``: the level with the largest absolute gap;
        ``worst_gap``: the signed gap :math:`c - \\alpha` there.

    Raises:
        ValueError: mismatched shapes, unsorted levels, values outside [0, 1].
    """
    lv = _levels(levels)
    cov = as_numpy(coverage, "coverage")
    if cov.shape != lv.shape:
        raise ValueError(f"coverage has shape {cov.shape}, levels {lv.shape}: they must match")
    if lv.size < 2 or (np.diff(lv) <= 0).any():
        raise ValueError("levels must hold at least two strictly increasing values")
    if not np.isfinite(cov).all() or (cov < 0).any() or (cov > 1).any():
        raise ValueError("coverage must be finite fractions in [0, 1]")
    gap = cov - lv
    worst = int(np.argmax(np.abs(gap)))
    return {
        "area": float(np.trapezoid(gap, lv)),
        "abs_area": float(np.trapezoid(np.abs(gap), lv)),
        "worst_level": float(lv[worst]),
        "worst_gap": float(gap[worst]),
    }


def coverage_band(coverage, n: int, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise Clopper–Pearson interval for the true coverage behind an estimated curve.

    The count ``k = n * coverage`` is treated as binomial; a fractional ``k`` (from tie-breaking)
    uses the same Beta quantiles. Each observation contributes a value in [0, 1] whose variance is
    at most the Bernoulli one, so the band is conservative.

    Args:
        coverage: ``(L,)`` coverage fractions in [0, 1], estimated from ``n`` observations.
        n: number of observations behind the curve (``n >= 1``).
        confidence: two-sided confidence of each pointwise interval, in (0, 1).

    Returns:
        ``(lower, upper)``, NumPy ``(L,)`` each.

    Raises:
        ValueError: ``n`` or ``confidence`` out of range, coverage outside [0, 1].
        TypeError: ``n`` not an integer.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise TypeError(f"n must be an integer number of observations, got {type(n).__name__}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    cov = as_numpy(coverage, "coverage")
    if not np.isfinite(cov).all() or (cov < 0).any() or (cov > 1).any():
        raise ValueError("coverage must be finite fractions in [0, 1]")
    k = cov * n
    tail = (1 - confidence) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        lower = np.where(k > 0, stats.beta.ppf(tail, np.maximum(k, 1e-300), n - k + 1), 0.0)
        upper = np.where(k < n, stats.beta.ppf(1 - tail, k + 1, np.maximum(n - k, 1e-300)), 1.0)
    return lower, upper
