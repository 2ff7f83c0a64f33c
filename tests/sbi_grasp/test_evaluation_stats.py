"""Round-bootstrap intervals and paired differences of the clutter-removal rates."""

import numpy as np
import pytest

from sbi_grasp.evaluation.stats import paired_ratio_difference, ratio_interval


def _rounds(n, p, rng):
    """Per-round (successes, attempts): 1–5 attempts, each a success with probability p."""
    attempts = rng.integers(1, 6, n)
    return rng.binomial(attempts, p), attempts


def test_interval_holds_the_estimate_and_narrows_with_more_rounds():
    rng = np.random.default_rng(0)
    widths = []
    for n in (20, 200):
        s, a = _rounds(n, 0.8, rng)
        i = ratio_interval(s, a)
        assert i.estimate == pytest.approx(s.sum() / a.sum())
        assert i.low <= i.estimate <= i.high and 0 <= i.low and i.high <= 1
        widths.append(i.high - i.low)
    # the width scales as 1/sqrt(n): about 3.2x narrower for 10x the rounds; 0.6 leaves room
    # for the Monte Carlo error of two 20-round / 200-round samples
    assert widths[1] < 0.6 * widths[0]


def test_interval_covers_the_rate_of_a_known_process():
    """95 % intervals from 200 independent 30-round runs of a known rate: coverage 0.95 ± 3 sd
    of a binomial proportion over 200 runs (sd = 0.015), widened by 0.02 for the percentile
    bootstrap's known undercoverage at 30 rounds."""
    rng = np.random.default_rng(1)
    hits = 0
    for k in range(200):
        s, a = _rounds(30, 0.75, rng)
        i = ratio_interval(s, a, resamples=500, seed=k)
        hits += i.low <= 0.75 <= i.high
    assert 0.95 - 3 * 0.015 - 0.02 <= hits / 200 <= 0.95 + 3 * 0.015


def test_paired_difference():
    rng = np.random.default_rng(2)
    s, a = _rounds(40, 0.7, rng)
    same = paired_ratio_difference(s, a, s, a)
    assert same.estimate == same.low == same.high == 0.0
    # a planner that succeeds once more in every third round: paired, the interval sits above 0
    better = s.copy()
    better[::3] = np.minimum(s + 1, a)[::3]
    d = paired_ratio_difference(better, a, s, a)
    assert d.estimate == pytest.approx(better.sum() / a.sum() - s.sum() / a.sum())
    assert 0 < d.low <= d.estimate <= d.high
    # unpaired, the two rates' intervals overlap: pairing is what resolves the difference
    assert ratio_interval(better, a).low < ratio_interval(s, a).high
    with pytest.raises(ValueError, match="same rounds"):
        paired_ratio_difference(s[:-1], a[:-1], s, a)
