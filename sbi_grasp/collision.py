r"""Planning-time collision check of grasps against what the camera saw.

A grasp executes in three moves (:mod:`sbi_grasp.sim.gripper`): the open hand at the pregrasp
``d`` = 5 cm behind the grasp pose, a straight approach along its z axis, and the closing. The
approach fails as soon as the hand touches anything; the planner can predict much of that from
its own observation. In the TCP frame the hand is a few boxes (palm and open fingers,
:meth:`~sbi_grasp.sim.gripper.GraspSimulator.link_boxes`), and the approach sweeps each box
along ``-z`` by ``d``: box ``[l, u]`` sweeps ``[l_x, u_x] × [l_y, u_y] × [l_z - d, u_z]``. A
grasp ``h = (x, q)`` is predicted to collide when

* at least ``min_points`` points of the cloud ``P``, mapped into the TCP frame by
  ``p_h = R(q)^T (p - x)``, lie inside a swept box (a couple of points are allowed for depth
  noise), or
* a corner of a swept box lies below the table top (the table is a known plane).

What the camera did not see (the far side of objects) cannot be checked; the check only removes
grasps that would certainly hit something. :class:`CollisionCheckedPlanner` applies it to any
planner: the predicted-free candidates come first, in the planner's order, then the others.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from sbi_grasp.geometry import TABLE_HEIGHT, check_grasps, quat_to_matrix

__all__ = ["hand_boxes", "cloud_collisions", "CollisionCheckedPlanner"]

#: Points of a batch of grasps × cloud handled at once (memory of the TCP-frame transform).
_CHUNK = 2_000_000


@functools.lru_cache(maxsize=4)
def _hand_boxes(urdf: str | None) -> np.ndarray:
    from sbi_grasp.sim.gripper import GraspSimulator, panda_hand
    from sbi_grasp.sim.world import World

    with World() as world:
        return GraspSimulator(world, hand=panda_hand(urdf)).link_boxes()


def hand_boxes(urdf: str | None = None) -> np.ndarray:
    """Boxes ``(K, 2, 3)`` of the open hand in its TCP frame (``None``: the default hand)."""
    return _hand_boxes(None if urdf is None else str(urdf)).copy()


def cloud_collisions(points: Any, grasps: Any, boxes: np.ndarray | None = None, *,
                     pregrasp_distance: float = 0.05, table_height: float = TABLE_HEIGHT,
                     min_points: int = 3) -> np.ndarray:
    """Which grasps' approach would hit the observed cloud or the table (module notes).

    Args:
        points: the cloud ``(M, 3)`` in F_S.
        grasps: ``(N, 7)`` grasps ``(x, q)`` in F_S, unit scalar-last quaternions.
        boxes: the hand's boxes in the TCP frame, ``(K, 2, 3)`` (default: :func:`hand_boxes`).
        pregrasp_distance: length ``d`` of the approach.
        table_height: height of the table top.
        min_points: cloud points inside a swept box that make a collision.

    Returns:
        ``(N,)`` bool, True where a collision is predicted.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise ValueError(f"points must be a finite (M, 3) array, got shape {P.shape}")
    h = np.asarray(grasps, dtype=np.float64)
    check_grasps(h)
    B = hand_boxes() if boxes is None else np.asarray(boxes, dtype=np.float64)
    if B.ndim != 3 or B.shape[1:] != (2, 3) or not (B[:, 1] >= B[:, 0]).all():
        raise ValueError(f"boxes must be (K, 2, 3) with min <= max, got shape {B.shape}")
    if not pregrasp_distance >= 0:
        raise ValueError(f"pregrasp_distance must be non-negative, got {pregrasp_distance}")
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 1:
        raise ValueError(f"min_points must be a positive int, got {min_points!r}")
    lo, hi = B[:, 0].copy(), B[:, 1]
    lo[:, 2] -= pregrasp_distance  # the swept boxes
    q = h[:, 3:] / np.linalg.norm(h[:, 3:], axis=-1, keepdims=True)
    x, R = h[:, :3], quat_to_matrix(q)  # (N, 3), (N, 3, 3): columns = hand axes
    # Table: the lowest corner of any swept box.
    corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    pts = np.where(corners[None].astype(bool), hi[:, None], lo[:, None]).reshape(-1, 3)
    lowest = x[:, 2] + (pts @ R[:, 2, :].T).min(0)
    hits = lowest < table_height
    # Cloud: points inside a swept box, a chunk of grasps at a time.
    step = max(1, _CHUNK // max(1, len(P)))
    for i in range(0, len(h), step):
        local = np.einsum("nji,nmj->nmi", R[i:i + step], P[None] - x[i:i + step, None])
        inside = ((local[:, :, None] >= lo) & (local[:, :, None] <= hi)).all(-1).any(-1)
        hits[i:i + step] |= inside.sum(-1) >= min_points
    return hits


class CollisionCheckedPlanner:
    """Any planner with its candidates reordered: predicted-free first (:func:`cloud_collisions`).

    Args:
        planner: a planner (``plan(points, rng) -> (K, 7)`` ranked best first).
        urdf: the hand whose boxes are checked (``None``: the default hand).
        min_points: as :func:`cloud_collisions`.
    """

    def __init__(self, planner: Any, urdf: str | None = None, *, min_points: int = 3) -> None:
        self.planner = planner
        self.boxes = hand_boxes(urdf)
        self.min_points = min_points
        self.name = f"{getattr(planner, 'name', type(planner).__name__)} + cloud check"
        self.last: dict = {}

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        grasps = np.asarray(self.planner.plan(points, rng))
        if len(grasps) == 0:
            return grasps
        hits = cloud_collisions(points, grasps, self.boxes, min_points=self.min_points)
        order = np.concatenate([np.flatnonzero(~hits), np.flatnonzero(hits)])
        self.last = {"collides": hits, "first_choice_free": not bool(hits[0])}
        return grasps[order]

    def close(self) -> None:
        close = getattr(self.planner, "close", None)
        if close is not None:
            close()
