"""Bootstrap coverage intervals over scenes, and `sbi-grasp calibrate` end to end (resumable).

Statistical tolerance: with 4000 exactly uniform credibility levels the curve's deviation from
the diagonal has a standard deviation below 0.008 at every level; the check allows 0.04 (5 sd).
"""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from diagnostics.coverage import bootstrap_coverage, coverage_contributions
from sbi_grasp.cli import main


def _terms_from_levels(ell, levels):
    """Coverage terms of truths whose credibility levels are ``ell`` (m large, no ties)."""
    m = 999
    k_gt = np.round(np.asarray(ell) * (m + 1) - 0.5)
    lps = np.tile(-np.arange(m, dtype=float), (len(ell), 1))  # sample j has density -j
    lpt = -(k_gt - 0.5)  # k_gt samples lie strictly above the truth
    return coverage_contributions(lpt, lps, levels)[1]


def test_exact_levels_give_the_diagonal_inside_the_band():
    rng = np.random.default_rng(0)
    levels = np.linspace(0, 1, 21)
    terms = _terms_from_levels(rng.uniform(size=4000), levels)
    b = bootstrap_coverage(terms, rng.integers(0, 200, 4000), n_boot=300, rng=rng)
    assert np.abs(b["coverage"] - levels).max() < 0.04
    inner = (levels > 0.05) & (levels < 0.95)
    assert np.all(b["low"][inner] < b["coverage"][inner])
    assert np.all(b["high"][inner] > b["coverage"][inner])
    assert b["scenes"] == 200


def test_truth_and_scene_weighting_differ_as_stated():
    levels = np.array([0.0, 0.5, 1.0])
    # scene 0: nine truths deep inside their regions; scene 1: one truth far outside
    terms = _terms_from_levels([0.05] * 9 + [0.95], levels)
    groups = np.array([0] * 9 + [1])
    by_truth = bootstrap_coverage(terms, groups, weighting="truth", n_boot=50)
    by_scene = bootstrap_coverage(terms, groups, weighting="scene", n_boot=50)
    assert by_truth["coverage"][1] == pytest.approx(0.9)
    assert by_scene["coverage"][1] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="weighting"):
        bootstrap_coverage(terms, groups, weighting="object")


def test_bootstrap_intervals_widen_when_truths_share_a_scene():
    rng = np.random.default_rng(1)
    levels = np.linspace(0, 1, 11)
    # 20 scenes, 50 truths each, all truths of a scene at the same level: 20 effective values
    ell = np.repeat(rng.uniform(size=20), 50)
    terms = _terms_from_levels(ell, levels)
    shared = bootstrap_coverage(terms, np.repeat(np.arange(20), 50), n_boot=300, rng=rng)
    alone = bootstrap_coverage(terms, np.arange(1000), n_boot=300, rng=rng)
    width = lambda b: (b["high"] - b["low"])[5]  # noqa: E731
    assert width(shared) > 3 * width(alone)


@pytest.mark.slow
def test_calibrate_command_writes_coverage_and_resumes(smoke_run, tmp_path):
    out = tmp_path / "cal"
    # the smoke run's objects: the embedded set (no --objects)
    args = ["calibrate", "--model-dir", str(smoke_run), "--scenes", "2", "--seed", "3",
            "--out", str(out), "--grasps", "64,16", "--samples", "8", "--chains", "4",
            "--warmup", "4", "--leapfrog-steps", "2", "--control-truths", "3"]
    runner = CliRunner()
    first = runner.invoke(main, args)
    assert first.exit_code == 0, first.output
    result = json.loads((out / "coverage.json").read_text())
    assert (out / "coverage.png").stat().st_size > 1000
    assert [r["round"] for r in result["rounds"]] == [0, 1]
    for r in result["rounds"]:
        c = r["control"]
        assert c["truths"] == 2 * 3
        assert len(c["levels"]) == len(c["coverage"]) == len(c["band_low"])
        assert all(lo <= v + 1e-12 and v <= hi + 1e-12 for lo, v, hi in
                   zip(c["band_low"], c["coverage"], c["band_high"], strict=True))
        assert "scene_weighted" in c
        lo, hi = c["signed_area_interval"]
        assert lo <= c["signed_area"] + 1e-12 and c["signed_area"] <= hi + 1e-12
        assert c["verdict"]["calibrated"] == (not c["verdict"]["below"]
                                              and not c["verdict"]["above"])
        if r["truths"]:
            assert r["ensemble"]["truths"] == r["truths"]
            assert len(r["members"]) == 2
    records = (out / "scenes" / "round-1.jsonl").read_text()
    again = runner.invoke(main, args)  # resumes: nothing is sampled again
    assert again.exit_code == 0, again.output
    assert (out / "scenes" / "round-1.jsonl").read_text() == records
    assert json.loads((out / "coverage.json").read_text())["rounds"] == result["rounds"]
    changed = runner.invoke(main, [*args[:-1], "4"])
    assert changed.exit_code != 0 and "other settings" in changed.output
    one = tmp_path / "cal1"
    only = runner.invoke(main, [*args[:8], str(one), *args[9:], "--rounds", "1"])
    assert only.exit_code == 0, only.output
    assert [r["round"] for r in json.loads((one / "coverage.json").read_text())["rounds"]] == [1]
    bad = runner.invoke(main, [*args[:8], str(one), *args[9:], "--rounds", "7"])
    assert bad.exit_code != 0 and "7" in bad.output


def test_simultaneous_band_is_wider_than_pointwise_and_holds_exact_curves():
    # 30 exact repeats of 40 scenes x 10 truths: a 95 % band for the whole curve is left
    # in about 5 % of them (binomial: more than 6 of 30 has probability < 0.2 %), while the
    # pointwise band, wider nowhere, is left at least as often.
    from diagnostics.calibrate import simultaneous_band

    levels = np.linspace(0, 1, 51)
    inner = (levels > 0) & (levels < 1)
    rng = np.random.default_rng(2)
    left_sim = left_pw = 0
    for _ in range(30):
        groups = np.repeat(np.arange(40), 10)
        terms = _terms_from_levels(rng.uniform(size=400), levels)
        sim = simultaneous_band(terms, groups, levels, n_boot=300, rng=rng)
        pw = bootstrap_coverage(terms, groups, n_boot=300, rng=rng)
        lo, hi = np.asarray(sim["low"]), np.asarray(sim["high"])
        assert np.all(lo[inner] <= pw["low"][inner] + 0.01)
        assert np.all(hi[inner] >= pw["high"][inner] - 0.01)
        left_sim += bool(np.any(inner & ((levels < lo) | (levels > hi))))
        left_pw += bool(np.any(inner & ((levels < pw["low"]) | (levels > pw["high"]))))
    assert left_sim <= 6
    assert left_pw >= left_sim


def test_verdict_reads_the_band_against_the_diagonal():
    from diagnostics.calibrate import verdict

    levels = np.linspace(0, 1, 5)
    on = verdict(levels, levels - 0.05, levels + 0.05)
    assert on["calibrated"] and on["not_overconfident"] and not on["below"] and not on["above"]
    low = verdict(levels, levels - 0.2, levels - 0.01)  # the whole band under the diagonal
    assert not low["calibrated"] and not low["not_overconfident"]
    assert low["below"] == [0.25, 0.5, 0.75]  # levels 0 and 1 are not tested
    high = verdict(levels, levels + 0.01, levels + 0.2)
    assert not high["calibrated"] and high["not_overconfident"] and high["above"] == [0.25, 0.5,
                                                                                        0.75]


def test_signed_area_interval_covers_an_exact_curve_and_excludes_a_biased_one():
    # 30 exact repeats of 100 scenes x 8 truths: the 95 % interval of the signed area holds 0
    # in about 95 % of them; fewer than 24 of 30 has binomial probability < 0.1 %. Truths whose
    # levels are U(0, 1)^0.7 (an overconfident estimator: the curve is α^(1/0.7) < α, signed
    # area 1/(1 + 1/0.7) - 1/2 = -0.088) give an interval below 0 every time (the interval's
    # half-width here is ~0.02, the bias 4 such half-widths).
    from diagnostics.calibrate import simultaneous_band

    levels = np.linspace(0, 1, 51)
    rng = np.random.default_rng(4)
    groups = np.repeat(np.arange(100), 8)
    held = 0
    for _ in range(30):
        exact = simultaneous_band(_terms_from_levels(rng.uniform(size=800), levels), groups,
                                  levels, n_boot=300, rng=rng)
        held += exact["area_low"] < 0 < exact["area_high"]
        biased = simultaneous_band(_terms_from_levels(rng.uniform(size=800) ** 0.7, levels),
                                   groups, levels, n_boot=300, rng=rng)
        assert biased["area_high"] < 0
    assert held >= 24


@pytest.mark.parametrize("n_rounds", [1, 2])
def test_coverage_figure_caption_fits_the_figure(n_rounds):
    from diagnostics.calibrate import plot_coverage_rounds

    levels = np.linspace(0, 1, 11)
    curve = {"levels": levels, "coverage": levels, "truths": 10}
    rounds = [{"round": k, "members": [dict(curve)], "control": dict(curve),
               "ensemble": {**curve, "band_low": levels - 0.05, "band_high": levels + 0.05,
                            "signed_area": 0.0}} for k in range(n_rounds)]
    fig = plot_coverage_rounds({"rounds": rounds})
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    box = fig._suptitle.get_window_extent(canvas.get_renderer())
    width = fig.get_figwidth() * fig.dpi
    assert box.x0 >= 0 and box.x1 <= width, (box, width)
