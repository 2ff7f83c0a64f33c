"""Priors over hand configurations, for model files to use and users to swap.

Position priors (x ∈ R³, F_S):

* :class:`OccupancyPrior` — the paper's eq. 4, p(x | o=1, P) ∝ p(o=1 | x, P) U(x): the occupancy
  network's probability that x lies inside an object, times a uniform over the workspace. Its
  ``sample`` is exact rejection sampling (uniform proposals accepted with probability
  σ(logit) ≤ 1), so round-0 samples need no Markov chain. On a nearly empty view whose
  rejection budget runs out, the missing draws are resampled from the proposals by their
  weights σ(logit) and a :class:`PriorSamplingWarning` says how many are approximate.
* :func:`uniform_position` — U(workspace), the uninformed alternative.
* :class:`GridProposal` — not a prior but a proposal close to :class:`OccupancyPrior` with an
  exact density: piecewise constant on a grid of cells, each weighted by the occupancy
  probability at its centre. Drawing from it costs one network pass over the cell centres, not
  a rejection loop; a planner ranks such draws by the exact posterior density.

Orientation priors (q ∈ S³ scalar-last, or u ∈ S¹ for top-down grasps):

* :class:`~models.sphere.UniformSphere` — the paper's uniform prior on S³ (or S¹).
* :func:`top_down_orientation` — a von Mises–Fisher prior on S³ concentrated around the top-down
  hand orientation (it favours one yaw as well).
* :class:`TopDownApproach` — the approach axis (hand z) von Mises–Fisher around straight down on
  S², the rotation about it uniform: p(q) ∝ exp(κ a(q)·(−e_z)). Legitimate priors when the user
  knows grasps come from above (the posterior is always relative to the prior the model states).
"""

from __future__ import annotations

import math
import warnings

import torch
from pyro.distributions import Uniform, constraints
from pyro.distributions.torch_distribution import TorchDistribution

from models.sphere import UniformSphere, VonMisesFisher
from sbi_grasp.geometry import TOP_DOWN, Workspace, matrix_to_quat

__all__ = ["OccupancyPrior", "PriorSamplingWarning", "GridProposal", "uniform_position",
           "uniform_orientation", "top_down_orientation", "TopDownApproach",
           "top_down_approach", "UniformSphere", "VonMisesFisher"]


#: Uniform proposals allowed however few samples are asked for (a scene whose objects fill
#: 1e-5 of the workspace still yields a sample), and the largest batch evaluated at once.
_MIN_PROPOSAL_BUDGET = 4_000_000
_MAX_CHUNK = 1 << 18
#: Proposals per network call: the decoder's activations then stay in cache (BENCHMARKS.md).
_EVAL_CHUNK = 8192
#: Proposals kept for the sampler's fallback: logits within this of the largest seen (a weight
#: below e^-30 of the largest adds nothing to a resampling), and the occupancy probability
#: below which nothing counts as occupied.
_POOL_LOGITS = 30.0
_EMPTY_PROBABILITY = 1e-6


class PriorSamplingWarning(RuntimeWarning):
    """Some occupancy-prior draws are approximate (resampled; the rejection budget ran out)."""


class OccupancyPrior(TorchDistribution):
    """p(x | o=1, P) ∝ σ(f(x, P)) · U(x; workspace), eq. 4.

    ``log_prob`` is ``log σ(f) − log V`` (up to the constant log p(o=1 | P), which does not
    depend on x). The occupancy logits ``f`` come from ``logit_fn``, a callable mapping points
    ``(N, 3)`` to logits ``(N,)`` — for a trained network, ``lambda x: net.logits(planes, x)``
    on an encoded scene.

    Args:
        logit_fn: occupancy logits of query points, ``(N, 3) → (N,)``, differentiable.
        workspace: the uniform base measure's support.
        batch_shape: batch shape of the distribution (for vectorised chains).
        max_proposals: rejection-sampling budget per requested sample (at least 4 million
            proposals in all).
    """

    arg_constraints = {}
    has_rsample = False

    def __init__(self, logit_fn, workspace: Workspace | None = None, batch_shape=torch.Size(),
                 max_proposals: int = 2000, validate_args=None) -> None:
        self.logit_fn = logit_fn
        self.workspace = workspace or Workspace()
        self.max_proposals = max_proposals
        super().__init__(torch.Size(batch_shape), torch.Size([3]), validate_args=validate_args)

    @constraints.dependent_property(is_discrete=False, event_dim=1)
    def support(self):
        return constraints.independent(constraints.interval(0.0, self.workspace.size), 1)

    def expand(self, batch_shape, _instance=None):
        return OccupancyPrior(self.logit_fn, self.workspace, batch_shape, self.max_proposals)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1, 3)
        return self.logit_fn(flat).reshape(x.shape[:-1])

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        inside = self.workspace.contains(x)
        lp = torch.nn.functional.logsigmoid(self.logits(x)) - math.log(self.workspace.volume)
        return torch.where(inside, lp, torch.full_like(lp, -math.inf))

    @torch.no_grad()
    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        shape = torch.Size(sample_shape) + self.batch_shape
        n = max(1, shape.numel())
        size = self.workspace.size
        device = torch.get_default_device()
        accepted = []
        total = 0
        proposals = 0
        chunk = max(256, 32 * n)
        budget = max(self.max_proposals * n, _MIN_PROPOSAL_BUDGET)
        # The proposals within _POOL_LOGITS of the largest logit seen, kept for the fallback.
        pool_x, pool_logits, top = [], [], -math.inf
        while total < n:
            if proposals > budget:
                return self._fallback(accepted, total, n, proposals, pool_x, pool_logits,
                                      shape)
            x = torch.rand(chunk, 3, device=device) * size
            logits = torch.cat([self.logit_fn(x[i:i + _EVAL_CHUNK])
                                for i in range(0, chunk, _EVAL_CHUNK)])
            keep = torch.rand(chunk, device=device) < torch.sigmoid(logits)
            accepted.append(x[keep])
            total += int(keep.sum())
            proposals += chunk
            top = max(top, float(logits.max()))
            near = logits > top - _POOL_LOGITS
            pool_x.append(x[near])
            pool_logits.append(logits[near])
            if sum(len(p) for p in pool_logits) > _MAX_CHUNK:
                px, pl = torch.cat(pool_x), torch.cat(pool_logits)
                near = pl > top - _POOL_LOGITS
                pool_x, pool_logits = [px[near]], [pl[near]]
            # Size the next batch from the acceptance rate so far (20 % spare): one more pass
            # in most cases, without evaluating the network on many unneeded proposals.
            # Nothing accepted yet (a nearly empty scene): grow the batch geometrically.
            if total == 0:
                chunk = min(4 * chunk, _MAX_CHUNK)
            else:
                rate = total / proposals
                chunk = int(min(max(256, 1.2 * (n - total) / rate), _MAX_CHUNK))
        return torch.cat(accepted)[:n].reshape(shape + (3,))

    def _fallback(self, accepted, total, n, proposals, pool_x, pool_logits, shape):
        """The budget is spent: the missing draws are resampled from the proposals seen.

        The uniform proposals weighted by σ(f) are importance samples of this prior, so
        resampling them (with replacement, by those weights) gives approximate draws: the
        accepted draws stay exact, the others are reported with a warning.
        """
        px, pl = torch.cat(pool_x), torch.cat(pool_logits)
        w = torch.sigmoid(pl.double())
        if float(w.max()) < _EMPTY_PROBABILITY:
            raise RuntimeError(
                f"occupancy prior: {total} of {n} samples accepted after {proposals} uniform "
                f"proposals, the largest occupancy probability seen {float(w.max()):.2g}: the "
                "occupancy network sees almost nothing occupied (is the point cloud empty or "
                "the network untrained?)")
        ess = float(w.sum() ** 2 / (w * w).sum())
        idx = torch.multinomial(w, n - total, replacement=True)
        warnings.warn(
            f"occupancy prior: {total} of {n} samples accepted after {proposals} uniform "
            f"proposals (a nearly empty view); the other {n - total} are resampled from the "
            f"proposals by their occupancy probability (effective sample size {ess:.0f}), "
            "approximate draws of the prior", PriorSamplingWarning, stacklevel=3)
        out = torch.cat([*accepted, px[idx]])
        return out[torch.randperm(n, device=out.device)].reshape(shape + (3,))


class GridProposal:
    """A piecewise-constant density on the workspace that follows the occupancy prior.

    The workspace is cut into ``resolution³`` cubic cells; cell c has probability

        w_c = (1 − floor) · σ(f(centre_c)) / Σ_c' σ(f(centre_c')) + floor / resolution³

    and the density is ``w_c / cell volume`` inside it, so :meth:`log_prob` is exact and every
    point of the workspace has positive density (``floor`` of the mass is spread uniformly).
    Draws are exact draws of this density (a cell by its weight, then a uniform point in it).

    Args:
        logit_fn: occupancy logits of points ``(N, 3) → (N,)`` (as for :class:`OccupancyPrior`).
        workspace: the workspace box.
        resolution: cells per axis.
        floor: the fraction of the mass spread uniformly over the workspace, in [0, 1].
    """

    def __init__(self, logit_fn, workspace: Workspace | None = None, resolution: int = 24,
                 floor: float = 0.02) -> None:
        if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 1:
            raise ValueError(f"resolution must be an int >= 1, got {resolution!r}")
        if not 0 <= floor <= 1:
            raise ValueError(f"floor must be in [0, 1], got {floor!r}")
        self.workspace = workspace or Workspace()
        self.resolution, self.floor = resolution, float(floor)
        self.cell = self.workspace.size / resolution
        device = torch.get_default_device()
        centres = (torch.arange(resolution, device=device, dtype=torch.float32) + 0.5) * self.cell
        grid = torch.stack(torch.meshgrid(centres, centres, centres, indexing="ij"), -1)
        grid = grid.reshape(-1, 3)
        with torch.no_grad():
            logits = torch.cat([logit_fn(grid[i:i + _EVAL_CHUNK])
                                for i in range(0, len(grid), _EVAL_CHUNK)])
        occ = torch.sigmoid(logits.float())
        #: The largest occupancy probability at a cell centre.
        self.max_occupancy = float(occ.max())
        total = occ.sum()
        shape = occ / total if float(total) > 0 else torch.full_like(occ, 1.0 / len(occ))
        self.probs = (1 - self.floor) * shape + self.floor / len(occ)
        self._log_density = torch.log(self.probs) - 3 * math.log(self.cell)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` draws ``(n, 3)``."""
        r = self.resolution
        cells = torch.multinomial(self.probs, n, replacement=True, generator=generator)
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], -1)
        u = torch.rand(n, 3, generator=generator, device=self.probs.device)
        return ((ijk + u) * self.cell).clamp(0.0, self.workspace.size * (1 - 1e-7))

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Log density at ``x (*, 3)`` (−inf outside the workspace)."""
        r = self.resolution
        ijk = torch.floor(x / self.cell).long().clamp(0, r - 1)
        lp = self._log_density[(ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]]
        return torch.where(self.workspace.contains(x), lp, torch.full_like(lp, -math.inf))


def uniform_position(workspace: Workspace | None = None) -> TorchDistribution:
    """U(workspace) on x ∈ R³."""
    ws = workspace or Workspace()
    return Uniform(torch.zeros(3), torch.full((3,), ws.size)).to_event(1)


def uniform_orientation(dim: int = 4) -> UniformSphere:
    """Uniform on S³ (``dim=4``, quaternions) or S¹ (``dim=2``, top-down yaw)."""
    return UniformSphere(dim)


def top_down_orientation(kappa: float = 10.0) -> VonMisesFisher:
    """von Mises–Fisher on S³ around the top-down hand orientation, concentration ``kappa``."""
    return VonMisesFisher(torch.tensor(TOP_DOWN), torch.tensor(float(kappa)))


class TopDownApproach(TorchDistribution):
    """Hand orientations q ∈ S³ whose approach axis is von Mises–Fisher around straight down.

    With a(q) the hand's z axis (third column of R(q)) and μ = (0, 0, −1),

        log p(q) = log κ − log sinh κ + κ a·μ − log(2π²)   (w.r.t. area on S³),

    i.e. a ~ vMF(μ, κ) on S² and the rotation about a uniform; invariant to q → −q. Sampled
    exactly (Wood's vMF sampler on S², then a uniform spin).
    """

    arg_constraints = {}
    support = constraints.sphere
    has_rsample = False

    def __init__(self, kappa: float = 12.0, batch_shape=torch.Size(), validate_args=None) -> None:
        if not kappa > 0:
            raise ValueError(f"kappa must be positive, got {kappa}")
        self.kappa = float(kappa)
        super().__init__(torch.Size(batch_shape), torch.Size([4]), validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        return TopDownApproach(self.kappa, batch_shape)

    def log_prob(self, q: torch.Tensor) -> torch.Tensor:
        k = self.kappa
        a_dot_mu = 2 * (q[..., 0] ** 2 + q[..., 1] ** 2) - 1  # a·(−e_z) = −R_zz
        log_sinh = k + math.log1p(-math.exp(-2 * k)) - math.log(2)
        return math.log(k) - log_sinh + k * a_dot_mu - math.log(2 * math.pi**2)

    @torch.no_grad()
    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        shape = torch.Size(sample_shape) + self.batch_shape
        n = max(1, shape.numel())
        a = VonMisesFisher(torch.tensor([0.0, 0.0, -1.0]), torch.tensor(self.kappa)).sample((n,))
        helper = torch.where((a[:, :1].abs() < 0.9), torch.tensor([[1.0, 0.0, 0.0]]),
                             torch.tensor([[0.0, 1.0, 0.0]]))
        e1 = torch.linalg.cross(a, helper)
        e1 = e1 / e1.norm(dim=-1, keepdim=True)
        e2 = torch.linalg.cross(a, e1)
        psi = torch.rand(n, 1) * 2 * math.pi
        y = torch.cos(psi) * e1 + torch.sin(psi) * e2
        x = torch.linalg.cross(y, a)
        R = torch.stack([x, y, a], -1)
        return matrix_to_quat(R).reshape(shape + (4,))


def top_down_approach(kappa: float = 12.0) -> TopDownApproach:
    """Approach axis concentrated around straight down (concentration ``kappa``), any yaw."""
    return TopDownApproach(kappa)
