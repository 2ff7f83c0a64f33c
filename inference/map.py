r"""Riemannian maximum a posteriori estimate of a Pyro model's latent sites (paper Sec. III-D).

The MAP of eq. (12), :math:`\hat h^* = \arg\max_h \hat r(S=1 \mid h, o, P)\, p(h \mid o, P)`, is
found by minimising eq. (13), :math:`f(h) = -\log \hat r - \log p`, whose Euclidean gradient
splits as in eq. (14). Here :math:`-f` is the model's full log joint: every sample site (latent
and observed) plus the ``pyro.factor`` terms (the learned log-ratio).

Procedure (paper Sec. IV: 20 best of 1800 prior draws, 100 steps):

1. ``num_candidates`` candidates are drawn by running the model's sample statements forward
   under a vectorising plate (factors are not sampled, they only weigh), or taken from the caller.
2. The log joint of all candidates is evaluated in one batched call; the ``top_k`` best are kept.
3. ``num_steps`` of ``geoopt.optim.RiemannianAdam`` refine them together. Sphere sites are
   ``geoopt.ManifoldParameter`` on ``geoopt.Sphere``: the Riemannian gradient is the projection
   of eq. (15), :math:`\operatorname{grad} f(\xi) = (I - \xi\xi^\top)\nabla f(\xi)`, and the
   update follows eq. (16), :math:`h_{k+1} = \operatorname{Exp}_{h_k}(-\alpha_k \operatorname{grad}
   f(h_k))` (with Adam's moment estimates and geoopt's retraction). Real sites are plain
   Euclidean parameters; sites on an interval or half-line are optimised in their own
   coordinates and projected back into the support after every step (clamped to the bounds
   moved inwards by :math:`10^{-6}` of the interval's width, so that half-open supports such as
   ``Uniform``'s stay valid). The learning rate follows a cosine decay to zero over the steps.
4. Each candidate keeps the best point it visited (so the result is never worse than its start);
   candidates are returned sorted by log joint.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import geoopt
import numpy as np
import torch
from pyro.distributions import constraints
from torch import Tensor

from inference.hmc import SiteSpec, VectorisedModel

__all__ = ["map_estimate"]

_MARGIN = 1e-6


def _bounds(spec: SiteSpec) -> tuple[Tensor | float | None, Tensor | float | None]:
    base = spec.support
    while isinstance(base, constraints.independent):
        base = base.base_constraint
    lower = getattr(base, "lower_bound", None)
    upper = getattr(base, "upper_bound", None)
    if lower is not None and upper is not None:
        width = torch.as_tensor(upper) - torch.as_tensor(lower)
        return lower + _MARGIN * width, upper - _MARGIN * width
    if lower is not None:
        return lower + _MARGIN * torch.as_tensor(lower).abs().clamp(min=1.0), None
    if upper is not None:
        return None, upper - _MARGIN * torch.as_tensor(upper).abs().clamp(min=1.0)
    return None, None


def _project_(p: Tensor, bounds: tuple[Tensor | None, Tensor | None]) -> None:
    if bounds[0] is not None or bounds[1] is not None:
        with torch.no_grad():
            p.clamp_(*bounds)


def _nan_to_neginf(x: Tensor) -> Tensor:
    return torch.where(torch.isnan(x), torch.full_like(x, -math.inf), x)


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_candidates(candidates: Mapping[str, Tensor], specs: Mapping[str, SiteSpec]
                      ) -> dict[str, Tensor]:
    if not isinstance(candidates, Mapping):
        raise TypeError(f"candidates must be a dict site -> (n, *shape), got "
                        f"{type(candidates).__name__}")
    missing = set(specs) - set(candidates)
    extra = set(candidates) - set(specs)
    if missing or extra:
        raise ValueError(f"candidates must give exactly the latent sites {sorted(specs)}; "
                         f"missing {sorted(missing)}, unknown {sorted(extra)}")
    n = None
    out = {}
    for k, spec in specs.items():
        v = candidates[k]
        if not isinstance(v, Tensor):
            raise TypeError(f"candidates['{k}'] must be a tensor, got {type(v).__name__}")
        if v.dim() != len(spec.shape) + 1 or v.shape[1:] != spec.shape:
            raise ValueError(f"candidates['{k}'] has shape {tuple(v.shape)}; expected "
                             f"(n, {', '.join(map(str, spec.shape))})")
        if n is None:
            n = v.shape[0]
        elif v.shape[0] != n:
            raise ValueError(f"candidates disagree on n: {n} vs {v.shape[0]} for '{k}'")
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"candidates['{k}'] contains NaN or infinite values")
        if spec.kind == "sphere":
            norm = torch.linalg.vector_norm(v, dim=-1)
            if bool(((norm - 1).abs() > 1e-4).any()):
                raise ValueError(f"candidates['{k}'] must be unit vectors (norms range "
                                 f"{float(norm.min()):.4g} to {float(norm.max()):.4g})")
            v = v / norm[..., None]
        elif spec.kind == "constrained" and not bool(spec.support.check(v).all()):
            raise ValueError(f"candidates['{k}'] lies outside its support {spec.support}")
        out[k] = v.detach().clone()
    if n == 0:
        raise ValueError("candidates are empty")
    return out


def map_estimate(
    model: Callable,
    *args,
    num_candidates: int = 1800,
    top_k: int = 20,
    num_steps: int = 100,
    lr: float | Mapping[str, float] = 0.01,
    candidates: Mapping[str, Tensor] | None = None,
    return_all: bool = False,
    seed: int | None = None,
    max_plate_nesting: int | None = None,
    step_threads: int | None = 1,
    **kwargs,
) -> dict:
    """Riemannian MAP of a Pyro model over its latent sites (eqs. 12-16).

    Args:
        model: Pyro model; latent sites may be real, on ``constraints.sphere``, or on an interval
            or half-line support.
        *args: model arguments.
        num_candidates: prior draws ranked by the log joint (ignored when ``candidates``).
        top_k: candidates refined by gradient ascent.
        num_steps: RiemannianAdam steps.
        lr: learning rate (site units per step for Euclidean sites, ~radians for sphere sites),
            one float or a dict site → float; decayed by a cosine schedule.
        candidates: optional starting candidates, site → ``(n, *shape)`` constrained values.
        return_all: also return all refined candidates sorted best first, under ``"refined"``.
        seed: seed of the prior draws (torch's global generator is forked, never advanced).
        max_plate_nesting: the model's plate dims (guessed when None).
        step_threads: torch threads for the refinement steps (restored afterwards); ``None``
            keeps the caller's. The steps move ``top_k`` points, too few for threads to share
            the work (measured: 2 threads 13 % slower per step than 1 on 2 cores), while the
            prior draws and the ranking of all candidates run with the caller's threads (2
            threads: 1.8x and 1.2x faster there).
        **kwargs: model keyword arguments.

    Returns:
        ``{site: (*shape) value, ..., "log_prob": () log joint}`` of the best candidate; with
        ``return_all``, ``"refined"`` holds ``{site: (top_k, *shape), "log_prob": (top_k,)}``
        sorted by decreasing log joint.
    """
    num_steps = _check_int("num_steps", num_steps, 0)
    top_k = _check_int("top_k", top_k, 1)
    if step_threads is not None:
        step_threads = _check_int("step_threads", step_threads, 1)
    vm = VectorisedModel(model, args, kwargs, max_plate_nesting)
    seed_seq = np.random.SeedSequence(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed_seq.generate_state(1)[0]))
        specs = vm.sites
        if candidates is None:
            num_candidates = _check_int("num_candidates", num_candidates, 1)
            values = vm.sample_prior(num_candidates)
        else:
            values = _check_candidates(candidates, specs)
    if isinstance(lr, Mapping):
        unknown = set(lr) - set(specs)
        if unknown:
            raise ValueError(f"lr given for unknown sites {sorted(unknown)}")
        lrs = {k: float(lr.get(k, 0.01)) for k in specs}
    else:
        lrs = {k: float(lr) for k in specs}
    for k, v in lrs.items():
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"lr for site '{k}' must be positive, got {v}")

    with torch.no_grad():
        lp = _nan_to_neginf(vm.log_joint(values))
    if not bool(torch.isfinite(lp).any()):
        raise ValueError("the log joint is -inf or NaN at every candidate")
    k = min(top_k, lp.shape[0])
    top = torch.topk(lp, k).indices
    start = {name: v[top] for name, v in values.items()}
    best = {name: v.clone() for name, v in start.items()}
    best_lp = lp[top].clone()

    params: dict[str, Tensor] = {}
    bounds = {}
    for name, spec in specs.items():
        if spec.kind == "sphere":
            params[name] = geoopt.ManifoldParameter(start[name].clone(), manifold=geoopt.Sphere())
        else:
            params[name] = torch.nn.Parameter(start[name].clone())
            if spec.kind == "constrained":
                bounds[name] = tuple(
                    None if b is None else torch.as_tensor(b, dtype=start[name].dtype,
                                                           device=start[name].device)
                    for b in _bounds(spec))
    threads = torch.get_num_threads()
    if step_threads is not None:
        torch.set_num_threads(step_threads)
    try:
        return _refine(vm, params, bounds, best, best_lp, lrs, num_steps, return_all)
    finally:
        torch.set_num_threads(threads)


def _refine(vm: VectorisedModel, params: dict[str, Tensor], bounds: dict,
            best: dict[str, Tensor], best_lp: Tensor, lrs: dict[str, float], num_steps: int,
            return_all: bool) -> dict:
    """Steps 3-4 of the procedure: RiemannianAdam from the kept candidates, best visit wins."""
    if num_steps > 0:
        optim = geoopt.optim.RiemannianAdam(
            [{"params": [p], "lr": lrs[name]} for name, p in params.items()])
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=num_steps)
    for step in range(num_steps + 1):
        # The last evaluation only records where the final step landed: no graph needed.
        with torch.set_grad_enabled(step < num_steps):
            cur = vm.log_joint(params)
        cur_d = _nan_to_neginf(cur.detach())
        better = cur_d > best_lp
        if bool(better.any()):
            for name, p in params.items():
                mask = better.reshape((-1,) + (1,) * (p.dim() - 1))
                best[name] = torch.where(mask, p.detach(), best[name])
            best_lp = torch.where(better, cur_d, best_lp)
        if step == num_steps:
            break
        finite = torch.isfinite(cur_d)
        loss = -torch.where(finite, cur, cur.new_zeros(())).sum()
        optim.zero_grad()
        if loss.requires_grad:
            loss.backward()
        for p in params.values():
            if p.grad is not None:
                p.grad = torch.nan_to_num(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
        optim.step()
        sched.step()
        for name, b in bounds.items():
            _project_(params[name], b)

    order = torch.argsort(best_lp, descending=True)
    ranked = {name: v[order].detach() for name, v in best.items()}
    ranked_lp = best_lp[order]
    out = {name: v[0] for name, v in ranked.items()}
    out["log_prob"] = ranked_lp[0]
    if return_all:
        out["refined"] = {**ranked, "log_prob": ranked_lp}
    return out
