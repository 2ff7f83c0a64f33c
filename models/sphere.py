r"""Distributions on the unit sphere :math:`S^{d-1} \subset \mathbb{R}^d` (Pyro).

Both densities are normalised with respect to the surface (Hausdorff) measure of the sphere, the
base measure geodesic Monte Carlo samples against (``inference/hmc.py``, paper Sec. III-C).

Uniform distribution. The area of :math:`S^{d-1}` is :math:`|S^{d-1}| = 2\pi^{d/2} / \Gamma(d/2)`,
so :math:`\log p(q) = -\log 2 - \tfrac{d}{2}\log\pi + \log\Gamma(d/2)`; for quaternions
(:math:`d = 4`) :math:`|S^3| = 2\pi^2`, for the 4-DoF yaw (:math:`d = 2`) :math:`|S^1| = 2\pi`.
Samples are normalised standard Gaussians.

von Mises–Fisher distribution with mean direction :math:`\mu \in S^{d-1}` and concentration
:math:`\kappa > 0`:

.. math::
    p(q \mid \mu, \kappa) = C_d(\kappa) \exp(\kappa\, \mu^\top q), \qquad
    C_d(\kappa) = \frac{\kappa^{\nu}}{(2\pi)^{\nu + 1} I_{\nu}(\kappa)}, \quad \nu = d/2 - 1,

with :math:`I_\nu` the modified Bessel function of the first kind. It follows from
:math:`\int_{S^{d-1}} e^{\kappa \mu^\top q}\, dq = |S^{d-2}| \int_{-1}^{1} e^{\kappa t}
(1 - t^2)^{(d-3)/2} dt = (2\pi)^{d/2} \kappa^{-\nu} I_\nu(\kappa)`. Special cases:
:math:`C_2 = 1 / (2\pi I_0(\kappa))` (von Mises on the circle) and
:math:`C_4 = \kappa / ((2\pi)^2 I_1(\kappa))` (quaternions). The mean is
:math:`E[q] = A_d(\kappa)\, \mu` with :math:`A_d(\kappa) = I_{d/2}(\kappa) / I_{d/2-1}(\kappa)`,
so :math:`E[\mu^\top q] = I_2(\kappa) / I_1(\kappa)` on :math:`S^3`.

:math:`\log I_\nu(\kappa)` is computed as ``log(scipy.special.ive(nu, kappa)) + kappa`` (no
overflow) inside an autograd function whose derivative is
:math:`\partial_\kappa \log I_\nu(\kappa) = I_{\nu+1}(\kappa) / I_\nu(\kappa) + \nu / \kappa`.

Sampling uses Wood's (1994) rejection sampler for the component :math:`w = \mu^\top q` (exact for
every :math:`d \ge 2`), a uniform direction in the tangent sphere :math:`S^{d-2}`, and a Householder
reflection taking the north pole :math:`e_d` to :math:`\mu`.

Sampling draws from torch's global generator, as every ``torch.distributions`` object does; seed
it (or use ``torch.random.fork_rng``) for reproducible draws.
"""

from __future__ import annotations

import math

import numpy as np
import pyro.distributions as dist
import scipy.special
import torch
from pyro.distributions import constraints
from torch import Tensor

__all__ = ["UniformSphere", "VonMisesFisher", "log_bessel_iv"]


class _LogBesselIv(torch.autograd.Function):
    """``log I_nu(kappa)`` for a fixed float order ``nu >= 0``, differentiable in ``kappa``."""

    @staticmethod
    def forward(ctx, kappa: Tensor, nu: float) -> Tensor:
        k = kappa.detach().cpu().double().numpy()
        out = np.log(scipy.special.ive(nu, k)) + k
        ctx.nu = nu
        ctx.save_for_backward(kappa)
        return torch.as_tensor(out, dtype=kappa.dtype, device=kappa.device)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (kappa,) = ctx.saved_tensors
        nu = ctx.nu
        k = kappa.detach().cpu().double().numpy()
        ratio = scipy.special.ive(nu + 1, k) / scipy.special.ive(nu, k)
        d = torch.as_tensor(ratio + nu / k, dtype=kappa.dtype, device=kappa.device)
        return grad * d, None


def log_bessel_iv(nu: float, kappa: Tensor) -> Tensor:
    """Logarithm of the modified Bessel function of the first kind, differentiable in ``kappa``.

    Args:
        nu: order, ``nu >= 0``.
        kappa: ``(*)`` positive arguments.

    Returns:
        ``(*)`` tensor ``log I_nu(kappa)``.
    """
    if nu < 0:
        raise ValueError(f"Bessel order must be >= 0, got {nu}")
    return _LogBesselIv.apply(kappa, float(nu))


def _check_dim(dim) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int | np.integer):
        raise TypeError(f"sphere dimension must be an int, got {type(dim).__name__}")
    if dim < 2:
        raise ValueError(f"sphere dimension (ambient) must be >= 2, got {dim}")
    return int(dim)


class UniformSphere(dist.TorchDistribution):
    """Uniform distribution on ``S^{dim-1} ⊂ R^dim`` (surface measure).

    Args:
        dim: ambient dimension (4 for unit quaternions, 2 for a yaw angle as a unit vector).
        batch_shape: optional batch shape.

    Samples have shape ``(*sample_shape, *batch_shape, dim)``.
    """

    arg_constraints: dict = {}
    support = constraints.sphere
    has_rsample = True

    def __init__(self, dim: int, batch_shape: torch.Size | tuple = (), validate_args=None):
        self.dim = _check_dim(dim)
        self._log_area = math.log(2.0) + 0.5 * self.dim * math.log(math.pi) - math.lgamma(
            0.5 * self.dim)
        super().__init__(torch.Size(batch_shape), torch.Size([self.dim]),
                         validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        new = self._get_checked_instance(UniformSphere, _instance)
        new.dim = self.dim
        new._log_area = self._log_area
        super(UniformSphere, new).__init__(torch.Size(batch_shape), self.event_shape,
                                           validate_args=False)
        new._validate_args = self._validate_args
        return new

    def rsample(self, sample_shape: torch.Size | tuple = ()) -> Tensor:
        shape = self._extended_shape(torch.Size(sample_shape))
        g = torch.randn(shape)
        return g / torch.linalg.vector_norm(g, dim=-1, keepdim=True)

    def log_prob(self, value: Tensor) -> Tensor:
        """``value: (*, dim)`` → ``(*)`` the constant ``-log |S^{dim-1}|``."""
        if self._validate_args:
            self._validate_sample(value)
        shape = _broadcast(value.shape[:-1], self.batch_shape)
        return torch.full(shape, -self._log_area, dtype=value.dtype, device=value.device)

    @property
    def mean(self) -> Tensor:
        return torch.zeros(self._extended_shape())

    @property
    def variance(self) -> Tensor:
        return torch.full(self._extended_shape(), 1.0 / self.dim)


class VonMisesFisher(dist.TorchDistribution):
    """von Mises–Fisher distribution on ``S^{d-1}``: density ``C_d(κ) exp(κ μ·q)``.

    Args:
        mu: ``(*batch, d)`` unit mean directions, ``d >= 2``.
        kappa: ``(*batch)`` positive concentrations (broadcast against ``mu``'s batch shape).
    """

    arg_constraints = {"mu": constraints.sphere, "kappa": constraints.positive}
    support = constraints.sphere
    has_rsample = False

    def __init__(self, mu: Tensor, kappa: Tensor | float, validate_args=None):
        if not isinstance(mu, Tensor):
            raise TypeError(f"mu must be a tensor, got {type(mu).__name__}")
        if mu.dim() < 1:
            raise ValueError("mu must have shape (*batch, d) with d >= 2, got a scalar")
        _check_dim(mu.shape[-1])
        kappa = torch.as_tensor(kappa, dtype=mu.dtype, device=mu.device)
        batch_shape = _broadcast(mu.shape[:-1], kappa.shape)
        self.mu = mu.expand(*batch_shape, mu.shape[-1])
        self.kappa = kappa.expand(batch_shape)
        super().__init__(batch_shape, mu.shape[-1:], validate_args=validate_args)

    @property
    def _nu(self) -> float:
        return self.event_shape[0] / 2.0 - 1.0

    def expand(self, batch_shape, _instance=None):
        new = self._get_checked_instance(VonMisesFisher, _instance)
        batch_shape = torch.Size(batch_shape)
        new.mu = self.mu.expand(*batch_shape, self.event_shape[0])
        new.kappa = self.kappa.expand(batch_shape)
        super(VonMisesFisher, new).__init__(batch_shape, self.event_shape, validate_args=False)
        new._validate_args = self._validate_args
        return new

    def log_normalizer(self) -> Tensor:
        """``(*batch)`` ``log C_d(κ) = ν log κ - (ν + 1) log 2π - log I_ν(κ)``."""
        nu = self._nu
        return (nu * torch.log(self.kappa) - (nu + 1) * math.log(2 * math.pi)
                - log_bessel_iv(nu, self.kappa))

    def log_prob(self, value: Tensor) -> Tensor:
        """``value: (*, d)`` → ``(*)`` log density w.r.t. the surface measure."""
        if self._validate_args:
            self._validate_sample(value)
        return self.kappa * (self.mu * value).sum(-1) + self.log_normalizer()

    def mean_resultant_length(self) -> Tensor:
        """``(*batch)`` ``A_d(κ) = I_{d/2}(κ) / I_{d/2-1}(κ) = E[μ·q]``."""
        nu = self._nu
        return torch.exp(log_bessel_iv(nu + 1, self.kappa) - log_bessel_iv(nu, self.kappa))

    @property
    def mean(self) -> Tensor:
        return self.mean_resultant_length()[..., None] * self.mu

    def sample(self, sample_shape: torch.Size | tuple = ()) -> Tensor:
        """Exact draws ``(*sample_shape, *batch, d)`` by Wood's (1994) algorithm."""
        shape = self._extended_shape(torch.Size(sample_shape))
        with torch.no_grad():
            d = shape[-1]
            kappa = self.kappa.expand(shape[:-1])
            w = self._sample_w(kappa, d)
            v = torch.randn(shape[:-1] + (d - 1,), dtype=self.mu.dtype, device=self.mu.device)
            v = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
            x = torch.cat([torch.sqrt((1 - w * w).clamp(min=0))[..., None] * v, w[..., None]], -1)
            return self._rotate_from_pole(x, self.mu.expand(shape))

    @staticmethod
    def _sample_w(kappa: Tensor, d: int) -> Tensor:
        """Wood's rejection sampler for ``w = μ·q``; ``kappa: (*)`` → ``(*)``."""
        m1 = d - 1.0
        # Numerically stable form of b = (-2κ + sqrt(4κ² + (d-1)²)) / (d-1).
        b = m1 / (2 * kappa + torch.sqrt(4 * kappa * kappa + m1 * m1))
        x0 = (1 - b) / (1 + b)
        c = kappa * x0 + m1 * torch.log(1 - x0 * x0)
        beta = torch.distributions.Beta(torch.full_like(kappa, m1 / 2),
                                        torch.full_like(kappa, m1 / 2))
        w = torch.zeros_like(kappa)
        done = torch.zeros(kappa.shape, dtype=torch.bool, device=kappa.device)
        for _ in range(1000):
            z = beta.sample()
            u = torch.rand_like(kappa)
            w_try = (1 - (1 + b) * z) / (1 - (1 - b) * z)
            ok = kappa * w_try + m1 * torch.log(1 - x0 * w_try) - c >= torch.log(u)
            take = ok & ~done
            w = torch.where(take, w_try, w)
            done = done | ok
            if bool(done.all()):
                return w
        raise RuntimeError("von Mises-Fisher rejection sampler did not terminate")

    @staticmethod
    def _rotate_from_pole(x: Tensor, mu: Tensor) -> Tensor:
        """Householder reflection mapping the pole ``e_d`` to ``mu``, applied to ``x: (*, d)``."""
        pole = torch.zeros_like(mu)
        pole[..., -1] = 1.0
        u = pole - mu
        nu2 = (u * u).sum(-1, keepdim=True)
        safe = nu2 > 1e-12
        reflected = x - 2 * u * (u * x).sum(-1, keepdim=True) / torch.where(safe, nu2, 1.0)
        return torch.where(safe, reflected, x)


def _broadcast(*shapes) -> torch.Size:
    # numpy's rule, the same as torch.broadcast_shapes, whose first call imports sympy (~1 s).
    return torch.Size(np.broadcast_shapes(*(tuple(s) for s in shapes)))
