"""Proposals: where the grasps h of a dataset come from.

A proposal is any picklable object with ``sample(points, n, rng) -> (n, 7)`` grasps for a scene
whose observation is ``points`` (the 2048-point cloud in F_S). Round 0 of the paper's
data-generating process (eq. 20) is a prior; later rounds plug in the previous round's posterior
(``inference.snre.RunProposal``). Every proposal returns grasps inside the workspace with unit
quaternions (scalar-last).

"Uniform", for a proposal or a planner's candidates, means one thing throughout the package:
positions uniform over the part of the workspace cube above the table (:func:`uniform_positions`,
``z ≥ table_height``; below it the hand would be inside the table) and orientations uniform (on
S³, or the yaw on S¹ for top-down grasps).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sbi_grasp.geometry import Workspace, random_quat, yaw_to_quat

__all__ = ["Proposal", "UniformProposal", "TopDownProposal", "proposal_from_name",
           "uniform_positions"]


@runtime_checkable
class Proposal(Protocol):
    name: str

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` grasps ``(n, 7)`` for the scene observed as ``points (2048, 3)``."""
        ...


def uniform_positions(n: int, rng: np.random.Generator,
                      workspace: Workspace | None = None) -> np.ndarray:
    """``(n, 3)`` positions uniform over the workspace above the table:
    ``[0, l]² × [table_height, l]``."""
    ws = workspace or Workspace()
    return rng.uniform([0.0, 0.0, ws.table_height], [ws.size] * 3, size=(n, 3))


class UniformProposal:
    """x uniform in the workspace above the table, q uniform on S³ (the paper's "uniform prior")."""

    name = "uniform"

    def __init__(self, workspace: Workspace | None = None) -> None:
        self.workspace = workspace or Workspace()

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        x = uniform_positions(n, rng, self.workspace)  # positions first, then orientations
        return np.concatenate([x, self.orientations(n, rng)], -1)

    def orientations(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``(n, 4)`` scalar-last unit quaternions, uniform on S³."""
        return random_quat(n, rng)


class TopDownProposal(UniformProposal):
    """x uniform in the workspace above the table, top-down approach with a uniform yaw (4-DoF)."""

    name = "topdown"

    def orientations(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``(n, 4)`` top-down hand orientations turned by a yaw uniform on [0, 2π)."""
        th = rng.uniform(0, 2 * np.pi, n)
        return yaw_to_quat(np.stack([np.cos(th), np.sin(th)], -1))


def proposal_from_name(name: str) -> Proposal:
    """The built-in proposals by name: ``uniform`` or ``topdown``."""
    table = {"uniform": UniformProposal, "topdown": TopDownProposal}
    if name not in table:
        raise ValueError(f"unknown proposal {name!r}; choose one of {sorted(table)}")
    return table[name]()
