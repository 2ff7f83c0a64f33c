r"""The geodesic leapfrog integrator on :math:`\mathbb{R}^n \times S^{k_1} \times \dots`.

Byrne & Girolami (2013), one step of size :math:`\epsilon`:

1. :math:`p \leftarrow p - \tfrac{\epsilon}{2}\nabla_z U`,
   :math:`v \leftarrow v - \tfrac{\epsilon}{2}(I - q q^\top)\nabla_q U` (projected gradient);
2. :math:`z \leftarrow z + \epsilon M^{-1} p`, and on the sphere the exact geodesic flow
   :math:`q(\epsilon) = q\cos(|v|\epsilon) + \tfrac{v}{|v|}\sin(|v|\epsilon)`,
   :math:`v(\epsilon) = -q|v|\sin(|v|\epsilon) + v\cos(|v|\epsilon)`;
3. step 1 again at the new point.

Each piece is volume preserving and time reversible, so a Metropolis test on the Hamiltonian
makes a chain exact. ``q`` is renormalised and ``v`` re-projected after each flow (corrections at
machine precision). Everything is per chain: position, momentum and step size carry a leading
chain dimension.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["MAX_ENERGY_ERROR", "LeapfrogResult", "geodesic_flow", "geodesic_leapfrog",
           "kinetic_energy", "project_tangent", "per_chain"]

MAX_ENERGY_ERROR = 1000.0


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


def project_tangent(q: Tensor, g: Tensor) -> Tensor:
    """``g`` projected onto the tangent space of the sphere at ``q`` (last dim)."""
    return g - (q * g).sum(-1, keepdim=True) * q


def per_chain(x: Tensor, like: Tensor) -> Tensor:
    """A per-chain ``(C,)`` tensor with trailing unit dims, to broadcast against ``like``."""
    return x.reshape(x.shape + (1,) * (like.dim() - x.dim()))


def half_kick(p: Mapping[str, Tensor], z: Mapping[str, Tensor], g: Mapping[str, Tensor],
              eps: Tensor, sphere) -> dict[str, Tensor]:
    """Momentum after half a step of the force (tangent-projected on the sphere sites)."""
    return {k: p[k] - 0.5 * per_chain(eps, p[k]) * (project_tangent(z[k], g[k]) if k in sphere
                                                      else g[k]) for k in p}


def kinetic_energy(momentum: Mapping[str, Tensor], inverse_mass: Mapping[str, Tensor],
                   n: int) -> Tensor:
    """Per-chain kinetic energy ``½ Σ m⁻¹ p²`` (unit mass where ``inverse_mass`` has no entry)."""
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
    h0 = u0 + kinetic_energy(p0, inverse_mass, n)
    eps = torch.as_tensor(step_size, dtype=h0.dtype, device=h0.device).expand(n)
    z, p, u, g = dict(z0), dict(p0), u0, dict(g0)
    diverged = ~torch.isfinite(h0)
    for _ in range(num_steps):
        p = half_kick(p, z, g, eps, sphere)
        for k in z:
            if k in sphere:
                z[k], p[k] = geodesic_flow(z[k], p[k], per_chain(eps, z[k]))
            else:
                m = inverse_mass.get(k)
                z[k] = z[k] + per_chain(eps, z[k]) * (p[k] if m is None else m * p[k])
        u, g = potential_fn(dict(z))
        u, g = u.detach(), {k: v.detach() for k, v in g.items()}
        p = half_kick(p, z, g, eps, sphere)
        h = u + kinetic_energy(p, inverse_mass, n)
        finite_grad = torch.ones_like(diverged)
        for k in g:
            finite_grad = finite_grad & torch.isfinite(g[k]).reshape(n, -1).all(-1)
        bad = ~torch.isfinite(h) | ~finite_grad | (h - h0 > max_energy_error)
        diverged = diverged | bad
        if bool(diverged.any()):
            z = {k: torch.where(per_chain(diverged, z[k]), z0[k], z[k]) for k in z}
            p = {k: torch.where(per_chain(diverged, p[k]), p0[k], p[k]) for k in p}
            g = {k: torch.where(per_chain(diverged, g[k]), g0[k], g[k]) for k in g}
            u = torch.where(diverged, u0, u)
    energy = u + kinetic_energy(p, inverse_mass, n)
    return LeapfrogResult(z, p, u, g, diverged, energy)


