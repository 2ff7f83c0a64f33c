r"""Riemannian maximum a posteriori estimate of a Pyro model's latent sites (paper Sec. III-D).

The MAP of eq. (12), :math:`\hat h^* = \arg\max_h \hat r(S=1 \mid h, o, P)\, p(h \mid o, P)`, is
found by minimising eq. (13), :math:`f(h) = -\log \hat r - \log p`, whose Euclidean gradient
splits as in eq. (14). Here :math:`-f` is the model's full log joint: every sample site (latent
and observed) plus the ``pyro.factor`` terms (the learned log-ratio).

Procedure (paper Sec. IV: 20 best of 1800 prior draws, 100 steps):

1. ``num_candidates`` candidates are drawn by running the model's sample statements forward
   under a vectorising plate (factors are not sampled, they only weigh), or taken from the caller
   (any proposal: the ranking below uses the exact objective).
2. The log joint of all candidates is evaluated in one batched call; the ``top_k`` best are kept.
3. At most ``num_steps`` Riemannian Adam steps refine them together. On a sphere site the
   Riemannian gradient is the projection of eq. (15), :math:`\operatorname{grad} f(\xi) = (I -
   \xi\xi^\top)\nabla f(\xi)`, and the update follows eq. (16), :math:`h_{k+1} =
   \operatorname{Exp}_{h_k}(-\alpha_k \operatorname{grad} f(h_k))`, with Adam's moment estimates
   (the second moment of a sphere site is the squared norm of its Riemannian gradient), the
   retraction :math:`\xi \mapsto (\xi + u)/\lVert \xi + u \rVert` and the first moment
   transported by projection onto the new tangent space (geoopt's ``RiemannianAdam`` on
   ``geoopt.Sphere``, written out here). Real sites are plain Euclidean Adam parameters; sites on
   an interval or half-line are optimised in their own coordinates and projected back into the
   support after every step (clamped to the bounds moved inwards by :math:`10^{-6}` of the
   interval's width, so that half-open supports such as ``Uniform``'s stay valid). The learning
   rate follows a cosine decay to zero over ``num_steps``. With ``patience``, the steps stop
   early once the best value of all (the MAP's) has not risen by more than ``min_delta`` over
   the last ``patience`` steps.
4. Each candidate keeps the best point it visited (so the result is never worse than its start);
   candidates are returned sorted by log joint.

The inner loop evaluates the log joint through a Pyro trace of the model, or through a
caller's ``log_density`` (the same function written without Pyro's effect handlers, e.g.
:meth:`inference.posterior.GraspPosterior.map`'s), which is checked against the trace at the
kept candidates before it is used.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping

import numpy as np
import torch
from pyro.distributions import constraints
from torch import Tensor

from inference.hmc import SiteSpec, VectorisedModel

__all__ = ["map_estimate", "NonFiniteGradientWarning"]

_MARGIN = 1e-6
_BETAS = (0.9, 0.999)
_EPS = 1e-8


class NonFiniteGradientWarning(RuntimeWarning):
    """Some refinement steps met NaN or infinite gradient entries (they were set to zero)."""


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


class _SiteAdam:
    """Adam on one site's ``(k, *shape)`` points: Euclidean, or Riemannian on the unit sphere.

    The update is geoopt's ``RiemannianAdam`` (default betas and eps) on ``geoopt.Euclidean`` /
    ``geoopt.Sphere``; ``bounds`` clamps the points after each step.
    """

    def __init__(self, point: Tensor, lr: float, sphere: bool, bounds=None) -> None:
        self.point, self.lr, self.sphere, self.bounds = point, lr, sphere, bounds
        self.m = torch.zeros_like(point)
        self.v = torch.zeros_like(point[..., :1] if sphere else point)
        self.t = 0

    @torch.no_grad()
    def step(self, grad: Tensor, lr_scale: float) -> None:
        b1, b2 = _BETAS
        x = self.point
        self.t += 1
        if self.sphere:
            grad = grad - (grad * x).sum(-1, keepdim=True) * x
            self.v.mul_(b2).add_((grad * grad).sum(-1, keepdim=True), alpha=1 - b2)
        else:
            self.v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        self.m.mul_(b1).add_(grad, alpha=1 - b1)
        denom = (self.v / (1 - b2 ** self.t)).sqrt_().add_(_EPS)
        new = x - (self.lr * lr_scale / (1 - b1 ** self.t)) * self.m / denom
        if self.sphere:
            new = new / torch.linalg.vector_norm(new, dim=-1, keepdim=True)
            self.m.sub_((self.m * new).sum(-1, keepdim=True) * new)
        elif self.bounds is not None:
            new = new.clamp(*self.bounds)
        x.copy_(new)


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
    patience: int | None = None,
    min_delta: float = 1e-3,
    log_density: Callable[[dict[str, Tensor]], Tensor] | None = None,
    **kwargs,
) -> dict:
    """Riemannian MAP of a Pyro model over its latent sites (eqs. 12-16).

    Args:
        model: Pyro model; latent sites may be real, on ``constraints.sphere``, or on an interval
            or half-line support.
        *args: model arguments.
        num_candidates: prior draws ranked by the log joint (ignored when ``candidates``).
        top_k: candidates refined by gradient ascent.
        num_steps: most Riemannian Adam steps (the cosine learning-rate decay spans them).
        lr: learning rate (site units per step for Euclidean sites, ~radians for sphere sites),
            one float or a dict site → float; decayed by a cosine schedule.
        candidates: optional starting candidates, site → ``(n, *shape)`` constrained values.
        return_all: also return all refined candidates sorted best first, under ``"refined"``,
            and the number of steps taken, under ``"steps"``.
        seed: seed of the prior draws (torch's global generator is forked, never advanced);
            ``None`` draws fresh ones.
        max_plate_nesting: the model's plate dims (guessed when None).
        step_threads: torch threads for the refinement steps (restored afterwards); ``None``
            keeps the caller's. The steps move ``top_k`` points, too few for threads to share
            the work, while the prior draws and the ranking of all candidates run with the
            caller's threads.
        patience: stop the steps once the best log joint of all candidates has not risen by
            more than ``min_delta`` over this many steps; ``None`` always takes ``num_steps``.
        min_delta: the rise (in nats) that counts as progress for ``patience``.
        log_density: optional ``{site: (n, *shape)} → (n,)`` log joint used by the steps
            instead of a Pyro trace; it must equal the model's log joint (checked at the kept
            candidates: where it disagrees, a warning is given and the trace is used).
        **kwargs: model keyword arguments.

    Returns:
        ``{site: (*shape) value, ..., "log_prob": () log joint}`` of the best candidate; with
        ``return_all``, ``"refined"`` holds ``{site: (top_k, *shape), "log_prob": (top_k,)}``
        sorted by decreasing log joint and ``"steps"`` the steps taken.

    Warns:
        NonFiniteGradientWarning: when some gradient entries were NaN or infinite (they are
            set to zero for that step; the count is given).
    """
    num_steps = _check_int("num_steps", num_steps, 0)
    top_k = _check_int("top_k", top_k, 1)
    if step_threads is not None:
        step_threads = _check_int("step_threads", step_threads, 1)
    if patience is not None:
        patience = _check_int("patience", patience, 1)
    if not (isinstance(min_delta, int | float) and math.isfinite(min_delta) and min_delta >= 0):
        raise ValueError(f"min_delta must be a finite number >= 0, got {min_delta!r}")
    if log_density is not None and not callable(log_density):
        raise TypeError(f"log_density must be callable, got {type(log_density).__name__}")
    vm = VectorisedModel(model, args, kwargs, max_plate_nesting)
    specs = vm.sites
    if candidates is None:
        num_candidates = _check_int("num_candidates", num_candidates, 1)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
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
    start = {name: v[top].clone() for name, v in values.items()}
    best_lp = lp[top].clone()
    density = vm.log_joint
    if log_density is not None and num_steps > 0:
        with torch.no_grad():
            fast = _nan_to_neginf(log_density(start))
        same = (fast.shape == best_lp.shape
                and bool(torch.isclose(fast, best_lp, rtol=1e-4, atol=1e-3).all()))
        if same:
            density = log_density
        else:
            warnings.warn("map_estimate: log_density disagrees with the model's log joint at "
                          "the kept candidates; the steps use the model's trace", stacklevel=2)

    optims = {}
    for name, spec in specs.items():
        b = None
        if spec.kind == "constrained":
            b = tuple(None if v is None else torch.as_tensor(v, dtype=start[name].dtype,
                                                             device=start[name].device)
                      for v in _bounds(spec))
            b = None if b == (None, None) else b
        optims[name] = _SiteAdam(start[name].clone(), lrs[name], spec.kind == "sphere", b)
    threads = torch.get_num_threads()
    if step_threads is not None:
        torch.set_num_threads(step_threads)
    try:
        best, best_lp, steps, bad = _refine(density, optims, start, best_lp, num_steps,
                                            patience, min_delta)
    finally:
        torch.set_num_threads(threads)
    if bad:
        warnings.warn(f"map_estimate: {bad[0]} non-finite gradient entries in {bad[1]} of "
                      f"{steps} steps were set to zero", NonFiniteGradientWarning, stacklevel=2)

    order = torch.argsort(best_lp, descending=True)
    ranked = {name: v[order].detach() for name, v in best.items()}
    ranked_lp = best_lp[order]
    out = {name: v[0] for name, v in ranked.items()}
    out["log_prob"] = ranked_lp[0]
    if return_all:
        out["refined"] = {**ranked, "log_prob": ranked_lp}
        out["steps"] = steps
    return out


def _refine(density: Callable, optims: dict[str, _SiteAdam], best: dict[str, Tensor],
            best_lp: Tensor, num_steps: int, patience: int | None, min_delta: float):
    """Steps 3-4 of the procedure: Adam from the kept candidates, best visit wins."""
    history = [best_lp]
    bad_entries = bad_steps = 0
    step = 0
    while step < num_steps:
        points = {name: o.point.requires_grad_(True) for name, o in optims.items()}
        cur = density(points)
        cur_d = _nan_to_neginf(cur.detach())
        if step > 0:
            # This evaluation is where the previous step landed.
            best_lp = _keep_better(best, best_lp, points, cur_d)
            history.append(best_lp)
            if patience is not None and len(history) > patience and not bool(
                    best_lp.max() - history[-1 - patience].max() > min_delta):
                break
        finite = torch.isfinite(cur_d)
        loss = -torch.where(finite, cur, cur.new_zeros(())).sum()
        grads = (torch.autograd.grad(loss, list(points.values()), allow_unused=True)
                 if loss.requires_grad else [None] * len(points))
        for p in points.values():
            p.requires_grad_(False)
        scale = 0.5 * (1 + math.cos(math.pi * step / num_steps))
        nonfinite = 0
        for o, g in zip(optims.values(), grads, strict=True):
            if g is None:
                continue
            ok = torch.isfinite(g)
            if not bool(ok.all()):
                nonfinite += int((~ok).sum())
                g = torch.where(ok, g, torch.zeros_like(g))
            o.step(g, scale)
        if nonfinite:
            bad_entries += nonfinite
            bad_steps += 1
        step += 1
    else:
        if num_steps > 0:
            # The last evaluation only records where the final step landed: no graph needed.
            with torch.no_grad():
                points = {name: o.point for name, o in optims.items()}
                cur_d = _nan_to_neginf(density(points))
            best_lp = _keep_better(best, best_lp, points, cur_d)
    return best, best_lp, step, (bad_entries, bad_steps) if bad_entries else None


def _keep_better(best: dict[str, Tensor], best_lp: Tensor, points: dict[str, Tensor],
                 cur: Tensor) -> Tensor:
    better = cur > best_lp
    if bool(better.any()):
        for name, p in points.items():
            mask = better.reshape((-1,) + (1,) * (p.dim() - 1))
            best[name] = torch.where(mask, p.detach(), best[name])
        return torch.where(better, cur, best_lp)
    return best_lp
