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

Integrator: the geodesic leapfrog of Byrne & Girolami (:mod:`inference.geodesic`); each
transition ends with a Metropolis test :math:`\min(1, e^{H_0 - H_1})`, so the chain is exact.

Vectorised chains. The model runs (:class:`~inference.vectorised.VectorisedModel`) under an
outer ``pyro.plate`` of size ``num_chains`` at the dim left of the model's own plates, so each
site carries a leading chain dimension; the per-chain potential sums the trace's
log-probabilities over all other dimensions, and one autograd call gives every chain's gradient
(the model must not mix chains, e.g. no batch statistics). Each chain has its own momentum, step
size, mass matrix, Metropolis test and statistics: it is an independent Markov chain that
happens to share tensor operations with the others.

Adaptation during warm-up, per chain (:mod:`inference.warmup`): dual averaging of the step
size towards ``target_accept`` and Stan's windowed diagonal mass matrix. Every transition
multiplies the step size by :math:`U(1 - j, 1 + j)` (``jitter`` :math:`j`) so that the
trajectory length varies and narrow Euclidean sites cannot resonate.

A transition whose energy error exceeds 1000 (or becomes non-finite) at any leapfrog step is
divergent: that chain stops integrating, is rejected, and the divergence is recorded.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Mapping

import numpy as np
import pyro
import torch
from pyro.infer.mcmc.mcmc_kernel import MCMCKernel
from torch import Tensor

from inference.geodesic import (
    MAX_ENERGY_ERROR,
    LeapfrogResult,
    geodesic_flow,
    geodesic_leapfrog,
    kinetic_energy,
    per_chain,
    project_tangent,
)
from inference.vectorised import SiteSpec, VectorisedModel, per_item
from inference.warmup import ChainAdaptation

__all__ = [
    "GeodesicHMC",
    "VectorisedModel",
    "SiteSpec",
    "chains",
    "geodesic_flow",
    "geodesic_leapfrog",
    "LeapfrogResult",
    "MAX_ENERGY_ERROR",
]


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
        self._adaptation = ChainAdaptation(
            warmup_steps, self._step, self._inverse_mass, target_accept=self.target_accept,
            adapt_step_size=self.adapt_step_size, adapt_mass=self.adapt_mass,
            find_step_size=self._find_step_size)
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
        h0 = u0 + kinetic_energy(p0, self._inverse_mass, c)
        res = geodesic_leapfrog(z0, p0, self.potential_and_grad, step, self.num_steps,
                                self._sphere, self._inverse_mass, u0, g0)
        delta = h0 - res.energy
        log_accept = torch.where(torch.isfinite(delta), delta.clamp(max=0.0),
                                 torch.full_like(delta, -math.inf))
        log_accept = torch.where(res.diverged, torch.full_like(delta, -math.inf), log_accept)
        accept_prob = log_accept.exp()
        uni = torch.rand(c, generator=self._generator, dtype=self._dtype).to(self._device)
        accept = uni < accept_prob
        z = {k: torch.where(per_chain(accept, z0[k]), res.position[k], z0[k]) for k in z0}
        u = torch.where(accept, res.potential, u0)
        g = {k: torch.where(per_chain(accept, g0[k]), res.grad[k], g0[k]) for k in g0}
        energy = torch.where(accept, res.energy, h0)
        self._cache = (z, u, g)
        if self._t < self._warmup_steps:
            self._adaptation.update(self._t, z, u, g, accept_prob)
            self._step = self._adaptation.step
            self._inverse_mass = self._adaptation.inverse_mass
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
                ld = per_item(spec.transform.log_abs_det_jacobian(z[k], x), c,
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
            z = {k: torch.where(per_chain(ok, v), v, fresh[k]) for k, v in z.items()}
            u, g = self.potential_and_grad(z)
        raise ValueError(
            f"the potential energy (or its gradient) is not finite at the initial point for "
            f"chains {bad[:10]} after {self.max_init_tries} draws from the prior; the model's "
            f"log density is -inf or NaN where its prior puts mass (pass init_params)")

    def _draw_momentum(self, z: Mapping[str, Tensor],
                       inverse_mass: Mapping[str, Tensor] | None = None) -> dict[str, Tensor]:
        inverse_mass = self._inverse_mass if inverse_mass is None else inverse_mass
        p = {}
        for k, v in z.items():
            xi = torch.randn(v.shape, generator=self._generator, dtype=v.dtype).to(v.device)
            if k in self._sphere:
                p[k] = project_tangent(v, xi)
            else:
                p[k] = xi / inverse_mass[k].sqrt()
        return p

    def _find_step_size(self, z, u, g, step: Tensor,
                        inverse_mass: Mapping[str, Tensor] | None = None) -> Tensor:
        """Per chain, double or halve the step until one step's acceptance crosses 1/2."""
        inverse_mass = self._inverse_mass if inverse_mass is None else inverse_mass
        c = self.num_chains
        direction = None
        done = torch.zeros(c, dtype=torch.bool, device=step.device)
        for _ in range(40):
            p = self._draw_momentum(z, inverse_mass)
            h0 = u + kinetic_energy(p, inverse_mass, c)
            res = geodesic_leapfrog(z, p, self.potential_and_grad, step, 1, self._sphere,
                                    inverse_mass, u, g)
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
