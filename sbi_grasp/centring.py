r"""Centring grasps along the fingers' width, over the part of the object they close on.

The fingers of a parallel-jaw hand are narrow along the hand's ``x`` axis (the pads are 2.3 cm
wide) and close along its ``y`` axis. A grasp whose pads sit near one end of a long, heavy
object holds it off its centre of mass: lifted, the object turns about the closing axis, held
only by the pads' torsional friction, and slips out. A grasp is centred by moving it along its
``x`` axis to the middle of what lies between its fingers:

* the cloud, mapped into the TCP frame (``p_h = R(q)^T (p - x)``), is cut to the slab the
  closing fingers sweep: ``|p_y| <= gap / 2`` and ``p_z`` within the fingers' length, and to
  ``|p_x| <= window``;
* along ``x`` the slab's points split into runs wherever two neighbours are more than ``split``
  apart; the run that holds the grasp (or the nearest one) is the part the fingers close on;
* the grasp moves by the middle of that run, keeping its orientation.

A grasp with fewer than ``min_points`` points in its slab is left as it is, and so is one whose
run's middle lies more than ``max_shift`` away: in packed scenes such a run is mostly two
objects side by side, and the middle between them is where a finger lands on one of them. The
cloud sees an object from one side, so the run is the seen part of it; on the top faces that
top-down grasps close on, that is most of it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sbi_grasp.geometry import check_grasps, quat_to_matrix

__all__ = ["centre_grasps", "CentredPlanner"]


def _finger_slab(boxes: np.ndarray) -> tuple[float, float, float]:
    """``(half gap, z_low, z_high)`` of the space between the open fingers, TCP frame."""
    fingers = boxes[1:]
    half_gap = float(np.min(np.abs(fingers[:, :, 1]).min(1)))
    return half_gap, float(fingers[:, 0, 2].min()), float(fingers[:, 1, 2].max())


def centre_grasps(points: Any, grasps: Any, boxes: np.ndarray | None = None, *,
                  window: float = 0.08, split: float = 0.01, max_shift: float = 0.02,
                  min_points: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Every grasp moved along its ``x`` axis to the middle of what its fingers close on.

    Args:
        points: the cloud ``(M, 3)`` in F_S.
        grasps: ``(N, 7)`` grasps ``(x, q)``.
        boxes: the hand's boxes in the TCP frame (default: the default hand's), palm first.
        window: half-length along ``x`` of the slab searched.
        split: a gap along ``x`` between neighbouring slab points that separates two runs.
        max_shift: the longest move; a grasp that would move farther stays.
        min_points: slab points below which a grasp is not moved.

    Returns:
        The centred grasps ``(N, 7)`` and each one's signed move along its ``x`` axis ``(N,)``.
    """
    from sbi_grasp.collision import hand_boxes

    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise ValueError(f"points must be a finite (M, 3) array, got shape {P.shape}")
    h = np.asarray(grasps, dtype=np.float64)
    check_grasps(h)
    for name, v in (("window", window), ("split", split), ("max_shift", max_shift)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive distance, got {v}")
    B = hand_boxes() if boxes is None else np.asarray(boxes, dtype=np.float64)
    half_gap, z_lo, z_hi = _finger_slab(B)
    R = quat_to_matrix(h[:, 3:] / np.linalg.norm(h[:, 3:], axis=-1, keepdims=True))
    shift = np.zeros(len(h))
    for i in range(len(h)):
        local = (P - h[i, :3]) @ R[i]
        slab = ((np.abs(local[:, 1]) <= half_gap) & (local[:, 2] >= z_lo)
                & (local[:, 2] <= z_hi) & (np.abs(local[:, 0]) <= window))
        if slab.sum() < min_points:
            continue
        xs = np.sort(local[slab, 0])
        cuts = np.flatnonzero(np.diff(xs) > split) + 1
        runs = np.split(xs, cuts)
        # the run holding x = 0, else the nearest
        gaps = [0.0 if r[0] <= 0.0 <= r[-1] else min(abs(r[0]), abs(r[-1])) for r in runs]
        run = runs[int(np.argmin(gaps))]
        middle = (run[0] + run[-1]) / 2
        shift[i] = middle if abs(middle) <= max_shift else 0.0
    out = h.copy()
    out[:, :3] += shift[:, None] * R[:, :, 0]
    return out, shift


class CentredPlanner:
    """Any planner with its candidates centred (:func:`centre_grasps`), ranking kept.

    Attributes:
        last: of the last plan, ``centre_shift``: the first candidate's move along its ``x``
            axis (m).
    """

    def __init__(self, planner: Any, urdf: str | None = None, **options: Any) -> None:
        from sbi_grasp.collision import hand_boxes

        self.planner = planner
        self.boxes = hand_boxes(urdf)
        self.options = options
        self.name = f"{getattr(planner, 'name', type(planner).__name__)}, centred"
        self.last: dict = {}

    def __getattr__(self, name: str) -> Any:
        # the wrapped planner's occupancy query and the like stay reachable
        if name == "planner":
            raise AttributeError(name)
        return getattr(self.planner, name)

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        grasps = np.asarray(self.planner.plan(points, rng))
        if len(grasps) == 0:
            return grasps
        out, shift = centre_grasps(points, grasps, self.boxes, **self.options)
        self.last = {"centre_shift": float(shift[0])}
        return out

    def close(self) -> None:
        close = getattr(self.planner, "close", None)
        if close is not None:
            close()
