"""What a grasp model is conditioned on, and the two meanings of its grasp-outcome site ``S``.

A model file's ``model(context, S=None)`` reads the observation from a :class:`GraspContext`:
the encoded point cloud (the occupancy network's feature planes) and, for the generative
direction, a simulator of the scene.

* Run generatively (``S=None``), the site ``S`` is sampled by the simulator: the
  :class:`SimulatedGrasp` distribution executes the grasps in pybullet (``sim/gripper.py``).
* For inference, :func:`learned_likelihood` is an effect handler that replaces the intractable
  likelihood of ``S`` by the learned ratio ensembles, log p(S | h, P) → Σ_k log r̂_k(S | h, P)
  (eq. 10; the sum over rounds is SNRE's p_t ∝ p_0 Π_k r̂_k). The evidence p(S | P) is a
  constant of h, so the posterior over h is unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from pyro.distributions import constraints
from pyro.distributions.torch_distribution import TorchDistribution
from pyro.poutine.messenger import Messenger

from sbi_grasp.geometry import Workspace

__all__ = ["GraspContext", "SimulatedGrasp", "LearnedLikelihood", "learned_likelihood"]


@dataclass
class GraspContext:
    """The observation a model is conditioned on.

    Attributes:
        planes: the occupancy network's encoding of the point cloud P (batch 1).
        occupancy: the occupancy network (``logits(planes, x)``), or ``None`` for models whose
            position prior does not use it.
        workspace: the workspace box.
        simulate: for the generative direction, ``h (N, 7) -> S (N,)``: executes grasps on the
            scene (e.g. ``GraspSimulator.execute``); ``None`` when only inference is needed.
        extra: anything else a user's model file wants to read.
    """

    planes: Any = None
    occupancy: Any = None
    workspace: Workspace = field(default_factory=Workspace)
    simulate: Callable[[torch.Tensor], torch.Tensor] | None = None
    extra: dict = field(default_factory=dict)
    _bound: Any = field(default=None, init=False, repr=False, compare=False)

    def occupancy_logits(self, x: torch.Tensor) -> torch.Tensor:
        """Occupancy logits of points ``x: (N, 3)`` → ``(N,)`` on the encoded scene.

        The points come from a position site (the prior's own proposals, or values in its
        support), so they are not checked call by call: this runs in every MAP step and leapfrog.
        The network is bound to the planes once (:class:`~sbi_grasp.nets.convonet.BoundOccupancy`,
        rebuilt when ``planes`` or ``occupancy`` is replaced).
        """
        if self.occupancy is None or self.planes is None:
            raise ValueError("this context has no occupancy network or encoded point cloud")
        bound = self._bound
        if bound is None or bound[0] is not self.occupancy or bound[1] is not self.planes:
            from sbi_grasp.nets.convonet import BoundOccupancy

            bound = self._bound = (self.occupancy, self.planes,
                                   _constants(BoundOccupancy(self.occupancy, self.planes)))
        return bound[2](x)


class SimulatedGrasp(TorchDistribution):
    """The grasp outcome S ~ p(S | h, z): sampled by the simulator, its density intractable.

    Args:
        h: grasps ``(*, 7)`` (or the 4-DoF ``(*, 5)`` with ``to_full`` converting them).
        simulate: ``h (N, 7) -> S (N,)``.
    """

    arg_constraints = {}
    support = constraints.boolean
    has_enumerate_support = False

    def __init__(self, h: torch.Tensor, simulate: Callable | None, validate_args=None) -> None:
        self.h = h
        self.simulate = simulate
        super().__init__(h.shape[:-1], torch.Size(), validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        return SimulatedGrasp(self.h.expand(*batch_shape, self.h.shape[-1]), self.simulate)

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        if self.simulate is None:
            raise ValueError("S cannot be sampled: the context has no simulator "
                             "(GraspContext.simulate is None)")
        if sample_shape != torch.Size():
            raise ValueError("SimulatedGrasp draws one outcome per grasp; use a batch of grasps")
        flat = self.h.detach().reshape(-1, self.h.shape[-1])
        s = torch.as_tensor(self.simulate(flat), dtype=torch.float32)
        return s.reshape(self.batch_shape)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(
            "the likelihood p(S | h, z) of a simulated grasp is intractable: run the model "
            "under models.context.learned_likelihood(ratios) to use the learned ratio instead")


class LearnedLikelihood(TorchDistribution):
    """log p(S | h, P) replaced by Σ_k log r̂_k(S | h, P) (up to the constant evidence)."""

    arg_constraints = {}
    support = constraints.boolean

    def __init__(self, h: torch.Tensor, log_ratio: Callable[[torch.Tensor, torch.Tensor],
                                                            torch.Tensor],
                 validate_args=None) -> None:
        self.h = h
        self.log_ratio = log_ratio
        super().__init__(h.shape[:-1], torch.Size(), validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):
        return LearnedLikelihood(self.h.expand(*batch_shape, self.h.shape[-1]), self.log_ratio)

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        raise NotImplementedError("a learned likelihood is for conditioning on S, not sampling")

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        value = torch.as_tensor(value, dtype=self.h.dtype).expand(self.batch_shape)
        return self.log_ratio(self.h, value)


class learned_likelihood(Messenger):  # noqa: N801 — used like Pyro's lowercase handlers
    """Effect handler: the grasp-outcome site's likelihood becomes a sum of learned log-ratios.

    Args:
        ratios: callables ``(h (*, D), S (*,)) -> log r (*,)`` — one per SNRE round (their
            sum is used), e.g. ``lambda h, s: ensemble(planes, h, s)``.
        site: name of the outcome site.
    """

    def __init__(self, ratios: Sequence[Callable] | Callable, site: str = "S") -> None:
        super().__init__()
        self.ratios = list(ratios) if isinstance(ratios, Sequence) else [ratios]
        self.site = site

    def _log_ratio(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        total = 0.0
        for r in self.ratios:
            total = total + r(h, s)
        return total

    def _pyro_sample(self, msg: dict) -> None:
        if msg["name"] != self.site:
            return
        if not msg["is_observed"]:
            raise ValueError(f"site {self.site!r} must be observed (e.g. S=1) to use a learned "
                             "likelihood")
        h = msg["fn"].h
        msg["fn"] = LearnedLikelihood(h, self._log_ratio).expand(msg["fn"].batch_shape)


def _detached(value):
    if isinstance(value, torch.Tensor):
        return value.detach()
    if isinstance(value, list | tuple):
        return type(value)(_detached(v) for v in value)
    return value


def _constants(bound):
    """A bound network whose arranged weights are plain constants: a weight that needed no
    copy (a transpose already contiguous) is still a view of the caller's parameter, which
    would put the caller's parameters in every graph of a planner's steps."""
    for name, value in vars(bound).items():
        setattr(bound, name, _detached(value))
    return bound
