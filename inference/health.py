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
    many different pool points the chains started from;
``r_hat_iid``, ``r_hat_iid_q95``, ``r_hat_components``
    R-hat's own noise floor: the median and the 95 % quantile of the same statistic (the
    largest over ``r_hat_components`` components of rank-normalised split R-hat) for *exact
    independent* draws of the same shape (chains × draws), by simulation
    (:func:`iid_r_hat`). With 10 chains of 15 draws the median is 1.057 and the 95 % quantile
    1.095: an ``r_hat_max`` within the floor is what exact samples show, one above its 95 %
    quantile is evidence of chains that disagree.

Rank normalisation makes R-hat invariant to monotone transforms of each component, so the
floor simulated from standard normal draws holds for any continuous target; the simulation
treats the components as independent, while the position and rotation entries of a grasp are
correlated, so the floor of the largest component is slightly high (conservative).

R-hat needs at least two chains and four draws per chain (ArviZ splits each chain in two);
below that it is NaN, and so is the ESS where it cannot be computed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from arviz_stats.base import array_stats

__all__ = ["HEALTH_KEYS", "sampler_health", "importance_ess", "merge_health", "split_r_hat",
           "iid_r_hat"]

#: The keys of a health record, in order.
HEALTH_KEYS = ("chains", "warmup", "draws_per_chain", "r_hat_max", "ess_bulk_min",
               "accept_mean", "divergences", "sir_ess", "distinct_starts", "r_hat_iid",
               "r_hat_iid_q95", "r_hat_components")

#: Simulated replicates behind the noise floor, and their seed.
IID_REPLICATES = 2000
_IID_SEED = 20261215


def _z_scale(a: np.ndarray, ties: bool = True) -> np.ndarray:
    """Rank-normalise over the last two axes (ArviZ's Blom offset 3/8, average ties)."""
    from scipy import special, stats

    flat = a.reshape(*a.shape[:-2], -1)
    if ties:
        r = stats.rankdata(flat, axis=-1, method="average")
    else:  # continuous draws: ranks by sorting (faster)
        r = np.argsort(np.argsort(flat, -1), -1) + 1.0
    n = flat.shape[-1]
    return special.ndtri((r - 0.375) / (n + 0.25)).reshape(a.shape)


def _classic_r_hat(a: np.ndarray) -> np.ndarray:
    n = a.shape[-1]
    between = n * np.var(a.mean(-1), axis=-1, ddof=1)
    within = np.var(a, axis=-1, ddof=1).mean(-1)
    return np.sqrt((between / within + n - 1) / n)


def split_r_hat(a: np.ndarray, ties: bool = True) -> np.ndarray:
    """Rank-normalised split R-hat (Vehtari et al. 2021; ArviZ's ``rhat``), vectorised.

    Args:
        a: ``(*, chains, draws)`` with at least 2 chains and 4 draws.
        ties: whether ``a`` may hold equal values (average ranks); ``False`` for continuous
            draws, ranked faster by sorting (the few equal folded values, e.g. the two draws
            either side of an even count's median, are then ranked in their order).

    Returns:
        ``(*)``: the larger of the bulk and the folded (tail) R-hat of each batch entry.
    """
    a = np.asarray(a, np.float64)
    half = a.shape[-1] // 2
    split = np.concatenate([a[..., :half], a[..., -half:]], -2)
    bulk = _classic_r_hat(_z_scale(split, ties))
    med = np.median(split.reshape(*split.shape[:-2], -1), -1)[..., None, None]
    tail = _classic_r_hat(_z_scale(np.abs(split - med), ties))
    return np.maximum(bulk, tail)


@functools.lru_cache(maxsize=64)
def _iid_floor_draws(chains: int, draws: int, components: int) -> np.ndarray:
    """``(IID_REPLICATES,)`` simulated values of the per-run statistic for exact draws."""
    rng = np.random.default_rng([_IID_SEED, chains, draws, components])
    out = np.empty(IID_REPLICATES)
    step = 500
    for i in range(0, IID_REPLICATES, step):
        z = rng.standard_normal((step, components, chains, draws))
        out[i:i + step] = split_r_hat(z, ties=False).max(-1)
    out.setflags(write=False)
    return out


def iid_r_hat(chains: int, draws: int, components: int = 12, runs: int = 1,
              reduce: str = "max", q: float = 0.5) -> float:
    """The ``q`` quantile of R-hat's statistic for exact independent draws, by simulation.

    The statistic is the largest over ``components`` independent components of
    :func:`split_r_hat` of ``chains × draws`` draws, then reduced over ``runs`` independent
    runs of that shape (``"max"`` or ``"median"``, as :func:`merge_health` reduces the runs'
    records). Returns NaN below 2 chains, 4 draws or 1 component.
    """
    return _iid_quantile([(chains, draws, components)] * max(int(runs), 1), reduce, q)


def _iid_quantile(shapes: Sequence[tuple[int, int, int]], reduce: str, q: float) -> float:
    """:func:`iid_r_hat` for runs of possibly different shapes ``(chains, draws, components)``.

    The per-run values are simulated once per shape (standard normal draws, fixed seed) and
    cached; several runs are combined by resampling them, with a fixed seed, replicate-wise.
    """
    if reduce not in ("max", "median"):
        raise ValueError(f"reduce must be 'max' or 'median', got {reduce!r}")
    shapes = [tuple(int(v) for v in s) for s in shapes]
    if not shapes or any(c < 2 or d < 4 or k < 1 for c, d, k in shapes):
        return math.nan
    if len(shapes) == 1:
        return float(np.quantile(_iid_floor_draws(*shapes[0]), q))
    rng = np.random.default_rng([_IID_SEED, len(shapes)])
    cols = [_iid_floor_draws(*s)[rng.integers(0, IID_REPLICATES, IID_REPLICATES)]
            for s in shapes]
    table = np.stack(cols, -1)
    stat = table.max(-1) if reduce == "max" else np.median(table, -1)
    return float(np.quantile(stat, q))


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
    r_hat, ess, n_comp = math.nan, math.nan, 0
    if n_chains >= 2 and draws >= 4:
        comp = _components(grouped)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.asarray(array_stats.rhat(comp, chain_axis=0, draw_axis=1), np.float64)
            e = np.asarray(array_stats.ess(comp, chain_axis=0, draw_axis=1), np.float64)
        moving = comp.std(axis=(0, 1)) > 0  # a fixed entry (e.g. top-down rows) has no R-hat
        r_hat = float(np.max(r[moving])) if moving.any() else math.nan
        ess = float(np.min(e[moving])) if moving.any() else math.nan
        n_comp = int(moving.sum())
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
        "r_hat_iid": iid_r_hat(n_chains, draws, n_comp),
        "r_hat_iid_q95": iid_r_hat(n_chains, draws, n_comp, q=0.95),
        "r_hat_components": n_comp,
    }


def merge_health(records: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """One record for many runs (e.g. the scenes of a round): the worst or typical value.

    ``r_hat_max`` is the largest, ``ess_bulk_min``, ``sir_ess`` and ``distinct_starts`` the
    smallest, ``accept_mean`` the mean, ``divergences`` the sum; the sizes are those of the
    runs (the largest when they differ); ``runs`` counts the records and
    ``global_moves_accepted`` (when recorded) is the mean. NaN entries are skipped; a key with
    only NaN stays NaN.

    ``r_hat_median`` is the median over the runs of their ``r_hat_max``. The noise floors are
    those of the same reductions for exact draws of the runs' shapes (:func:`iid_r_hat`):
    ``r_hat_iid`` and ``r_hat_iid_q95`` the median and 95 % quantile of the largest over as
    many runs (compare with ``r_hat_max``), ``r_hat_iid_median`` the median of their median
    (compare with ``r_hat_median``); over the runs that have an R-hat, a record without
    ``r_hat_components`` counting 12.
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

    shapes = [(int(r["chains"]), int(r["draws_per_chain"]), int(r.get("r_hat_components", 12)))
              for r in records if math.isfinite(float(r.get("r_hat_max", math.nan)))
              and "chains" in r and "draws_per_chain" in r]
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
        "r_hat_iid": _iid_quantile(shapes, "max", 0.5),
        "r_hat_iid_q95": _iid_quantile(shapes, "max", 0.95),
        "r_hat_components": count("r_hat_components", np.max),
        "r_hat_median": agg("r_hat_max", np.median),
        "r_hat_iid_median": _iid_quantile(shapes, "median", 0.5),
        "runs": len(records),
        **({"global_moves_accepted": agg("global_moves_accepted", np.mean)}
           if any("global_moves_accepted" in r for r in records) else {}),
    }
