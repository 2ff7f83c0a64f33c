"""The oracle row of the clutter-removal table: the ceiling every planner is read against.

For each view the oracle proposes up to ``max_candidates`` grasps from the observed cloud
(:func:`oracle_candidates`), tries them in the simulator from the round's current state (each
trial restores the state: a copy of the world, not the world), and executes the first that
lifted an object. When none did, it executes its first candidate (the heuristic's grasp). It
sees the simulator, so it bounds what a planner of the observed cloud can reach under the same
scenes, views, dynamics and contact rule; it is not a planner a robot could run. Given a
planner (``evaluate --oracle-from packed_6dof:map``), it tries that planner's ranked candidates
first, so it bounds that planner too.

Candidates, in the order they are tried:

1. the top-down heuristic's grasps (:func:`sbi_grasp.heuristic.top_down_candidates`, one per
   cluster, tallest first);
2. top-down grasps at the centre of each cluster's top band, the fingers turned in steps of
   22.5° from the band's narrow axis (0°, 90°, 45°, 135°, ... first), each at three depths below
   the top (0.8, 2 and 3.5 cm), taken from the clusters in turn; 1. and 2. fill at most 60 % of
   the candidates;
3. the rest are random grasps on the cloud, close to the occupancy prior p_0 restricted to what
   the camera saw: a cloud point moved 0.5–3 cm along an approach direction tilted up to 45°
   from top-down, with a uniform turn of the fingers about it (drawn from the planner's
   stream).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE, matrix_to_quat

__all__ = ["OraclePlanner", "oracle_candidates"]

_YAW_STEPS = 8
#: Turns of the fingers (in steps of 22.5°) in the order they are tried: the most distinct first.
_YAW_ORDER = (0, 4, 2, 6, 1, 5, 3, 7)
#: Share of the candidates taken by the heuristic's and the top-down grid's grasps.
_GRID_SHARE = 0.6
_DEPTHS = (0.008, 0.02, 0.035)
_MIN_CLEARANCE = 0.03
_MAX_TILT = np.radians(45.0)


def _hand_matrix(approach: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` hand frames: z = ``approach (N, 3)``, y turned by ``angle (N,)`` about it."""
    z = approach / np.linalg.norm(approach, axis=-1, keepdims=True)
    ref = np.where(np.abs(z[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    y0 = np.cross(z, ref)
    y0 /= np.linalg.norm(y0, axis=-1, keepdims=True)
    x0 = np.cross(y0, z)
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    y = c * y0 + s * x0
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def _top_down(centre: np.ndarray, z: float, finger_dir: np.ndarray) -> np.ndarray:
    """One top-down grasp with its fingers along the horizontal ``finger_dir (2,)``."""
    y = np.array([finger_dir[0], finger_dir[1], 0.0])
    y /= np.linalg.norm(y)
    R = np.stack([np.cross(y, [0.0, 0.0, -1.0]), y, [0.0, 0.0, -1.0]], axis=-1)
    x = np.clip([centre[0], centre[1], z], 0.0, WORKSPACE_SIZE)
    return np.concatenate([x, matrix_to_quat(R)])


def oracle_candidates(points: np.ndarray, rng: np.random.Generator,
                      max_candidates: int = 50) -> np.ndarray:
    """Up to ``max_candidates`` grasps ``(K, 7)`` on the cloud ``points (N, 3)`` (see above)."""
    from sbi_grasp.heuristic import cluster_points, top_down_candidates

    points = np.asarray(points, dtype=float)
    if max_candidates < 1:
        raise ValueError(f"max_candidates must be positive, got {max_candidates}")
    out = list(top_down_candidates(points))[:max_candidates]
    clusters = [c for c in cluster_points(points) if len(c) >= 10]
    clusters.sort(key=lambda c: -c[:, 2].max())
    per_cluster = []
    for cluster in clusters:
        top = cluster[:, 2].max()
        band = cluster[cluster[:, 2] >= top - 0.01]
        centre = band[:, :2].mean(0)
        narrow = (np.linalg.eigh(np.cov((band[:, :2] - centre).T))[1][:, 0]
                  if len(band) >= 3 else np.array([0.0, 1.0]))
        base = np.arctan2(narrow[1], narrow[0])
        grasps = []
        for k in _YAW_ORDER:
            a = base + k * np.pi / _YAW_STEPS
            for depth in _DEPTHS:
                z = max(top - depth, TABLE_HEIGHT + _MIN_CLEARANCE)
                grasps.append(_top_down(centre, z, np.array([np.cos(a), np.sin(a)])))
        per_cluster.append(grasps)
    # round robin over the clusters, duplicates dropped, at most _GRID_SHARE of the budget
    budget = max(len(out), int(_GRID_SHARE * max_candidates))
    seen = {tuple(np.round(g, 4)) for g in out}
    for g in (g for row in zip(*per_cluster, strict=True) for g in row):
        if len(out) >= budget:
            break
        key = tuple(np.round(g, 4))
        if key not in seen:
            seen.add(key)
            out.append(g)
    n_random = max(0, max_candidates - len(out))
    if n_random:
        tilt = np.arccos(rng.uniform(np.cos(_MAX_TILT), 1.0, n_random))
        heading = rng.uniform(0.0, 2 * np.pi, n_random)
        approach = np.stack([np.sin(tilt) * np.cos(heading), np.sin(tilt) * np.sin(heading),
                             -np.cos(tilt)], axis=-1)
        R = _hand_matrix(approach, rng.uniform(0.0, np.pi, n_random))
        anchor = points[rng.integers(len(points), size=n_random)]
        x = anchor + rng.uniform(0.005, 0.03, n_random)[:, None] * approach
        x[:, 2] = np.maximum(x[:, 2], TABLE_HEIGHT + 0.005)
        x = np.clip(x, 0.0, WORKSPACE_SIZE)
        out.extend(np.concatenate([x, matrix_to_quat(R)], axis=-1))
    return np.asarray(out[:max_candidates], dtype=float).reshape(-1, 7)


class OraclePlanner:
    """Tries candidates in a copy of the simulator and returns one that worked first.

    Args:
        max_candidates: most candidates tried per view.
        batch: candidates tried before looking for a success (then twice as many, ...).
        planner: a planner whose ranked candidates are tried first (then
            :func:`oracle_candidates` fill the budget); ``None``: only those.

    Attributes:
        last_info: ``{"tried": n, "found": bool}`` of the last call.
    """

    name = "oracle"

    def __init__(self, max_candidates: int = 50, *, batch: int = 4, planner=None) -> None:
        if not (isinstance(max_candidates, int) and max_candidates >= 1):
            raise ValueError(f"max_candidates must be a positive int, got {max_candidates!r}")
        self.max_candidates = max_candidates
        self.batch = batch
        self.planner = planner
        first = ("" if planner is None
                 else f", {getattr(planner, 'name', 'the planner')}'s candidates first")
        self.name = f"oracle (best of {max_candidates} in the simulator{first})"
        self.last_info: dict = {}

    def plan_with_trials(self, points: np.ndarray, rng: np.random.Generator,
                         trial: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        own = (np.zeros((0, 7)) if self.planner is None
               else np.asarray(self.planner.plan(points, rng), float).reshape(-1, 7))
        own = own[:self.max_candidates]
        rest = self.max_candidates - len(own)
        candidates = (np.concatenate([own, oracle_candidates(points, rng, rest)])
                      if rest > 0 else own)
        if len(candidates) == 0:
            self.last_info = {"tried": 0, "found": False}
            return candidates
        start, size = 0, self.batch
        while start < len(candidates):
            chunk = candidates[start:start + size]
            worked = np.flatnonzero(trial(chunk))
            if len(worked):
                i = start + int(worked[0])
                self.last_info = {"tried": i + 1, "found": True}
                order = [i, *(j for j in range(len(candidates)) if j != i)]
                return candidates[order]
            start += len(chunk)
            size *= 2
        self.last_info = {"tried": len(candidates), "found": False}
        return candidates

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        raise TypeError("the oracle needs the simulator: the harness calls plan_with_trials")

    def close(self) -> None:
        close = getattr(self.planner, "close", None)
        if close is not None:
            close()
