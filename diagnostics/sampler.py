r"""The health record of one GeodesicHMC run, as plain numbers (``metrics.json``, benchmarks).

:func:`sampler_health` condenses a finished ``pyro.infer.MCMC`` run of
:class:`~inference.hmc.GeodesicHMC` (and, when given, the way its chains were started) into

``chains``, ``warmup``, ``draws_per_chain``
    the run's size;
``r_hat_max``, ``ess_bulk_min``
    the largest rank-normalised split R-hat and the smallest bulk ESS (ArviZ) over the scalar
    components: the position and the sign-invariant orientation statistics of
    :func:`~diagnostics.sbc.orientation_statistics` (a quaternion and its negative are the same
    grasp, so raw quaternion coordinates would show R-hat where nothing is wrong);
``accept_mean``, ``divergences``
    the mean Metropolis acceptance probability and the number of divergent transitions after
    warm-up;
``sir_ess``, ``distinct_starts``
    from the sampling-importance-resampling that chose the starting points: the effective
    sample size :math:`(\sum w)^2 / \sum w^2` of the importance weights of the pool, and how
    many different pool points the chains started from.

R-hat needs at least two chains and four draws per chain (ArviZ splits each chain in two);
below that it is NaN, and so is the ESS where it cannot be computed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from diagnostics.arrays import as_numpy

__all__ = ["HEALTH_KEYS", "sampler_health", "importance_ess", "merge_health"]

#: The keys of a health record, in order.
HEALTH_KEYS = ("chains", "warmup", "draws_per_chain", "r_hat_max", "ess_bulk_min",
               "accept_mean", "divergences", "sir_ess", "distinct_starts")


def importance_ess(log_weights) -> float:
    """Effective sample size ``(Σ w)² / Σ w²`` of unnormalised log importance weights."""
    lw = as_numpy(log_weights, "log_weights").ravel()
    lw = lw[np.isfinite(lw)]
    if lw.size == 0:
        return 0.0
    w = np.exp(lw - lw.max())
    return float(w.sum() ** 2 / (w * w).sum())


def _components(grouped: Mapping[str, torch.Tensor]) -> dict[str, np.ndarray]:
    from inference.posterior import sites_to_grasps

    x = as_numpy(grouped["x"], "x")
    q = grouped["q"]
    if q.shape[-1] == 2:  # 4-DoF: a yaw vector on S^1, turned into the grasp's quaternion
        q = sites_to_grasps(torch.as_tensor(grouped["x"]), torch.as_tensor(q))[..., 3:]
    return {"x": x, "q": as_numpy(q, "q")}


def sampler_health(mcmc, init: Mapping[str, Any] | None = None) -> dict[str, float]:
    """The health record of a finished GeodesicHMC run (module docstring for the keys).

    Args:
        mcmc: a ``pyro.infer.MCMC`` that ran a :class:`~inference.hmc.GeodesicHMC` over a grasp
            model (sites ``x`` and ``q``).
        init: how the chains were started (``GraspPosterior.last_init``: ``sir_ess``,
            ``distinct_starts``); missing values are NaN.

    Returns:
        name → number, the keys of :data:`HEALTH_KEYS`.
    """
    from diagnostics.mcmc import mcmc_summary, to_datatree
    from inference.hmc import chains

    grouped = {k: v.detach() for k, v in chains(mcmc).items() if k in ("x", "q")}
    if set(grouped) != {"x", "q"}:
        raise ValueError(f"the run has no grasp sites x and q (sites: {sorted(grouped)})")
    n_chains, draws = grouped["x"].shape[:2]
    kernel = mcmc.kernel
    stats = kernel.sample_stats()
    r_hat, ess = math.nan, math.nan
    if n_chains >= 2 and draws >= 4:
        table = mcmc_summary(to_datatree(_components(grouped)))
        r_hat = float(table.attrs["max_r_hat"])
        ess = float(table.attrs["min_ess_bulk"])
    init = dict(init or {})
    return {
        "chains": int(n_chains),
        "warmup": int(mcmc.warmup_steps),
        "draws_per_chain": int(draws),
        "r_hat_max": r_hat,
        "ess_bulk_min": ess,
        "accept_mean": float(stats["accept_prob"].mean()),
        "divergences": int(stats["diverging"].sum()),
        "sir_ess": float(init.get("sir_ess", math.nan)),
        "distinct_starts": float(init.get("distinct_starts", math.nan)),
    }


def merge_health(records: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """One record for many runs (e.g. the scenes of a round): the worst or typical value.

    ``r_hat_max`` is the largest, ``ess_bulk_min``, ``sir_ess`` and ``distinct_starts`` the
    smallest, ``accept_mean`` the mean, ``divergences`` the sum; the sizes are those of the
    runs (the largest when they differ). NaN entries are skipped; a key with only NaN stays NaN.
    """
    if not records:
        raise ValueError("merge_health needs at least one record")

    def col(key):
        v = np.array([float(r.get(key, math.nan)) for r in records])
        return v[np.isfinite(v)]

    def agg(key, fn):
        v = col(key)
        return float(fn(v)) if v.size else math.nan

    return {
        "chains": int(agg("chains", np.max)),
        "warmup": int(agg("warmup", np.max)),
        "draws_per_chain": int(agg("draws_per_chain", np.max)),
        "r_hat_max": agg("r_hat_max", np.max),
        "ess_bulk_min": agg("ess_bulk_min", np.min),
        "accept_mean": agg("accept_mean", np.mean),
        "divergences": int(agg("divergences", np.sum)),
        "sir_ess": agg("sir_ess", np.min),
        "distinct_starts": agg("distinct_starts", np.min),
        "runs": len(records),
    }
