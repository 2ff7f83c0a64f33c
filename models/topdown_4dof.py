"""4-DoF top-down grasps (the paper's section V-A): position x ∈ R³ and a yaw u ∈ S¹.

The hand approaches straight down (its z axis along −z of F_S) and turns about the vertical by
the angle θ of ``u = (cos θ, sin θ)``, which the model samples at the site ``q`` (the site
name shared by all model files). The ratio network of this variant reads only the c_xy
feature plane. Priors, one line each: the occupancy prior on x (eq. 4) and a uniform yaw on S¹.
Fork this file to change them (see ``models/packed_6dof.py``).
"""

from __future__ import annotations

import pyro
import torch

from models import priors
from models.context import GraspContext, SimulatedGrasp
from sbi_grasp.geometry import yaw_to_quat

__all__ = ["model", "DOF", "to_grasp"]

DOF = 4


def to_grasp(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Site values → the 4-DoF ratio input ``(*, 5)``; see :func:`full_grasp` for ``(*, 7)``."""
    return torch.cat([x, u], -1)


def full_grasp(h4: torch.Tensor) -> torch.Tensor:
    """4-DoF grasps ``(*, 5)`` → 6-DoF grasps ``(*, 7)`` for the simulator."""
    return torch.cat([h4[..., :3], yaw_to_quat(h4[..., 3:])], -1)


def model(context: GraspContext, S: torch.Tensor | None = None) -> torch.Tensor:
    """Top-down grasp model. ``S=None``: simulate the outcome; ``S=1``: condition on success."""
    x = pyro.sample("x", priors.OccupancyPrior(context.occupancy_logits, context.workspace))
    # The orientation site keeps the name "q" that inference code reads (x, q, S), but here it
    # holds the yaw vector u = (cos θ, sin θ) ∈ S¹, not a quaternion: shape (*, 2).
    q = pyro.sample("q", priors.uniform_orientation(2))
    h = to_grasp(x, q)
    simulate = None if context.simulate is None else (lambda h4: context.simulate(full_grasp(h4)))
    return pyro.sample("S", SimulatedGrasp(h, simulate), obs=S)
