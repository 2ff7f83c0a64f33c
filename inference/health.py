r"""The health record of one GeodesicHMC run, as plain numbers (``metrics.json``, benchmarks).

:func:`sampler_health` condenses the draws of a finished run of
:class:`~inference.hmc.GeodesicHMC` (and, when given, the way its chains were started) into

``chains``, ``warmup``, ``draws_per_chain``
    the run's size;
``r_hat_max``, ``ess_bulk_min``
    the largest rank-normalised split R-hat and the smallest bulk ESS (ArviZ) over the scalar
    components: the position and the nine entries of the grasp's rotation matrix (a quaternion
    and its negative are the same grasp, so raw quaternion coordinates would show R-hat where
    nothing is wrong);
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
from arviz_stats.base import array_stats

__all__ = ["HEALTH_KEYS", "sampler_health", "importance_ess", "merge_health"]

#: The keys of a health record, in order.
HEALTH_KEYS = ("chains", "warmup", "draws_per_chain", "r_hat_max", "ess_bulk_min",
               "accept_mean", "divergences", "sir_ess", "distinct_starts")


def importance_ess(log_weights) -> float:
    """Effective sample size ``(Σ w)² / Σ w²`` of unnormalised log importance weights."""
    lw = torch.as_tensor(log_weights, dtype=torch.float64).flatten()
    lw = lw[torch.isfinite(lw)]
    if lw.numel() == 0:
        return 0.0
    w = torch.softmax(lw, 0)
    return float(1.0 / (w * w).sum())


def _components(grouped: Mapping[str, torch.Tensor]) -> np.ndarray:
    """``(chains, draws, 12)``: the position and the rotation matrix of each draw."""
    from inference.posterior import sites_to_grasps
    from sbi_grasp.geometry import quat_to_matrix

    x = grouped["x"].detach().double()
    h = sites_to_grasps(x, grouped["q"].detach().double())
    R = quat_to_matrix(h[..., 3:] / h[..., 3:].norm(dim=-1, keepdim=True))
    return torch.cat([x, R.reshape(*R.shape[:-2], 9)], -1).numpy()


def sampler_health(mcmc, init: Mapping[str, Any] | None = None) -> dict[str, float]:
    """The health record of a finished GeodesicHMC run (module docstring for the keys).

    Args:
        mcmc: a ``pyro.infer.MCMC`` that ran a :class:`~inference.hmc.GeodesicHMC` over a grasp
            model (sites ``x`` and ``q``), or ``(kernel, grouped, warmup)`` for a kernel driven
            by hand (``grouped``: name → ``(chains, draws, *shape)``).
        init: how the chains were started (``GraspPosterior.last_init``: ``sir_ess``,
            ``distinct_starts``); missing values are NaN.

    Returns:
        name → number, the keys of :data:`HEALTH_KEYS`.
    """
    from inference.hmc import chains

    if isinstance(mcmc, tuple):
        kernel, grouped, warmup = mcmc
    else:
        kernel, grouped, warmup = mcmc.kernel, chains(mcmc), mcmc.warmup_steps
    grouped = {k: v.detach() for k, v in grouped.items() if k in ("x", "q")}
    if set(grouped) != {"x", "q"}:
        raise ValueError(f"the run has no grasp sites x and q (sites: {sorted(grouped)})")
    n_chains, draws = grouped["x"].shape[:2]
    stats = kernel.sample_stats()
    r_hat, ess = math.nan, math.nan
    if n_chains >= 2 and draws >= 4:
        comp = _components(grouped)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.asarray(array_stats.rhat(comp, chain_axis=0, draw_axis=1), np.float64)
            e = np.asarray(array_stats.ess(comp, chain_axis=0, draw_axis=1), np.float64)
        moving = comp.std(axis=(0, 1)) > 0  # a fixed entry (e.g. top-down rows) has no R-hat
        r_hat = float(np.max(r[moving])) if moving.any() else math.nan
        ess = float(np.min(e[moving])) if moving.any() else math.nan
    init = dict(init or {})
    return {
        "chains": int(n_chains),
        "warmup": int(warmup),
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
    runs (the largest when they differ); ``runs`` counts the records and
    ``global_moves_accepted`` (when recorded) is the mean. NaN entries are skipped; a key with
    only NaN stays NaN.
    """
    if not records:
        raise ValueError("merge_health needs at least one record")

    def col(key):
        v = np.array([float(r.get(key, math.nan)) for r in records])
        return v[np.isfinite(v)]

    def agg(key, fn):
        v = col(key)
        return float(fn(v)) if v.size else math.nan

    def count(key, fn):
        v = agg(key, fn)
        return int(v) if math.isfinite(v) else v

    return {
        "chains": count("chains", np.max),
        "warmup": count("warmup", np.max),
        "draws_per_chain": count("draws_per_chain", np.max),
        "r_hat_max": agg("r_hat_max", np.max),
        "ess_bulk_min": agg("ess_bulk_min", np.min),
        "accept_mean": agg("accept_mean", np.mean),
        "divergences": count("divergences", np.sum),
        "sir_ess": agg("sir_ess", np.min),
        "distinct_starts": agg("distinct_starts", np.min),
        "runs": len(records),
        **({"global_moves_accepted": agg("global_moves_accepted", np.mean)}
           if any("global_moves_accepted" in r for r in records) else {}),
    }
