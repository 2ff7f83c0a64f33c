"""Clutter removal (Table I): the protocol, its statistics, resumable paired runs, the oracle.

* :mod:`~sbi_grasp.evaluation.protocol` — one round of the benchmark and its random streams;
* :mod:`~sbi_grasp.evaluation.stats` — round-bootstrap intervals and paired differences;
* :mod:`~sbi_grasp.evaluation.store` — finished rounds on disk, so that a rerun resumes;
* :mod:`~sbi_grasp.evaluation.runner` — several planner variants over the same rounds;
* :mod:`~sbi_grasp.evaluation.oracle` — the ceiling: the best of N candidates tried in the
  simulator.
"""

from sbi_grasp.evaluation.oracle import OraclePlanner, oracle_candidates
from sbi_grasp.evaluation.protocol import (
    DYNAMICS,
    PLANNER_ERROR,
    SCENARIOS,
    STOP_REASONS,
    AttemptRecord,
    ClutterConfig,
    FunctionPlanner,
    Planner,
    RoundRecord,
    RoundStreams,
    SeedResult,
    TrialPlanner,
    clutter_removal,
    run_round,
    summarize_rounds,
)
from sbi_grasp.evaluation.runner import (
    Variant,
    default_out,
    format_per_object,
    format_table,
    per_object_removal,
    run_evaluation,
    run_stamp,
    summarize,
)
from sbi_grasp.evaluation.stats import (
    Interval,
    binomial_interval,
    paired_ratio_difference,
    ratio_interval,
)
from sbi_grasp.evaluation.store import ConfigMismatchError, RoundStore, store_folder

__all__ = [
    "Planner", "TrialPlanner", "FunctionPlanner", "ClutterConfig", "AttemptRecord",
    "RoundRecord", "SeedResult", "RoundStreams", "summarize_rounds", "run_round",
    "clutter_removal", "STOP_REASONS", "SCENARIOS", "DYNAMICS", "PLANNER_ERROR", "OraclePlanner",
    "oracle_candidates", "Variant", "run_evaluation", "run_stamp", "default_out", "summarize",
    "format_table", "per_object_removal", "format_per_object", "Interval",
    "ratio_interval", "binomial_interval", "paired_ratio_difference", "RoundStore",
    "ConfigMismatchError", "store_folder",
]
