"""6-DoF grasps in packed scenes with an approach prior around top-down (a fork of packed_6dof).

The same Bayesian network as ``models/packed_6dof.py`` with one line changed: the orientation
prior puts the approach axis von Mises–Fisher (κ = 12) around straight down, any yaw, instead of
uniform on S³. About 74 % of its approach axes lie within 30° of vertical; side grasps keep a
non-zero prior density. The posterior is relative to this prior.

    z ──► P ──► o ◄── x        h = (x, q) ∈ R³ × S³
    │     │           │
    └─────┴──► S ◄────┘ (and q)

Priors (eq. 4 and section III-A), each one line below, for a user to edit:

* position ``x``: p(x | o=1, P) ∝ p(o=1 | x, P) · U(workspace) — the occupancy network's prior;
* orientation ``q``: approach axis vMF(κ = 12) around straight down, uniform yaw.

To swap a prior, fork this file (copy it to ``models/my_model.py``) and change the line: for
example ``q = pyro.sample("q", priors.top_down_orientation(kappa=8.0))`` concentrates the
orientations around top-down grasps, and ``x = pyro.sample("x", priors.uniform_position())``
drops the occupancy prior. Inference code only needs the sites ``x``, ``q`` and ``S``.

The outcome ``S`` is sampled by the simulator when the model runs generatively, and scored by
the learned ratio ensembles under :func:`models.context.learned_likelihood` for inference.
"""

from __future__ import annotations

import pyro
import torch

from models import priors
from models.context import GraspContext, SimulatedGrasp

__all__ = ["model", "DOF", "to_grasp"]

DOF = 6


def to_grasp(x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Site values → grasps ``h (*, 7)`` in the simulator's convention."""
    return torch.cat([x, q], -1)


def model(context: GraspContext, S: torch.Tensor | None = None) -> torch.Tensor:
    """Grasp model of Fig. 2. ``S=None``: simulate the outcome; ``S=1``: condition on success."""
    x = pyro.sample("x", priors.OccupancyPrior(context.occupancy_logits, context.workspace))
    q = pyro.sample("q", priors.top_down_approach(kappa=12.0))
    h = to_grasp(x, q)
    return pyro.sample("S", SimulatedGrasp(h, context.simulate), obs=S)
