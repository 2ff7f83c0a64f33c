"""Proposals: where the grasps h of a dataset come from.

A proposal is any picklable object with ``sample(points, n, rng) -> (n, 7)`` grasps for a scene
whose observation is ``points`` (the 2048-point cloud in F_S). Round 0 of the paper's
data-generating process (eq. 20) is a prior; later rounds plug in the previous round's posterior
(``inference.snre.PosteriorProposal``). Every proposal returns grasps inside the workspace with
unit quaternions (scalar-last).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sbi_grasp.geometry import Workspace, random_quat, yaw_to_quat

__all__ = ["Proposal", "UniformProposal", "TopDownProposal", "proposal_from_name"]


@runtime_checkable
class Proposal(Protocol):
    name: str

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` grasps ``(n, 7)`` for the scene observed as ``points (2048, 3)``."""
        ...


class UniformProposal:
    """x uniform in the workspace above the table, q uniform on S³ (the paper's "uniform prior")."""

    name = "uniform"

    def __init__(self, workspace: Workspace | None = None) -> None:
        self.workspace = workspace or Workspace()

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        ws = self.workspace
        x = rng.uniform([0.0, 0.0, ws.table_height], [ws.size] * 3, size=(n, 3))
        return np.concatenate([x, random_quat(n, rng)], -1)


class TopDownProposal:
    """x uniform in the workspace above the table, top-down approach with a uniform yaw (4-DoF)."""

    name = "topdown"

    def __init__(self, workspace: Workspace | None = None) -> None:
        self.workspace = workspace or Workspace()

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        ws = self.workspace
        x = rng.uniform([0.0, 0.0, ws.table_height], [ws.size] * 3, size=(n, 3))
        th = rng.uniform(0, 2 * np.pi, n)
        q = yaw_to_quat(np.stack([np.cos(th), np.sin(th)], -1))
        return np.concatenate([x, q], -1)


def proposal_from_name(name: str) -> Proposal:
    """The built-in proposals by name: ``uniform`` or ``topdown``."""
    table = {"uniform": UniformProposal, "topdown": TopDownProposal}
    if name not in table:
        raise ValueError(f"unknown proposal {name!r}; choose one of {sorted(table)}")
    return table[name]()
