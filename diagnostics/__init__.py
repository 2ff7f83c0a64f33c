"""Diagnostics: posterior coverage, simulation-based calibration, MCMC health (ArviZ)."""

from diagnostics.coverage import (
    coverage_band,
    coverage_summary,
    expected_coverage,
    truth_credibility,
)
from diagnostics.mcmc import mcmc_summary, sampler_summary, to_datatree
from diagnostics.sbc import orientation_statistics, sbc_ranks, sbc_uniformity

__all__ = [
    "expected_coverage",
    "coverage_summary",
    "coverage_band",
    "truth_credibility",
    "sbc_ranks",
    "sbc_uniformity",
    "orientation_statistics",
    "to_datatree",
    "mcmc_summary",
    "sampler_summary",
]
