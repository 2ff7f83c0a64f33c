r"""Bootstrap intervals of the clutter-removal rates, with rounds as the unit.

GSR and DR are ratios of sums over rounds, :math:`\hat\rho = \sum_r a_r / \sum_r b_r`
(successes over attempts, removed over placed). Attempts within a round are not independent (a
round's scene and its earlier grasps shape the later ones), so the interval resamples whole
rounds: draw ``n`` of the ``n`` rounds with replacement, recompute the ratio, and take the
2.5 % and 97.5 % quantiles of ``resamples`` such draws (percentile bootstrap).

Paired differences. Every planner of a run meets the same scenes (same seed and round index),
so the difference of two planners' rates is bootstrapped by resampling the *same* round indices
for both: the scene-to-scene spread, shared by both planners, cancels. The difference of a
planner with itself is exactly 0 in every resample.

The resampling generator is fixed (``seed``), so the same records give the same intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Interval", "bootstrap_indices", "ratio_interval", "paired_ratio_difference",
           "binomial_interval"]


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap interval (same units as the estimate)."""

    estimate: float
    low: float
    high: float
    level: float

    def to_dict(self) -> dict[str, float]:
        return {"estimate": self.estimate, "low": self.low, "high": self.high,
                "level": self.level}

    def scaled(self, factor: float) -> Interval:
        return Interval(self.estimate * factor, self.low * factor, self.high * factor,
                        self.level)


def bootstrap_indices(n: int, resamples: int = 2000, seed: int = 0) -> np.ndarray:
    """``(resamples, n)`` round indices drawn with replacement."""
    if n < 1:
        raise ValueError(f"need at least one round to bootstrap, got {n}")
    if resamples < 1:
        raise ValueError(f"resamples must be positive, got {resamples}")
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def _ratios(num: np.ndarray, den: np.ndarray, idx: np.ndarray) -> np.ndarray:
    top, bottom = num[idx].sum(-1), den[idx].sum(-1)
    return np.divide(top, bottom, out=np.zeros(len(idx)), where=bottom > 0)


def _as_counts(name: str, values: Sequence[float]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.ndim != 1 or not np.isfinite(a).all() or (a < 0).any():
        raise ValueError(f"{name} must be a 1-d array of non-negative counts")
    return a


def _interval(estimate: float, draws: np.ndarray, level: float) -> Interval:
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    tail = (1 - level) / 2
    low, high = np.quantile(draws, [tail, 1 - tail])
    return Interval(float(estimate), float(low), float(high), float(level))


def ratio_interval(num: Sequence[float], den: Sequence[float], *, level: float = 0.95,
                   resamples: int = 2000, seed: int = 0) -> Interval:
    """``sum(num) / sum(den)`` with a round-bootstrap interval.

    Args:
        num: ``(n,)`` per-round numerators (e.g. successes).
        den: ``(n,)`` per-round denominators (e.g. attempts).
    """
    a, b = _as_counts("num", num), _as_counts("den", den)
    if a.shape != b.shape:
        raise ValueError(f"num and den must have the same length, got {a.shape} and {b.shape}")
    estimate = a.sum() / b.sum() if b.sum() > 0 else 0.0
    draws = _ratios(a, b, bootstrap_indices(len(a), resamples, seed))
    return _interval(estimate, draws, level)


def paired_ratio_difference(num: Sequence[float], den: Sequence[float],
                            ref_num: Sequence[float], ref_den: Sequence[float], *,
                            level: float = 0.95, resamples: int = 2000,
                            seed: int = 0) -> Interval:
    """``ratio(num, den) − ratio(ref_num, ref_den)`` over the same rounds, paired bootstrap."""
    arrays = [_as_counts(n, v) for n, v in
              (("num", num), ("den", den), ("ref_num", ref_num), ("ref_den", ref_den))]
    if len({a.shape for a in arrays}) != 1:
        raise ValueError("paired rates need the same rounds: the four arrays differ in length")
    a, b, c, d = arrays
    estimate = ((a.sum() / b.sum() if b.sum() > 0 else 0.0)
                - (c.sum() / d.sum() if d.sum() > 0 else 0.0))
    idx = bootstrap_indices(len(a), resamples, seed)
    return _interval(estimate, _ratios(a, b, idx) - _ratios(c, d, idx), level)


def binomial_interval(successes: int, trials: int, *, level: float = 0.95) -> Interval:
    """``successes / trials`` with the exact (Clopper–Pearson) binomial interval.

    For small counts, where a bootstrap collapses (0 of 6 resamples to 0 of 6 every time):
    the per-object removal rates. The trials are taken as independent.
    """
    from scipy.stats import beta

    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of "
                         f"{trials}")
    tail = (1 - level) / 2
    low = float(beta.ppf(tail, successes, trials - successes + 1)) if successes else 0.0
    high = (float(beta.ppf(1 - tail, successes + 1, trials - successes))
            if successes < trials else 1.0)
    return Interval(successes / trials, low, high, float(level))
