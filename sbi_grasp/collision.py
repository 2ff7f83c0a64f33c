r"""Planning-time collision check of grasps against what the camera saw.

A grasp executes in three moves (:mod:`sbi_grasp.sim.gripper`): the open hand at the pregrasp
``d`` = 5 cm behind the grasp pose, a straight approach along its z axis, and the closing. The
approach fails as soon as the hand touches anything; the planner can predict much of that from
its own observation. In the TCP frame the hand is a few boxes (palm and open fingers,
:meth:`~sbi_grasp.sim.hand.HandSpec.link_boxes`), and the approach sweeps each box
along ``-z`` by ``d``: box ``[l, u]`` sweeps ``[l_x, u_x] × [l_y, u_y] × [l_z - d, u_z]``. A
grasp ``h = (x, q)`` is predicted to collide when

* at least ``min_points`` points of the cloud ``P``, mapped into the TCP frame by
  ``p_h = R(q)^T (p - x)``, lie inside a swept box (a couple of points are allowed for depth
  noise), or
* a corner of a swept box lies below the table top (the table is a known plane).

:func:`cloud_counts` counts those points with the boxes grown by a margin: how much of the cloud
a hand that passes the check still passes close to (the ranking stage of a planner,
:class:`inference.pipeline.RankerScore`, weighs it against its ranker).

What closes on nothing can be predicted the same way: the box between the open fingers'
inner faces (:func:`closing_region`) is what they close on, and a grasp with no cloud point in
it (:func:`closing_counts`) closes, as far as the camera shows, on nothing (the outcome
``empty``). The empty check of a planner (:class:`inference.pipeline.EmptyCheck`) fails such
candidates.

What the camera did not see (the far side of objects, objects behind others) is not in the
cloud. The occupancy network completes the shapes from the cloud (it is what p(o | h, P) reads),
so :func:`occupancy_collisions` tests the swept volume against it too: the swept boxes are
filled with a grid of points (spacing ``spacing``), those inside the workspace cube and above
the table are queried, and a grasp is predicted to collide when at least ``min_points`` of them
have an occupancy probability of ``threshold`` or more. The occupancy query is passed in as a
callable ``(cloud (M, 3), queries (Q, 3)) -> probabilities (Q,)``, so this module does not
depend on the networks; a planner's view of a trained model offers it
(:meth:`inference.pipeline.View.occupancy_probability`).

:func:`back_off_to_free` repairs flagged candidates: each is moved back along its approach axis
(``x - d z_h``, ``d`` in steps of ``backoff_step`` up to ``backoff``) to the nearest pose
predicted free, which keeps its orientation and its line of approach. A MAP refined against a
learned success probability that rises towards the table ends a few millimetres too low on
thin, flat objects, its fingertips in the table; backing off by the median 7.5 mm such a grasp
needs turns it into one the hand can close. A planner's collision stage
(:class:`inference.pipeline.CollisionCheck`) puts the backed-off candidates after the free ones,
the shortest move first (it stays nearest to what the planner chose; on held-out packed scenes
this order lifted GSR by +4.3 [+1.5, +7.3] points over the planner's, BENCHMARKS.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE, check_grasps, quat_to_matrix
from sbi_grasp.sim.hand import PANDA_INNER_GAP

__all__ = ["hand_boxes", "cloud_collisions", "swept_collisions", "cloud_counts",
           "closing_region", "closing_counts", "EMPTY_POINTS", "swept_points",
           "occupancy_collisions", "backed_off", "back_off_to_free", "OccupancyQuery",
           "MAX_TOP_WIDTH", "MAX_CLOSING_TILT", "BACKOFF", "BACKOFF_STEP"]

#: ``(cloud (M, 3), queries (Q, 3)) -> (Q,)`` occupancy probabilities of the scene seen as cloud.
OccupancyQuery = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: Defaults of the occupancy term: probability threshold, inset (m) and occupied points.
OCCUPANCY_THRESHOLD, OCCUPANCY_INSET, OCCUPANCY_POINTS = 0.5, 0.0, 2
#: Points of a batch of grasps × cloud handled at once (memory of the TCP-frame transform).
_CHUNK = 2_000_000
#: Defaults of the back-off of flagged candidates: the longest move and its step (m).
BACKOFF, BACKOFF_STEP = 0.03, 0.0025
#: Cloud points between the open fingers below which a grasp is predicted to close on nothing
#: (the empty check of a planner preset, :class:`inference.pipeline.EmptyCheck`).
EMPTY_POINTS = 1


def hand_boxes(urdf: str | None = None) -> np.ndarray:
    """Boxes ``(K, 2, 3)`` of the open hand's links in its TCP frame (``None``: the default hand).

    :meth:`sbi_grasp.sim.hand.HandSpec.link_boxes`: tight around the shape pybullet collides.
    """
    from sbi_grasp.sim.hand import panda_hand

    return panda_hand(urdf).link_boxes()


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
    cloud, table = swept_collisions(points, grasps, boxes, pregrasp_distance=pregrasp_distance,
                                    table_height=table_height, min_points=min_points)
    return cloud | table


def swept_collisions(points: Any, grasps: Any, boxes: np.ndarray | None = None, *,
                     pregrasp_distance: float = 0.05, table_height: float = TABLE_HEIGHT,
                     min_points: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The two tests of :func:`cloud_collisions` apart: ``(cloud (N,), table (N,))`` bools,
    True where at least ``min_points`` cloud points lie in a swept box, and where a corner of
    a swept box lies below the table top."""
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 1:
        raise ValueError(f"min_points must be a positive int, got {min_points!r}")
    inside, lowest = _swept_counts(points, grasps, boxes, pregrasp_distance, 0.0)
    return inside >= min_points, lowest < table_height


def cloud_counts(points: Any, grasps: Any, boxes: np.ndarray | None = None, *,
                 pregrasp_distance: float = 0.05, margin: float = 0.0) -> np.ndarray:
    """How many cloud points lie in each grasp's swept boxes grown by ``margin`` on every side.

    With ``margin=0`` these are the points :func:`cloud_collisions` counts; a few millimetres
    more count the points the hand passes close to, which the occupancy planes (a voxel is
    7.5 mm wide) do not resolve. Returns ``(N,)`` ints.
    """
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a non-negative distance, got {margin}")
    return _swept_counts(points, grasps, boxes, pregrasp_distance, float(margin))[0]


def _swept_counts(points: Any, grasps: Any, boxes: np.ndarray | None, pregrasp_distance: float,
                  margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Cloud points inside each grasp's swept (and grown) boxes, and the height of the lowest
    corner of any of its swept boxes (not grown)."""
    P, h = _check_cloud_and_grasps(points, grasps)
    B = _check_boxes(boxes)
    if not pregrasp_distance >= 0:
        raise ValueError(f"pregrasp_distance must be non-negative, got {pregrasp_distance}")
    lo, hi = B[:, 0].copy(), B[:, 1]
    lo[:, 2] -= pregrasp_distance  # the swept boxes
    q = h[:, 3:] / np.linalg.norm(h[:, 3:], axis=-1, keepdims=True)
    x, R = h[:, :3], quat_to_matrix(q)  # (N, 3), (N, 3, 3): columns = hand axes
    corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    pts = np.where(corners[None].astype(bool), hi[:, None], lo[:, None]).reshape(-1, 3)
    lowest = x[:, 2] + (pts @ R[:, 2, :].T).min(0)
    lo, hi = lo - margin, hi + margin
    count = np.zeros(len(h), dtype=np.int64)
    for rows, local in _tcp_frame_chunks(P, x, R):
        inside = ((local[:, :, None] >= lo) & (local[:, :, None] <= hi)).all(-1).any(-1)
        count[rows] = inside.sum(-1)
    return count, lowest


def _tcp_frame_chunks(P: np.ndarray, x: np.ndarray, R: np.ndarray):
    """The cloud ``P (M, 3)`` in the TCP frame of each grasp ``(x, R)``, a chunk of grasps at a
    time (memory): yields ``(slice of grasps, (n, M, 3))``."""
    step = max(1, _CHUNK // max(1, len(P)))
    for i in range(0, len(x), step):
        yield slice(i, i + step), np.einsum("nji,nmj->nmi", R[i:i + step],
                                            P[None] - x[i:i + step, None])


def closing_region(boxes: np.ndarray | None = None) -> np.ndarray:
    """The box ``(2, 3)`` between the open fingers' inner faces, TCP frame: what they close on.

    The fingers are the boxes after the palm (:meth:`~sbi_grasp.sim.hand.HandSpec.link_boxes`
    order), on either side of the TCP along the closing axis y; the region spans the inner faces
    along y and the range both fingers share along x and z.
    """
    B = _check_boxes(boxes)
    fingers = B[1:]
    left, right = fingers[fingers[:, 1, 1] <= 0], fingers[fingers[:, 0, 1] >= 0]
    if len(fingers) != 2 or len(left) != 1 or len(right) != 1:
        raise ValueError("the hand's boxes must be the palm and two fingers on either side of "
                         f"the TCP along y, got {len(B)} boxes")
    lo = np.maximum(left[0, 0], right[0, 0])
    hi = np.minimum(left[0, 1], right[0, 1])
    lo[1], hi[1] = left[0, 1, 1], right[0, 0, 1]
    if not (hi > lo).all():
        raise ValueError("the fingers share no range along x or z: no closing region")
    return np.stack([lo, hi])


def closing_counts(points: Any, grasps: Any, boxes: np.ndarray | None = None) -> np.ndarray:
    """How many cloud points lie between each grasp's open fingers (:func:`closing_region`).

    A grasp with none there closes, as far as the camera shows, on nothing (the outcome
    ``empty``). Returns ``(N,)`` ints.
    """
    P, h = _check_cloud_and_grasps(points, grasps)
    lo, hi = closing_region(boxes)
    q = h[:, 3:] / np.linalg.norm(h[:, 3:], axis=-1, keepdims=True)
    x, R = h[:, :3], quat_to_matrix(q)
    count = np.zeros(len(h), dtype=np.int64)
    for rows, local in _tcp_frame_chunks(P, x, R):
        count[rows] = ((local >= lo) & (local <= hi)).all(-1).sum(-1)
    return count


def backed_off(grasps: Any, distances: Any) -> np.ndarray:
    """Every grasp ``(N, 7)`` moved back along its approach axis by each distance ``(D,)``:
    ``(N, D, 7)``, ``x - d R(q) e_z``, the orientation kept."""
    h = np.asarray(grasps, dtype=np.float64)
    check_grasps(h)
    d = np.asarray(distances, dtype=np.float64).reshape(-1)
    z = quat_to_matrix(h[:, 3:] / np.linalg.norm(h[:, 3:], axis=-1, keepdims=True))[:, :, 2]
    out = np.repeat(h[:, None], len(d), axis=1)
    out[..., :3] -= d[None, :, None] * z[:, None]
    return out


def back_off_to_free(points: Any, grasps: Any, boxes: np.ndarray | None = None, *,
                     occupancy: OccupancyQuery | None = None, backoff: float = BACKOFF,
                     backoff_step: float = BACKOFF_STEP, min_points: int = 3,
                     spacing: float = 0.01, occupancy_inset: float = OCCUPANCY_INSET,
                     occupancy_threshold: float = OCCUPANCY_THRESHOLD,
                     occupancy_points: int = OCCUPANCY_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The nearest predicted-free pose of each flagged grasp back along its approach axis.

    Steps of ``backoff_step`` up to ``backoff`` (module notes); steps that leave the workspace
    or that the cheap cloud and table test flags are skipped; among the others the occupancy
    query (when given) finds the nearest free one by bisection: the steps are ordered so that
    the hand is freer and freer along them, so the first step is queried first (usually free),
    then the last (is any free?), then the middle of what is left, a handful of batched
    queries. Returns the moved grasps ``(N, 7)`` and their distances ``(N,)``, ``nan`` where
    no step is free.
    """
    if not (np.isfinite(backoff) and backoff >= 0):
        raise ValueError(f"backoff must be a non-negative distance, got {backoff}")
    if not (np.isfinite(backoff_step) and backoff_step > 0):
        raise ValueError(f"backoff_step must be a positive distance, got {backoff_step}")
    grasps = np.asarray(grasps, dtype=np.float64).reshape(-1, 7)
    d = backoff_step * np.arange(1, int(np.floor(backoff / backoff_step + 1e-9)) + 1)
    cand = backed_off(grasps, d)  # (N, D, 7)
    ok = ((cand[..., :3] >= 0.0) & (cand[..., :3] <= WORKSPACE_SIZE)).all(-1)
    if ok.any():
        ok[ok] = ~cloud_collisions(points, cand[ok], boxes, min_points=min_points)
    positions = [np.flatnonzero(row) for row in ok]
    n = len(positions)
    if occupancy is None:
        first = np.array([pos[0] if len(pos) else -1 for pos in positions], dtype=int)
    else:
        lo, hi = np.full(n, -1), np.full(n, -1)  # last occupied / first free position
        probe = {r: 0 for r in range(n) if len(positions[r])}
        while probe:
            rows = np.fromiter(probe, int)
            cols = np.array([positions[r][probe[r]] for r in rows])
            occupied = occupancy_collisions(
                occupancy, points, cand[rows, cols], boxes, spacing=spacing,
                inset=occupancy_inset, threshold=occupancy_threshold,
                min_points=occupancy_points)
            nxt = {}
            for r, o in zip(rows, occupied, strict=True):
                if o:
                    lo[r] = probe[r]
                else:
                    hi[r] = probe[r]
                if hi[r] < 0 and lo[r] < len(positions[r]) - 1:
                    nxt[r] = len(positions[r]) - 1
                elif hi[r] >= 0 and hi[r] - lo[r] > 1:
                    nxt[r] = (lo[r] + hi[r]) // 2
            probe = nxt
        first = np.array([positions[r][hi[r]] if hi[r] >= 0 else -1 for r in range(n)],
                         dtype=int)
    dist = np.full(n, np.nan)
    out = grasps.copy()
    for r in np.flatnonzero(first >= 0):
        dist[r], out[r] = d[first[r]], cand[r, first[r]]
    return out, dist


def _check_cloud_and_grasps(points: Any, grasps: Any) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise ValueError(f"points must be a finite (M, 3) array, got shape {P.shape}")
    h = np.asarray(grasps, dtype=np.float64)
    check_grasps(h)
    return P, h


def _check_boxes(boxes: np.ndarray | None) -> np.ndarray:
    B = hand_boxes() if boxes is None else np.asarray(boxes, dtype=np.float64)
    if B.ndim != 3 or B.shape[1:] != (2, 3) or not (B[:, 1] >= B[:, 0]).all():
        raise ValueError(f"boxes must be (K, 2, 3) with min <= max, got shape {B.shape}")
    return B


def swept_points(boxes: np.ndarray | None = None, *, pregrasp_distance: float = 0.05,
                 spacing: float = 0.01, inset: float = 0.0) -> np.ndarray:
    """A grid of points ``(Q, 3)`` filling the hand's swept boxes, in the TCP frame.

    Each box ``[l, u]`` swept to ``[l_x, u_x] × [l_y, u_y] × [l_z - d, u_z]`` and shrunk by
    ``inset`` on every side (not below zero width) holds a grid with at most ``spacing`` between
    neighbours along each axis, faces included.
    """
    B = _check_boxes(boxes)
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be positive, got {spacing}")
    if not pregrasp_distance >= 0:
        raise ValueError(f"pregrasp_distance must be non-negative, got {pregrasp_distance}")
    if not (np.isfinite(inset) and inset >= 0):
        raise ValueError(f"inset must be non-negative, got {inset}")
    out = []
    for lo, hi in B:
        lo = lo - [0.0, 0.0, pregrasp_distance]
        mid = (lo + hi) / 2
        lo, hi = np.minimum(lo + inset, mid), np.maximum(hi - inset, mid)
        axes = [np.linspace(a, b, max(2, int(np.ceil((b - a) / spacing)) + 1))
                for a, b in zip(lo, hi, strict=True)]
        out.append(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    return np.concatenate(out)


def occupancy_collisions(occupancy: OccupancyQuery, points: Any, grasps: Any,
                         boxes: np.ndarray | None = None, *, pregrasp_distance: float = 0.05,
                         spacing: float = 0.01, inset: float = OCCUPANCY_INSET,
                         threshold: float = OCCUPANCY_THRESHOLD,
                         min_points: int = OCCUPANCY_POINTS,
                         table_height: float = TABLE_HEIGHT) -> np.ndarray:
    """Which grasps' approach would hit the occupancy network's completed shapes (module notes).

    Args:
        occupancy: ``(cloud, queries (Q, 3)) -> (Q,)`` occupancy probabilities in [0, 1].
        points: the cloud ``(M, 3)`` in F_S the network reads.
        grasps: ``(N, 7)`` grasps ``(x, q)`` in F_S.
        boxes: the hand's boxes in the TCP frame (default: :func:`hand_boxes`).
        pregrasp_distance: length of the approach.
        spacing, inset: grid spacing of the swept points and how far inside the swept boxes
            they stay (:func:`swept_points`; an inset keeps the fuzzy edge of a completed
            shape that the finger pads touch when they straddle an object from counting).
        threshold: occupancy probability from which a point counts as occupied.
        min_points: occupied swept points that make a collision.
        table_height: swept points at or below the table top are left to the table test.

    Returns:
        ``(N,)`` bool, True where a collision is predicted.
    """
    P, h = _check_cloud_and_grasps(points, grasps)
    if not callable(occupancy):
        raise TypeError(f"occupancy must be a callable (cloud, queries) -> probabilities, got "
                        f"{type(occupancy).__name__}")
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 1:
        raise ValueError(f"min_points must be a positive int, got {min_points!r}")
    local = swept_points(boxes, pregrasp_distance=pregrasp_distance, spacing=spacing,
                         inset=inset)
    q = h[:, 3:] / np.linalg.norm(h[:, 3:], axis=-1, keepdims=True)
    R = quat_to_matrix(q)
    world = np.einsum("nij,qj->nqi", R, local) + h[:, None, :3]  # (N, Q, 3)
    keep = ((world >= 0.0) & (world <= WORKSPACE_SIZE)).all(-1) & (world[..., 2] > table_height)
    hits = np.zeros(len(h), dtype=bool)
    if not keep.any():
        return hits
    prob = np.asarray(occupancy(P, world[keep]), dtype=np.float64).reshape(-1)
    if prob.shape != (int(keep.sum()),) or not np.isfinite(prob).all():
        raise ValueError(f"the occupancy query returned {prob.shape} values for "
                         f"{int(keep.sum())} points (or non-finite ones)")
    occupied = np.zeros(keep.shape, dtype=bool)
    occupied[keep] = prob >= threshold
    return occupied.sum(-1) >= min_points


#: The widest top the width check (:class:`inference.pipeline.WidthCheck`) lets the Panda hand
#: close across: its inner gap (0.0777 m) less 2 mm on each side.
MAX_TOP_WIDTH = round(PANDA_INNER_GAP - 2 * 0.002, 6)
#: Closings further than this (degrees) off the horizontal are not width-checked: they close
#: across a lying object's thickness, not a top.
MAX_CLOSING_TILT = 60.0
