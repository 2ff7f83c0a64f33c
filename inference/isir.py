r"""Samples of a grasp posterior by GeodesicHMC with global moves (iterated SIR from p_0).

The targets :math:`\pi(h) \propto p_0(h \mid P)\, R(h)`, :math:`R = \prod_k \hat r_k`, have
several modes (objects, sides of an object, the two finger orders), and local HMC moves do not
cross between them: chains stay where they started, and their R-hat stays far above 1 however
long they run. Because :math:`p_0` has an exact sampler, one move crosses anywhere: *iterated
sampling-importance-resampling* (i-SIR; Andrieu, Doucet & Holenstein 2010, Andrieu, Lee &
Vihola 2018). For each chain at :math:`h`, draw :math:`K-1` fresh exact :math:`p_0` candidates,
and pick the next state among the :math:`K` points (the current one included) with probability
proportional to :math:`R`. This kernel leaves :math:`\pi` invariant, so alternating it with
GeodesicHMC transitions (which refine locally) keeps every chain exact, and the chains mix
across modes at a rate set by :math:`K` times the relative effective sample size of
:math:`R` under :math:`p_0`.

Every chain gets its own candidates, so the chains stay independent (R-hat assumes it). The
candidates do not depend on the chains' states, so those of many moves are drawn, and their
ratios evaluated, in one batch (up to :data:`CANDIDATE_BATCH` points): a p_0 draw costs a tenth
as much in a batch of 25,000 as in one of 600, and the candidates are most of a run's time.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from inference.hmc import GeodesicHMC

__all__ = ["sample_with_global_moves", "CANDIDATE_BATCH"]

#: The most candidates drawn (and scored) in one batch.
CANDIDATE_BATCH = 32768


def _log_ratio(post, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return post.log_ratio(post.module.to_grasp(x, q)).double()


def sample_with_global_moves(post, num_samples: int, *, num_chains: int, warmup_steps: int,
                             num_steps: int, candidates: int, seed: int,
                             step_size: float = 0.05) -> tuple[dict, dict[str, Any]]:
    """GeodesicHMC transitions of ``post``'s target, each followed by an i-SIR move.

    Args:
        post: a :class:`~inference.posterior.GraspPosterior` with at least one ratio.
        num_samples: draws per chain after warm-up.
        num_chains: chains run together.
        warmup_steps: GeodesicHMC warm-up transitions (the global moves run during warm-up
            too, so chains reach their modes early).
        num_steps: leapfrog steps per transition.
        candidates: ``K``, the points among which each global move chooses (``K - 1`` fresh
            p_0 draws per chain and move); ``1`` turns the moves off.
        seed: seeds the chains' starts, the kernel, the candidates and the choices.
        step_size: the initial step size.

    Returns:
        ``(grouped, info)``: name → ``(num_chains, num_samples, *shape)`` site values, and
        ``{"kernel", "warmup", "init", "moved"}`` (``moved``: fraction of global moves after
        warm-up that changed the state) for :func:`~inference.health.sampler_health`.
    """
    if not post.ratios:
        raise ValueError("the posterior has no ratio: its target p_0 has an exact sampler")
    if candidates < 1:
        raise ValueError(f"candidates must be >= 1, got {candidates}")
    init = post.initial_points(num_chains, 32 * num_chains, seed)
    kernel = GeodesicHMC(post.conditioned_model(), step_size=step_size, num_steps=num_steps,
                         num_chains=num_chains, init_params=init, seed=seed)
    kernel.setup(warmup_steps)
    params = dict(kernel.initial_params)
    gen = torch.Generator().manual_seed(int(seed) + 1)
    to_u = kernel.transforms
    kept: dict[str, list[torch.Tensor]] = {"x": [], "q": []}
    moved, moves = 0, 0
    c = num_chains
    total = warmup_steps + num_samples
    per_move = c * (candidates - 1)
    block = max(1, CANDIDATE_BATCH // max(per_move, 1))
    for i in range(total):
        params = kernel.sample(params)
        if candidates > 1:
            if i % block == 0:  # the candidates of the next `block` moves, drawn together
                nb = min(block, total - i)
                pool = post.sample_prior(nb * per_move, seed=int(seed) * 1009 + i + 7)
                pool_lw = _log_ratio(post, pool["x"], pool["q"])
            j = (i % block) * per_move
            fresh = {k: v[j:j + per_move] for k, v in pool.items()}
            cur = kernel.constrain(params)
            lw_cur = _log_ratio(post, cur["x"], cur["q"])
            lw_new = pool_lw[j:j + per_move].reshape(c, candidates - 1)
            lw = torch.cat([lw_cur[:, None], lw_new], 1)
            u = torch.rand(lw.shape, generator=gen, dtype=torch.float64).clamp_min(1e-300)
            pick = torch.argmax(lw - torch.log(-torch.log(u)), 1)
            jump = pick > 0
            if bool(jump.any()):
                rows = torch.nonzero(jump).flatten()
                flat = rows * (candidates - 1) + (pick[rows] - 1)
                new = {}
                for k in ("x", "q"):
                    v = cur[k].clone()
                    v[rows] = fresh[k][flat].to(v.dtype)
                    new[k] = v
                params = {k: (to_u[k](new[k]) if k in to_u else new[k]) for k in params}
            if i >= warmup_steps:
                moved += int(jump.sum())
                moves += c
        if i >= warmup_steps:
            cur = kernel.constrain(params)
            for k in kept:
                kept[k].append(cur[k].detach())
    grouped = {k: torch.stack(v, 1) for k, v in kept.items()}
    info = {"kernel": kernel, "warmup": warmup_steps, "init": dict(post.last_init),
            "moved": moved / moves if moves else math.nan}
    return grouped, info
