r"""Geodesic Hamiltonian Monte Carlo on :math:`\mathbb{R}^n \times S^{k_1} \times \dots` (Pyro).

Paper Sec. III-C: samples of the posterior :math:`\hat p_t(h \mid S=1, o, P)` over
:math:`h = (x, q) \in \mathbb{R}^3 \times S^3` come from geodesic Monte Carlo (Byrne & Girolami,
2013), with the learned log-ratio entering the model as a ``pyro.factor``.

Target and Hamiltonian. With :math:`z` the Euclidean coordinates (real sites, and sites on an
interval or half-line moved in the unconstrained space of ``biject_to(support)``) and :math:`q`
the points of the sphere sites, the potential is

.. math::
    U(z, q) = -\log p(\text{all sample sites}) - \sum \log|\det J_{T}(z)| ,

the model's joint log density (latent and observed sites, ``pyro.factor`` terms included) w.r.t.
Lebesgue measure on :math:`\mathbb{R}^n` and the surface measure on each sphere, plus the
log-Jacobians of the transforms :math:`T = ` ``biject_to(support)``. The Hamiltonian is
:math:`H = U + \tfrac12 p^\top M^{-1} p + \tfrac12 \sum |v|^2` with a diagonal mass matrix
:math:`M` for :math:`z` and unit mass on the spheres, where the sphere momentum :math:`v` lives in
the tangent space :math:`T_q S = \{v : q^\top v = 0\}`.

Integrator (Byrne & Girolami's geodesic leapfrog, one step of size :math:`\epsilon`):

1. :math:`p \leftarrow p - \tfrac{\epsilon}{2}\nabla_z U`,
   :math:`v \leftarrow v - \tfrac{\epsilon}{2}(I - q q^\top)\nabla_q U` (projected gradient);
2. :math:`z \leftarrow z + \epsilon M^{-1} p`, and on the sphere the exact geodesic flow
   :math:`q(\epsilon) = q\cos(|v|\epsilon) + \tfrac{v}{|v|}\sin(|v|\epsilon)`,
   :math:`v(\epsilon) = -q|v|\sin(|v|\epsilon) + v\cos(|v|\epsilon)`;
3. step 1 again at the new point.

Each piece is volume preserving and time reversible, so the Metropolis test
:math:`\min(1, e^{H_0 - H_1})` makes the chain exact. ``q`` is renormalised and ``v`` re-projected
after each flow (corrections at machine precision).

Vectorised chains. The model runs under an outer ``pyro.plate`` of size ``num_chains`` at the dim
left of the model's own plates, so each site carries a leading chain dimension; the per-chain
potential sums the trace's log-probabilities over all other dimensions, and one autograd call
gives every chain's gradient (the model must not mix chains, e.g. no batch statistics). Each chain
has its own momentum, step size, mass matrix, Metropolis test and statistics: it is an independent
Markov chain that happens to share tensor operations with the others.

Adaptation during warm-up (per chain): dual averaging of the step size towards ``target_accept``
(Hoffman & Gelman 2014, :math:`\gamma=0.05, t_0=10, \kappa=0.75`), and Stan's windowed diagonal
mass matrix (fast buffer 75, slow windows from 25 doubling, terminal buffer 50; for warm-ups
shorter than 150, 15 % fast buffer and a terminal buffer of 10 % but at least 20; no mass
adaptation below 50 warm-up steps or without Euclidean sites); at the end of each slow window
the inverse mass becomes the chain's window variance shrunk towards the variance pooled over
chains,
:math:`\tfrac{n}{n+5}\hat\sigma^2_c + \tfrac{5}{n+5}\hat\sigma^2_{\text{pool}}`, and the step size
search restarts. Every transition multiplies the step size by :math:`U(1 - j, 1 + j)` (``jitter``
:math:`j`) so that the trajectory length varies and narrow Euclidean sites cannot resonate.

A transition whose energy error exceeds 1000 (or becomes non-finite) at any leapfrog step is
divergent: that chain stops integrating, is rejected, and the divergence is recorded.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pyro
import pyro.poutine as poutine
import torch
from pyro.distributions import constraints
from pyro.distributions.torch_distribution import TorchDistributionMixin
from pyro.distributions.transforms import biject_to
from pyro.distributions.util import scale_and_mask
from pyro.infer.mcmc.mcmc_kernel import MCMCKernel
from pyro.poutine.subsample_messenger import _Subsample
from torch import Tensor

__all__ = [
    "GeodesicHMC",
    "VectorisedModel",
    "SiteSpec",
    "chains",
    "geodesic_flow",
    "geodesic_leapfrog",
    "LeapfrogResult",
]

_PLATE = "_vectorised_model_batch"
MAX_ENERGY_ERROR = 1000.0

# Bases of supports whose biject_to is an elementwise bijection onto R (moved in unconstrained
# space); everything else except real and sphere is refused.
_ELEMENTWISE = (
    type(constraints.interval(0.0, 1.0)),
    type(constraints.half_open_interval(0.0, 1.0)),
    type(constraints.greater_than(0.0)),
    type(constraints.greater_than_eq(0.0)),
    type(constraints.less_than(0.0)),
)


@dataclass(frozen=True)
class SiteSpec:
    """A latent site of a vectorised model.

    Attributes:
        name: site name.
        kind: ``"euclidean"`` (real support), ``"sphere"`` (``constraints.sphere``, the sphere
            along the last dimension) or ``"constrained"`` (moved through ``transform``).
        shape: per-item value shape (without the leading batch dimension).
        support: the site's support.
        transform: ``biject_to(support)`` (unconstrained → constrained) for constrained sites.
    """

    name: str
    kind: str
    shape: torch.Size
    support: constraints.Constraint
    transform: torch.distributions.Transform | None = None


def _base_support(support: constraints.Constraint) -> constraints.Constraint:
    while isinstance(support, constraints.independent):
        support = support.base_constraint
    return support


def _classify(name: str, site: dict) -> tuple[str, torch.distributions.Transform | None]:
    fn = site["fn"]
    support = fn.support
    base = _base_support(support)
    if support.is_discrete or site["infer"].get("enumerate") or getattr(
            fn, "has_enumerate_support", False):
        raise ValueError(f"site '{name}' is discrete (support {support}); geodesic HMC moves "
                         f"only continuous sites (real, sphere, interval, half-line)")
    if base is constraints.real:
        return "euclidean", None
    if base is constraints.sphere:
        return "sphere", None
    if isinstance(base, _ELEMENTWISE):
        return "constrained", biject_to(support)
    raise ValueError(f"site '{name}' has support {support}, which geodesic HMC cannot move on; "
                     f"supported: real, sphere, interval and half-line supports")


def _per_item(log_prob: Tensor | float, n: int, ndims: int) -> Tensor:
    """Reduce a log-probability of batch shape ``(n, ...)`` (or broadcastable) to ``(n,)``."""
    lp = torch.as_tensor(log_prob)
    if lp.dim() < ndims:
        lp = lp.reshape((1,) * (ndims - lp.dim()) + lp.shape)
    if lp.dim() == 0:
        return lp.expand(n)
    if lp.shape[0] != n:
        lp = lp.expand((n,) + lp.shape[1:])
    return lp.reshape(n, -1).sum(-1)


class VectorisedModel:
    """A Pyro model evaluated for a batch of ``n`` parameter values at once.

    The model runs under an outer ``pyro.plate`` of size ``n`` at dim ``-(max_plate_nesting+1)``,
    so every site's value has a leading batch dimension.

    Args:
        model: a Pyro model (callable).
        args: positional model arguments.
        kwargs: keyword model arguments.
        max_plate_nesting: number of the model's own plate dims; guessed from one trace if None.
    """

    def __init__(self, model: Callable, args: tuple = (), kwargs: Mapping | None = None,
                 max_plate_nesting: int | None = None):
        if not callable(model):
            raise TypeError(f"model must be callable, got {type(model).__name__}")
        self.model = model
        self.args = tuple(args)
        self.kwargs = dict(kwargs or {})
        if max_plate_nesting is None:
            with poutine.block(), torch.random.fork_rng(devices=[]):
                tr = poutine.trace(model).get_trace(*self.args, **self.kwargs)
            dims = [f.dim for s in tr.nodes.values() if s["type"] == "sample"
                    for f in s["cond_indep_stack"] if f.vectorized]
            max_plate_nesting = -min(dims) if dims else 0
        if max_plate_nesting < 0:
            raise ValueError(f"max_plate_nesting must be >= 0, got {max_plate_nesting}")
        self.max_plate_nesting = int(max_plate_nesting)
        self.batch_ndims = self.max_plate_nesting + 1
        self._sites: dict[str, SiteSpec] | None = None

    def _batched(self, n: int) -> Callable:
        def batched(*args, **kwargs):
            with pyro.plate(_PLATE, n, dim=-self.batch_ndims):
                return self.model(*args, **kwargs)
        return batched

    def trace(self, n: int, values: Mapping[str, Tensor] | None = None) -> poutine.Trace:
        """Trace of the model for ``n`` items, conditioned on constrained ``values: (n, *)``."""
        fn = self._batched(n)
        if values is not None:
            fn = poutine.condition(fn, data=dict(values))
        with poutine.block():
            return poutine.trace(fn).get_trace(*self.args, **self.kwargs)

    @property
    def sites(self) -> dict[str, SiteSpec]:
        """Latent sites (name → :class:`SiteSpec`), in model order."""
        if self._sites is None:
            self._sites = self._discover()
        return self._sites

    def _discover(self) -> dict[str, SiteSpec]:
        n = 2
        with torch.random.fork_rng(devices=[]):
            tr = self.trace(n)
        specs: dict[str, SiteSpec] = {}
        for name, site in tr.nodes.items():
            if site["type"] != "sample":
                continue
            fn = site["fn"]
            if isinstance(fn, _Subsample):
                if fn.subsample_size is not None and fn.subsample_size < fn.size:
                    raise ValueError(f"plate '{name}' subsamples; a vectorised model needs "
                                     f"full plates")
                continue
            if site["is_observed"]:
                continue
            kind, transform = _classify(name, site)
            batch_shape = fn.batch_shape if isinstance(fn, TorchDistributionMixin) else None
            value = site["value"]
            event_dim = len(fn.event_shape)
            if (batch_shape is None or len(batch_shape) != self.batch_ndims
                    or batch_shape[0] != n or value.dim() != self.batch_ndims + event_dim):
                raise ValueError(
                    f"site '{name}' has batch shape {tuple(fn.batch_shape)} with "
                    f"max_plate_nesting={self.max_plate_nesting}: every batch dim of a site must "
                    f"be declared by a pyro.plate (or moved to the event with .to_event())")
            if kind == "sphere" and value.shape[-1] < 2:
                raise ValueError(f"sphere site '{name}' needs at least 2 coordinates")
            specs[name] = SiteSpec(name, kind, value.shape[1:], fn.support, transform)
        if not specs:
            raise ValueError("the model has no latent sample sites")
        return specs

    def sample_prior(self, n: int) -> dict[str, Tensor]:
        """``n`` draws of every latent site from the model's own sample statements.

        Draws come from torch's global generator; callers fork and seed it.

        Returns:
            name → ``(n, *shape)`` constrained values.
        """
        tr = self.trace(n)
        out = {}
        for name in self.sites:
            if name not in tr.nodes:
                raise ValueError(f"site '{name}' did not appear in a later run of the model; "
                                 f"the model's structure must be static")
            out[name] = tr.nodes[name]["value"].detach()
        return out

    def log_joint(self, values: Mapping[str, Tensor]) -> Tensor:
        """Log joint density per item: all sample sites (latent, observed, factors).

        Args:
            values: name → ``(n, *shape)`` constrained values of every latent site.

        Returns:
            ``(n,)`` log densities (w.r.t. Lebesgue measure and the spheres' surface measure).
        """
        missing = set(self.sites) - set(values)
        if missing:
            raise ValueError(f"values for latent sites {sorted(missing)} are missing")
        n = next(iter(values.values())).shape[0]
        with pyro.validation_enabled(False):
            tr = self.trace(n, values)
            total = None
            for name, site in tr.nodes.items():
                if site["type"] != "sample" or isinstance(site["fn"], _Subsample):
                    continue
                if not site["is_observed"] and name not in self.sites:
                    raise ValueError(f"site '{name}' appeared that the model did not have at "
                                     f"setup; the model's structure must be static")
                lp = scale_and_mask(site["fn"].log_prob(site["value"]), site["scale"],
                                    site["mask"])
                lp = _per_item(lp, n, self.batch_ndims)
                total = lp if total is None else total + lp
        return total


def geodesic_flow(q: Tensor, v: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Exact geodesic flow on the unit sphere for time ``t``.

    Args:
        q: ``(*, k)`` unit points.
        v: ``(*, k)`` tangent velocities (``q·v = 0``).
        t: times, broadcastable to ``(*, 1)``.

    Returns:
        ``(q(t), v(t))``, each ``(*, k)``; ``q(t)`` renormalised and ``v(t)`` re-projected.
    """
    nv = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    angle = nv * t
    cos, sin = torch.cos(angle), torch.sin(angle)
    moving = nv > 0
    sin_over_nv = torch.where(moving, sin / torch.where(moving, nv, 1.0), t)
    q_t = q * cos + v * sin_over_nv
    v_t = -q * (nv * sin) + v * cos
    q_t = q_t / torch.linalg.vector_norm(q_t, dim=-1, keepdim=True)
    v_t = v_t - (q_t * v_t).sum(-1, keepdim=True) * q_t
    return q_t, v_t


def _project(q: Tensor, g: Tensor) -> Tensor:
    return g - (q * g).sum(-1, keepdim=True) * q


def _bcast(x: Tensor, like: Tensor) -> Tensor:
    return x.reshape(x.shape + (1,) * (like.dim() - x.dim()))


def _kinetic(momentum: Mapping[str, Tensor], inverse_mass: Mapping[str, Tensor],
             n: int) -> Tensor:
    k = None
    for name, p in momentum.items():
        m = inverse_mass.get(name)
        e = p * p if m is None else m * p * p
        e = 0.5 * e.reshape(n, -1).sum(-1)
        k = e if k is None else k + e
    return k


@dataclass
class LeapfrogResult:
    """End state of a geodesic leapfrog trajectory (all per chain).

    Attributes:
        position: name → ``(C, *shape)``.
        momentum: name → ``(C, *shape)``.
        potential: ``(C,)``.
        grad: name → ``(C, *shape)`` Euclidean gradients of the potential.
        diverged: ``(C,)`` bool, energy error above the threshold (or non-finite) at some step;
            such chains are returned at their starting state.
        energy: ``(C,)`` Hamiltonian at the end state.
    """

    position: dict[str, Tensor]
    momentum: dict[str, Tensor]
    potential: Tensor
    grad: dict[str, Tensor]
    diverged: Tensor
    energy: Tensor


def geodesic_leapfrog(
    position: Mapping[str, Tensor],
    momentum: Mapping[str, Tensor],
    potential_fn: Callable[[dict[str, Tensor]], tuple[Tensor, dict[str, Tensor]]],
    step_size: Tensor,
    num_steps: int,
    sphere: set[str] | frozenset[str],
    inverse_mass: Mapping[str, Tensor] | None = None,
    potential: Tensor | None = None,
    grad: Mapping[str, Tensor] | None = None,
    max_energy_error: float = MAX_ENERGY_ERROR,
) -> LeapfrogResult:
    """Integrate Hamilton's equations on ``R^n × spheres`` with the geodesic leapfrog.

    Args:
        position: name → ``(C, *shape)``; sphere sites hold unit vectors along the last dim.
        momentum: name → ``(C, *shape)``; sphere momenta must be tangent.
        potential_fn: position → (``(C,)`` potential, name → ``(C, *shape)`` gradient).
        step_size: ``(C,)`` or scalar step sizes.
        num_steps: number of leapfrog steps.
        sphere: names of the sphere sites.
        inverse_mass: name → ``(C, *shape)`` diagonal inverse mass of Euclidean sites (unit when
            missing).
        potential: ``(C,)`` potential at ``position`` (computed when None).
        grad: its gradient (computed when None).
        max_energy_error: energy increase above which a chain is divergent.

    Returns:
        :class:`LeapfrogResult`.
    """
    inverse_mass = dict(inverse_mass or {})
    z0 = {k: v.detach() for k, v in position.items()}
    p0 = {k: v.detach() for k, v in momentum.items()}
    n = next(iter(z0.values())).shape[0]
    if potential is None or grad is None:
        potential, grad = potential_fn(dict(z0))
    u0, g0 = potential.detach(), {k: v.detach() for k, v in grad.items()}
    h0 = u0 + _kinetic(p0, inverse_mass, n)
    eps = torch.as_tensor(step_size, dtype=h0.dtype, device=h0.device).expand(n)
    z, p, u, g = dict(z0), dict(p0), u0, dict(g0)
    diverged = ~torch.isfinite(h0)
    for _ in range(num_steps):
        p = {k: p[k] - 0.5 * _bcast(eps, p[k]) * (_project(z[k], g[k]) if k in sphere else g[k])
             for k in p}
        for k in z:
            if k in sphere:
                z[k], p[k] = geodesic_flow(z[k], p[k], _bcast(eps, z[k]))
            else:
                m = inverse_mass.get(k)
                z[k] = z[k] + _bcast(eps, z[k]) * (p[k] if m is None else m * p[k])
        u, g = potential_fn(dict(z))
        u, g = u.detach(), {k: v.detach() for k, v in g.items()}
        p = {k: p[k] - 0.5 * _bcast(eps, p[k]) * (_project(z[k], g[k]) if k in sphere else g[k])
             for k in p}
        h = u + _kinetic(p, inverse_mass, n)
        finite_grad = torch.ones_like(diverged)
        for k in g:
            finite_grad = finite_grad & torch.isfinite(g[k]).reshape(n, -1).all(-1)
        bad = ~torch.isfinite(h) | ~finite_grad | (h - h0 > max_energy_error)
        diverged = diverged | bad
        if bool(diverged.any()):
            z = {k: torch.where(_bcast(diverged, z[k]), z0[k], z[k]) for k in z}
            p = {k: torch.where(_bcast(diverged, p[k]), p0[k], p[k]) for k in p}
            g = {k: torch.where(_bcast(diverged, g[k]), g0[k], g[k]) for k in g}
            u = torch.where(diverged, u0, u)
    energy = u + _kinetic(p, inverse_mass, n)
    return LeapfrogResult(z, p, u, g, diverged, energy)


def _stan_windows(warmup: int) -> list[tuple[int, int]]:
    """Slow adaptation windows ``[start, end)`` of Stan's windowed warm-up."""
    init, term, base = 75, 50, 25
    if warmup < 50:
        return []
    if init + term + base > warmup:
        init, term = int(0.15 * warmup), max(int(0.1 * warmup), 20)
        base = warmup - init - term
    windows = []
    start, size = init, base
    end_slow = warmup - term
    while start < end_slow:
        end = start + size
        if end + 2 * size > end_slow:
            end = end_slow
        windows.append((start, end))
        start, size = end, 2 * size
    return windows


class GeodesicHMC(MCMCKernel):
    """Geodesic HMC over many vectorised chains, as a Pyro ``MCMCKernel``.

    Use through ``pyro.infer.MCMC(kernel, num_samples=..., warmup_steps=...)`` with Pyro's
    ``num_chains=1``: the kernel itself runs ``num_chains`` chains in one tensor, so
    ``mcmc.get_samples()[name]`` has shape ``(num_samples, num_chains, *shape)`` (see
    :func:`chains`). Pyro's multi-process chains would copy the kernel's seed: do not use them.

    Args:
        model: Pyro model; latent sites on ``constraints.sphere`` move on the sphere, real sites
            in R^n, interval and half-line sites in the unconstrained space of
            ``biject_to(support)`` (listed in :attr:`transforms`).
        step_size: initial step size (searched and adapted when ``adapt_step_size``).
        num_steps: leapfrog steps per transition.
        num_chains: number of chains run together.
        adapt_step_size: per-chain dual averaging during warm-up.
        target_accept: target mean acceptance probability.
        jitter: each transition's step size is multiplied by ``U(1 - jitter, 1 + jitter)``.
        adapt_mass: per-chain windowed diagonal mass matrix for the Euclidean coordinates.
        max_plate_nesting: the model's plate dims (guessed when None).
        init_params: optional initial site values in constrained space, name → ``(num_chains,
            *shape)`` or ``(*shape)`` (shared); missing sites are drawn from the prior.
        seed: seed of the kernel's random stream (momenta, jitter, Metropolis tests, prior
            draws for initialisation); None draws fresh entropy.
        max_init_tries: prior draws tried per chain for a finite initial potential.
    """

    def __init__(
        self,
        model: Callable,
        step_size: float = 0.1,
        num_steps: int = 10,
        num_chains: int = 4,
        adapt_step_size: bool = True,
        target_accept: float = 0.8,
        jitter: float = 0.2,
        adapt_mass: bool = True,
        max_plate_nesting: int | None = None,
        init_params: Mapping[str, Tensor] | None = None,
        seed: int | None = None,
        max_init_tries: int = 20,
    ):
        if not callable(model):
            raise TypeError(f"model must be callable, got {type(model).__name__}")
        if not (isinstance(step_size, int | float) and math.isfinite(step_size)
                and step_size > 0):
            raise ValueError(f"step_size must be a positive float, got {step_size!r}")
        for label, value in (("num_steps", num_steps), ("num_chains", num_chains),
                             ("max_init_tries", max_init_tries)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{label} must be a positive int, got {value!r}")
        if not 0 < target_accept < 1:
            raise ValueError(f"target_accept must be in (0, 1), got {target_accept}")
        if not 0 <= jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {jitter}")
        self.model = model
        self.step_size = float(step_size)
        self.num_steps = num_steps
        self.num_chains = num_chains
        self.adapt_step_size = bool(adapt_step_size)
        self.target_accept = float(target_accept)
        self.jitter = float(jitter)
        self.adapt_mass = bool(adapt_mass)
        self.max_plate_nesting = max_plate_nesting
        self.max_init_tries = max_init_tries
        self._init_values = dict(init_params) if init_params is not None else None
        self._seed_seq = np.random.SeedSequence(seed)
        self.transforms: dict[str, torch.distributions.Transform] = {}
        self._user_params: dict[str, Tensor] | None = None
        self._initial_params: dict[str, Tensor] | None = None
        self.vectorised: VectorisedModel | None = None

    # ----------------------------------------------------------------- Pyro's kernel contract
    @property
    def initial_params(self) -> dict[str, Tensor]:
        """Initial unconstrained parameters, name → ``(num_chains, *shape)``."""
        if self._initial_params is None:
            raise RuntimeError("call setup() first")
        return self._initial_params

    @initial_params.setter
    def initial_params(self, params: Mapping[str, Tensor]) -> None:
        """Set unconstrained initial parameters (Pyro's convention) ``(num_chains, *shape)``.

        ``pyro.infer.MCMC`` adds a leading dim of size 1; it is removed here.
        """
        self._user_params = dict(params)

    def setup(self, warmup_steps: int, *args, **kwargs) -> None:
        """Trace the model, choose the initial point, find the initial step sizes."""
        if isinstance(warmup_steps, bool) or not isinstance(warmup_steps, int) or warmup_steps < 0:
            raise ValueError(f"warmup_steps must be a non-negative int, got {warmup_steps!r}")
        child = self._seed_seq.spawn(1)[0]
        self._generator = torch.Generator().manual_seed(int(child.generate_state(1)[0]))
        self._prior_seed = int(child.generate_state(2)[1])
        self._warmup_steps = warmup_steps
        vm = VectorisedModel(self.model, args, kwargs, self.max_plate_nesting)
        self.vectorised = vm
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self._prior_seed)
            specs = vm.sites
        self._specs = specs
        self._sphere = frozenset(k for k, s in specs.items() if s.kind == "sphere")
        self.transforms = {k: s.transform.inv for k, s in specs.items() if s.kind == "constrained"}
        z, u, g = self._initial_point()
        self._initial_params = z
        self._cache = (z, u, g)
        ref = next(iter(z.values()))
        self._dtype, self._device = ref.dtype, ref.device
        c = self.num_chains
        self._inverse_mass = {k: torch.ones_like(v) for k, v in z.items()
                              if k not in self._sphere}
        self._step = torch.full((c,), self.step_size, dtype=self._dtype, device=self._device)
        if self.adapt_step_size:
            self._step = self._find_step_size(z, u, g, self._step)
        self._windows = (_stan_windows(warmup_steps) if self.adapt_mass and self._inverse_mass
                         else [])
        self._reset_dual_averaging()
        self._welford_reset()
        self._t = 0
        self._stats: dict[str, list[Tensor]] = {k: [] for k in (
            "accept_prob", "step_size", "diverging", "energy", "potential_energy")}
        self._warmup_accept = []
        self._warmup_divergences = 0

    def sample(self, params: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """One geodesic HMC transition of every chain; returns the new parameters."""
        z0 = {k: params[k].detach() for k in self._specs}
        cz, cu, cg = self._cache
        if all(z0[k] is cz[k] for k in z0):
            u0, g0 = cu, cg
        else:
            u0, g0 = self.potential_and_grad(z0)
        c = self.num_chains
        step = self._step
        if self.jitter > 0:
            r = torch.rand(c, generator=self._generator, dtype=self._dtype).to(self._device)
            step = step * (1 + self.jitter * (2 * r - 1))
        p0 = self._draw_momentum(z0)
        h0 = u0 + _kinetic(p0, self._inverse_mass, c)
        res = geodesic_leapfrog(z0, p0, self.potential_and_grad, step, self.num_steps,
                                self._sphere, self._inverse_mass, u0, g0)
        delta = h0 - res.energy
        log_accept = torch.where(torch.isfinite(delta), delta.clamp(max=0.0),
                                 torch.full_like(delta, -math.inf))
        log_accept = torch.where(res.diverged, torch.full_like(delta, -math.inf), log_accept)
        accept_prob = log_accept.exp()
        uni = torch.rand(c, generator=self._generator, dtype=self._dtype).to(self._device)
        accept = uni < accept_prob
        z = {k: torch.where(_bcast(accept, z0[k]), res.position[k], z0[k]) for k in z0}
        u = torch.where(accept, res.potential, u0)
        g = {k: torch.where(_bcast(accept, g0[k]), res.grad[k], g0[k]) for k in g0}
        energy = torch.where(accept, res.energy, h0)
        self._cache = (z, u, g)
        if self._t < self._warmup_steps:
            self._adapt(z, u, g, accept_prob)
            self._warmup_accept.append(accept_prob)
            self._warmup_divergences += int(res.diverged.sum())
        else:
            s = self._stats
            s["accept_prob"].append(accept_prob)
            s["step_size"].append(step)
            s["diverging"].append(res.diverged)
            s["energy"].append(energy)
            s["potential_energy"].append(u)
        self._t += 1
        return dict(z)

    def logging(self) -> OrderedDict:
        """Progress bar summary: mean step size, recent mean acceptance, divergences."""
        recent = (self._stats["accept_prob"] or self._warmup_accept)[-50:]
        acc = float(torch.stack(recent).mean()) if recent else float("nan")
        div = int(sum(int(d.sum()) for d in self._stats["diverging"]))
        return OrderedDict([("step size", f"{float(self._step.mean()):.2e}"),
                            ("acc. prob", f"{acc:.3f}"), ("div", div)])

    def diagnostics(self) -> dict:
        """Summary after sampling: acceptance rate, step size, divergences.

        ``"divergences"`` lists ``(chain, draw)`` pairs of divergent transitions after warm-up
        (Pyro's ``MCMC.summary`` counts them with ``len``).
        """
        stats = self.sample_stats() if self._stats["accept_prob"] else None
        if stats is None:
            return {"divergences": [], "acceptance rate": float("nan"),
                    "step size": float(self._step.mean()), "divergences per chain": []}
        div = stats["diverging"]
        return {
            "divergences": [tuple(ix) for ix in torch.nonzero(div).tolist()],
            "acceptance rate": float(stats["accept_prob"].mean()),
            "step size": float(self._step.mean()),
            "divergences per chain": div.sum(1).tolist(),
            "warmup divergences": self._warmup_divergences,
        }

    def cleanup(self) -> None:
        self._cache = None

    # ----------------------------------------------------------------------------- public extras
    def sample_stats(self) -> dict[str, Tensor]:
        """Per chain and draw after warm-up: name → ``(num_chains, num_samples)``.

        Keys: ``accept_prob``, ``step_size`` (jittered step used), ``diverging`` (bool),
        ``energy`` (Hamiltonian at the kept state), ``potential_energy``.
        """
        if not self._stats["accept_prob"]:
            raise RuntimeError("no draws after warm-up yet")
        return {k: torch.stack(v, 1) for k, v in self._stats.items()}

    def potential_and_grad(self, z: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Potential energy and its Euclidean gradient at unconstrained parameters.

        Args:
            z: name → ``(num_chains, *shape)`` unconstrained values (sphere sites: unit vectors).

        Returns:
            ``(C,)`` potential ``U = -log joint - log|det J|`` and name → ``(C, *shape)``
            gradients.
        """
        zr = {k: v.detach().requires_grad_(True) for k, v in z.items()}
        with torch.enable_grad():
            u = self._potential(zr)
            inputs = list(zr.values())
            if u.requires_grad:
                grads = torch.autograd.grad(u.sum(), inputs, allow_unused=True)
            else:
                grads = [None] * len(inputs)
        g = {k: (torch.zeros_like(v) if gr is None else gr)
             for (k, v), gr in zip(zr.items(), grads, strict=True)}
        return u.detach(), g

    def constrain(self, z: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Unconstrained parameters → site values."""
        return {k: (self._specs[k].transform(v) if self._specs[k].kind == "constrained" else v)
                for k, v in z.items()}

    # ---------------------------------------------------------------------------------- helpers
    def _potential(self, z: Mapping[str, Tensor]) -> Tensor:
        c = next(iter(z.values())).shape[0]
        values, logdet = {}, None
        for k, spec in self._specs.items():
            if spec.kind == "constrained":
                x = spec.transform(z[k])
                ld = _per_item(spec.transform.log_abs_det_jacobian(z[k], x), c,
                               self.vectorised.batch_ndims)
                logdet = ld if logdet is None else logdet + ld
                values[k] = x
            else:
                values[k] = z[k]
        lj = self.vectorised.log_joint(values)
        return -(lj if logdet is None else lj + logdet)

    def _unconstrain(self, values: Mapping[str, Tensor]) -> dict[str, Tensor]:
        return {k: (self._specs[k].transform.inv(v) if self._specs[k].kind == "constrained"
                    else v) for k, v in values.items()}

    def _prior_draw(self, attempt: int) -> dict[str, Tensor]:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self._prior_seed + 7919 * (attempt + 1))
            return self.vectorised.sample_prior(self.num_chains)

    def _check_values(self, values: Mapping[str, Tensor], origin: str) -> dict[str, Tensor]:
        c = self.num_chains
        out = {}
        for k, v in values.items():
            if k not in self._specs:
                raise ValueError(f"{origin}: '{k}' is not a latent site of the model "
                                 f"(latent sites: {sorted(self._specs)})")
            if not isinstance(v, Tensor):
                raise TypeError(f"{origin}['{k}'] must be a tensor, got {type(v).__name__}")
            shape = self._specs[k].shape
            if v.shape == (1, c) + shape:
                v = v[0]
            if v.shape == shape:
                v = v.expand((c,) + shape)
            if v.shape != (c,) + shape:
                raise ValueError(f"{origin}['{k}'] has shape {tuple(v.shape)}; expected "
                                 f"{(c,) + tuple(shape)} or {tuple(shape)}")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{origin}['{k}'] contains NaN or infinite values")
            out[k] = v.detach().clone()
        return out

    def _initial_point(self) -> tuple[dict[str, Tensor], Tensor, dict[str, Tensor]]:
        values = self._prior_draw(0)
        user = None
        if self._user_params is not None:
            user = self._check_values(self._user_params, "initial_params")
            values.update(self.constrain(user))
        elif self._init_values is not None:
            user = self._check_values(self._init_values, "init_params")
            for k, v in user.items():
                spec = self._specs[k]
                if spec.kind == "sphere":
                    norm = torch.linalg.vector_norm(v, dim=-1)
                    if bool(((norm - 1).abs() > 1e-4).any()):
                        raise ValueError(f"init_params['{k}'] must hold unit vectors on the "
                                         f"sphere (norms range {float(norm.min()):.4g} to "
                                         f"{float(norm.max()):.4g})")
                    user[k] = v / norm[..., None]
                elif spec.kind == "constrained" and not bool(spec.support.check(v).all()):
                    raise ValueError(f"init_params['{k}'] lies outside its support "
                                     f"{spec.support}")
            values.update(user)
        z = self._unconstrain(values)
        u, g = self.potential_and_grad(z)
        for attempt in range(1, self.max_init_tries + 1):
            ok = torch.isfinite(u)
            for v in g.values():
                ok = ok & torch.isfinite(v).reshape(self.num_chains, -1).all(-1)
            if bool(ok.all()):
                return z, u, g
            bad = torch.nonzero(~ok).flatten().tolist()
            if user is not None:
                raise ValueError(f"the potential energy (or its gradient) is not finite at the "
                                 f"given initial parameters for chains {bad[:10]}")
            fresh = self._unconstrain(self._prior_draw(attempt))
            z = {k: torch.where(_bcast(ok, v), v, fresh[k]) for k, v in z.items()}
            u, g = self.potential_and_grad(z)
        raise ValueError(
            f"the potential energy (or its gradient) is not finite at the initial point for "
            f"chains {bad[:10]} after {self.max_init_tries} draws from the prior; the model's "
            f"log density is -inf or NaN where its prior puts mass (pass init_params)")

    def _draw_momentum(self, z: Mapping[str, Tensor]) -> dict[str, Tensor]:
        p = {}
        for k, v in z.items():
            xi = torch.randn(v.shape, generator=self._generator, dtype=v.dtype).to(v.device)
            if k in self._sphere:
                p[k] = _project(v, xi)
            else:
                p[k] = xi / self._inverse_mass[k].sqrt()
        return p

    def _find_step_size(self, z, u, g, step: Tensor) -> Tensor:
        """Per chain, double or halve the step until one step's acceptance crosses 1/2."""
        c = self.num_chains
        direction = None
        done = torch.zeros(c, dtype=torch.bool, device=step.device)
        for _ in range(40):
            p = self._draw_momentum(z)
            h0 = u + _kinetic(p, self._inverse_mass, c)
            res = geodesic_leapfrog(z, p, self.potential_and_grad, step, 1, self._sphere,
                                    self._inverse_mass, u, g)
            delta = h0 - res.energy
            delta = torch.where(torch.isnan(delta), torch.full_like(delta, -math.inf), delta)
            delta = torch.where(res.diverged, torch.full_like(delta, -math.inf), delta)
            d = torch.where(delta > math.log(0.5), 1.0, -1.0).to(step.dtype)
            if direction is None:
                direction = d
            done = done | (d != direction)
            new = step * torch.pow(2.0, direction)
            done = done | (new > 1e2) | (new < 1e-8)
            if bool(done.all()):
                break
            step = torch.where(done, step, new)
        return step

    def _reset_dual_averaging(self) -> None:
        self._da_mu = torch.log(10 * self._step)
        self._da_hbar = torch.zeros_like(self._step)
        self._da_logbar = torch.zeros_like(self._step)
        self._da_t = 0

    def _dual_average(self, accept_prob: Tensor) -> None:
        gamma, t0, kappa = 0.05, 10.0, 0.75
        self._da_t += 1
        t = self._da_t
        w = 1.0 / (t + t0)
        self._da_hbar = (1 - w) * self._da_hbar + w * (self.target_accept - accept_prob)
        log_step = self._da_mu - math.sqrt(t) / gamma * self._da_hbar
        eta = t ** (-kappa)
        self._da_logbar = eta * log_step + (1 - eta) * self._da_logbar
        self._step = log_step.clamp(max=math.log(1e2)).exp()

    def _welford_reset(self) -> None:
        self._w_n = 0
        self._w_mean = {k: torch.zeros_like(v) for k, v in self._inverse_mass.items()}
        self._w_m2 = {k: torch.zeros_like(v) for k, v in self._inverse_mass.items()}

    def _adapt(self, z, u, g, accept_prob: Tensor) -> None:
        t = self._t
        if self.adapt_step_size:
            self._dual_average(accept_prob)
        window = next((w for w in self._windows if w[0] <= t < w[1]), None)
        if window is not None:
            self._w_n += 1
            for k in self._w_mean:
                d = z[k] - self._w_mean[k]
                self._w_mean[k] = self._w_mean[k] + d / self._w_n
                self._w_m2[k] = self._w_m2[k] + d * (z[k] - self._w_mean[k])
            if t == window[1] - 1:
                n = self._w_n
                for k in self._w_mean:
                    var = self._w_m2[k] / max(n - 1, 1)
                    pooled = var.mean(0, keepdim=True).expand_as(var)
                    new = (n / (n + 5.0)) * var + (5.0 / (n + 5.0)) * pooled
                    floor = torch.finfo(new.dtype).tiny ** 0.5
                    self._inverse_mass[k] = new.clamp(min=floor)
                self._welford_reset()
                if self.adapt_step_size:
                    self._step = self._find_step_size(z, u, g, self._step)
                    self._reset_dual_averaging()
        if t == self._warmup_steps - 1 and self.adapt_step_size:
            self._step = self._da_logbar.exp()


def chains(mcmc_or_samples) -> dict[str, Tensor]:
    """Regroup :class:`GeodesicHMC` draws by chain.

    Args:
        mcmc_or_samples: a ``pyro.infer.MCMC`` that ran a :class:`GeodesicHMC`, or the dict of
            its ``get_samples()``: name → ``(num_samples, num_chains, *shape)``.

    Returns:
        name → ``(num_chains, num_samples, *shape)`` (Pyro-level chains, if any, are stacked
        before the kernel's chains).
    """
    if isinstance(mcmc_or_samples, pyro.infer.MCMC):
        grouped = mcmc_or_samples.get_samples(group_by_chain=True)
        out = {}
        for k, v in grouped.items():
            if v.dim() < 3:
                raise ValueError(f"site '{k}' has no kernel chain dimension (shape "
                                 f"{tuple(v.shape)}); was the kernel a GeodesicHMC?")
            v = v.transpose(1, 2)
            out[k] = v.reshape((-1,) + v.shape[2:])
        return out
    if isinstance(mcmc_or_samples, Mapping):
        out = {}
        for k, v in mcmc_or_samples.items():
            if not isinstance(v, Tensor) or v.dim() < 2:
                raise ValueError(f"samples['{k}'] must be a tensor (num_samples, num_chains, "
                                 f"*shape)")
            out[k] = v.transpose(0, 1)
        return out
    raise TypeError(f"expected a pyro.infer.MCMC or a dict of samples, got "
                    f"{type(mcmc_or_samples).__name__}")
