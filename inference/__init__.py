"""Inference: NRE and ensembles, geodesic HMC, Riemannian MAP, sequential rounds (run_snre)."""

from inference.hmc import GeodesicHMC, chains
from inference.map import map_estimate
from inference.pipeline import GraspPlanner, PlanResult, load_planner
from inference.posterior import GraspPosterior
from inference.snre import PRESETS, SNREConfig, SNREResult, load_run, run_snre

__all__ = ["GeodesicHMC", "chains", "map_estimate", "GraspPosterior", "run_snre", "load_run",
           "SNREConfig", "SNREResult", "PRESETS", "load_planner", "GraspPlanner", "PlanResult"]
