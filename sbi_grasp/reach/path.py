r"""Collision-free joint paths: the planner Λ of the paper's eq. 2, τ = Λ(τ₀, IK(h*), P).

Two pieces, both checked against the arm world's obstacles (the table and the *observed* cloud,
:class:`~sbi_grasp.reach.arm.ArmWorld`):

* :func:`plan_path`: home → pregrasp in joint space by RRT-Connect (Kuffner & LaValle, 2000):
  two trees grown from the start and the goal; each iteration draws a configuration uniformly
  within the joint limits, *extends* one tree towards it by at most ``extend`` (Euclidean norm in
  joint space) and *connects* the other tree to the new node by repeated extensions, then the
  trees swap roles. An edge is free when every configuration along it, sampled so that no joint
  moves more than ``resolution`` between two samples, is free. The straight segment is tried
  first. The found path is shortened by random shortcuts (replace the part between two random
  waypoints by the direct edge when it is free). Planning is bounded by a budget of RRT-Connect
  iterations (``max_iterations``), so its result depends on the seed alone, not on how busy the
  machine is; a wall-clock ``timeout`` can be added as a safety net (none by default). Running
  out gives ``PathResult(success=False, reason="timeout")``, never a hang.
* :func:`approach_path`: the straight approach pregrasp → grasp, T_S_TCP(s) = T_S_TCP ·
  Trans(0, 0, −s), s from ``distance`` down to 0 (the simulator's pregrasp is 5 cm back along the
  approach axis), in Cartesian steps of ``step``, with IK per waypoint started from its
  neighbour's solution and every waypoint and edge checked.

Why not a library: OMPL's wheels (``ompl`` 2.0.1) install here, but OMPL draws its random
numbers from a process-wide seed that can only be set once, before any planner exists, which
breaks the project's rule that randomness is an argument (a run must be reproducible from its
seed, in any order); ``pybullet-planning`` drives pybullet's module-global client rather than a
:class:`~sbi_grasp.sim.world.World`. A bounded RRT-Connect on a ``numpy.random.Generator`` is
short and deterministic given its seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sbi_grasp.reach.ik import as_generator, as_tcp_pose, solve_ik

if TYPE_CHECKING:
    from sbi_grasp.reach.arm import ArmWorld

__all__ = ["PathResult", "interpolate", "edge_free", "plan_path", "approach_path"]


@dataclass
class PathResult:
    """Outcome of a path search.

    Attributes:
        success: whether a collision-free path was found.
        path: ``(M, n)`` joint waypoints from start to goal (``None`` on failure); consecutive
            waypoints are joined by straight joint-space segments.
        reason: ``"ok"``, ``"timeout"``, ``"start_in_collision"``, ``"goal_in_collision"``,
            ``"ik_failed"`` or ``"discontinuous"`` (approach), ``"edge_in_collision"``.
        seconds: wall-clock time of the search.
        iterations: RRT-Connect iterations (0 for a direct segment or an approach).
    """

    success: bool
    path: np.ndarray | None
    reason: str
    seconds: float
    iterations: int = 0


def interpolate(path: np.ndarray, resolution: float) -> np.ndarray:
    """Configurations along ``path: (M, n)`` with no joint moving more than ``resolution``.

    Returns ``(K, n)`` including every waypoint.
    """
    path = np.asarray(path, float)
    if path.ndim != 2 or len(path) == 0:
        raise ValueError(f"path must have shape (M, n) with M >= 1, got {path.shape}")
    if not resolution > 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        k = max(1, math.ceil(np.abs(b - a).max() / resolution))
        t = np.arange(1, k + 1)[:, None] / k
        out.append(a + t * (b - a))
    return np.concatenate(out)


def edge_free(arm_world: ArmWorld, a: np.ndarray, b: np.ndarray, resolution: float) -> bool:
    """Whether the straight joint-space segment ``a → b`` (both ``(n,)``) is collision-free.

    The end ``a`` is assumed checked; samples are tested from ``b`` backwards (a collision near
    the new end is the common case).
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    k = max(1, math.ceil(np.abs(b - a).max() / resolution))
    for i in range(k, 0, -1):
        if arm_world.in_collision(a + (i / k) * (b - a)):
            return False
    return True


class _Tree:
    def __init__(self, root: np.ndarray) -> None:
        self.nodes = np.empty((64, len(root)))
        self.nodes[0] = root
        self.parent = [-1]
        self.size = 1

    def add(self, q: np.ndarray, parent: int) -> int:
        if self.size == len(self.nodes):
            self.nodes = np.concatenate([self.nodes, np.empty_like(self.nodes)])
        self.nodes[self.size] = q
        self.parent.append(parent)
        self.size += 1
        return self.size - 1

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(((self.nodes[:self.size] - q) ** 2).sum(-1)))

    def branch(self, i: int) -> list[np.ndarray]:
        out = []
        while i >= 0:
            out.append(self.nodes[i].copy())
            i = self.parent[i]
        return out


def _extend(arm_world: ArmWorld, tree: _Tree, target: np.ndarray, extend: float,
            resolution: float) -> tuple[str, int]:
    """One RRT step of ``tree`` towards ``target`` → ("reached" | "advanced" | "trapped", node)."""
    i = tree.nearest(target)
    near = tree.nodes[i]
    d = target - near
    dist = float(np.linalg.norm(d))
    reached = dist <= extend
    new = target.copy() if reached else near + d * (extend / dist)
    if not edge_free(arm_world, near, new, resolution):
        return "trapped", -1
    j = tree.add(new, i)
    return ("reached" if reached else "advanced"), j


def _shortcut(arm_world: ArmWorld, path: list[np.ndarray], rng: np.random.Generator,
              resolution: float, attempts: int, deadline: float) -> list[np.ndarray]:
    for _ in range(attempts):
        if len(path) <= 2 or time.perf_counter() > deadline:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i < 2:
            continue
        if edge_free(arm_world, path[i], path[j], resolution):
            path = path[:i + 1] + path[j:]
    return path


def plan_path(arm_world: ArmWorld, q_start: np.ndarray, q_goal: np.ndarray, *, seed=0,
              timeout: float | None = None, resolution: float = 0.02, extend: float = 0.4,
              max_iterations: int = 1000, shortcut_attempts: int = 60) -> PathResult:
    """A collision-free joint path ``q_start → q_goal`` by bounded RRT-Connect.

    Args:
        arm_world: the arm and its obstacles (its hand corridor applies).
        q_start: ``(n,)`` start configuration.
        q_goal: ``(n,)`` goal configuration.
        seed: ``int`` or ``np.random.Generator`` for the samples and shortcuts.
        timeout: optional wall-clock limit in seconds (planning and smoothing together);
            ``None`` (default): the iteration budget alone bounds the search, and the result
            is a function of the seed.
        resolution: largest joint step (rad) between two collision checks along an edge.
        extend: largest joint-space step (rad, Euclidean) of one tree extension.
        max_iterations: the RRT-Connect iterations allowed (the search's budget).
        shortcut_attempts: random shortcut trials on the found path.

    Returns:
        :class:`PathResult`, ``path: (M, n)`` from start to goal on success.
    """
    t0 = time.perf_counter()
    if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
        raise ValueError(f"timeout must be a positive number of seconds or None, got {timeout}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) \
            or max_iterations < 1:
        raise ValueError(f"max_iterations must be a positive int, got {max_iterations!r}")
    if not (resolution > 0 and extend > 0):
        raise ValueError(f"resolution and extend must be positive, got {resolution}, {extend}")
    rng = as_generator(seed)
    q_start = np.asarray(q_start, float)
    q_goal = np.asarray(q_goal, float)
    for name, q in (("q_start", q_start), ("q_goal", q_goal)):
        if q.shape != (arm_world.n,) or not np.isfinite(q).all():
            raise ValueError(f"{name} must be {arm_world.n} finite joint values, got {q}")
        if not arm_world.within_limits(q):
            raise ValueError(f"{name} {q.round(3).tolist()} is outside the joint limits")
    deadline = math.inf if timeout is None else t0 + timeout

    def done(path: list[np.ndarray] | None, reason: str, iterations: int) -> PathResult:
        arr = None if path is None else np.stack(path)
        return PathResult(path is not None, arr, reason, time.perf_counter() - t0, iterations)

    if arm_world.in_collision(q_start):
        return done(None, "start_in_collision", 0)
    if arm_world.in_collision(q_goal):
        return done(None, "goal_in_collision", 0)
    if edge_free(arm_world, q_start, q_goal, resolution):
        return done([q_start, q_goal], "ok", 0)
    trees = (_Tree(q_start), _Tree(q_goal))
    a, b = trees
    for it in range(1, max_iterations + 1):
        if time.perf_counter() > deadline:
            return done(None, "timeout", it - 1)
        sample = rng.uniform(arm_world.lower, arm_world.upper)
        status, new = _extend(arm_world, a, sample, extend, resolution)
        if status != "trapped":
            target = a.nodes[new].copy()
            while time.perf_counter() <= deadline:
                status_b, new_b = _extend(arm_world, b, target, extend, resolution)
                if status_b != "advanced":
                    break
            if status_b == "reached":
                branch_a, branch_b = a.branch(new), b.branch(new_b)
                path = branch_a[::-1] + branch_b[1:]
                if a is not trees[0]:
                    path = path[::-1]
                path = _shortcut(arm_world, path, rng, resolution, shortcut_attempts, deadline)
                return done(path, "ok", it)
        a, b = b, a
    return done(None, "timeout", max_iterations)


def approach_path(arm_world: ArmWorld, q_grasp: np.ndarray, grasp, *, distance: float = 0.05,
                  step: float = 0.01, resolution: float = 0.02, max_joint_step: float = 0.25,
                  seed=0) -> PathResult:
    """The straight Cartesian approach pregrasp → grasp, ending at ``q_grasp``.

    Waypoints are solved from the grasp backwards, each IK started from the previous waypoint's
    configuration; a waypoint that does not verify (1 mm / 1°, limits, collisions) fails with
    ``"ik_failed"``, a joint jump above ``max_joint_step`` with ``"discontinuous"``.

    Args:
        arm_world: the arm and its obstacles (set the grasp's hand corridor first).
        q_grasp: ``(n,)`` verified configuration at the grasp.
        grasp: the grasp ``h: (7,)`` or ``T_ws_tcp: (4, 4)`` that ``q_grasp`` reaches.
        distance: pregrasp distance (m) back along the approach axis.
        step: Cartesian spacing (m) of the waypoints.
        resolution: joint step (rad) of the collision checks between waypoints.
        max_joint_step: largest accepted joint change (rad) between two waypoints.
        seed: for the IK restarts (none are used unless the warm start fails).

    Returns:
        :class:`PathResult` with ``path: (M, n)`` from the pregrasp to the grasp.
    """
    t0 = time.perf_counter()
    T_grasp, _ = as_tcp_pose(grasp)
    if not (distance >= 0 and step > 0):
        raise ValueError(f"need distance >= 0 and step > 0, got {distance}, {step}")
    rng = as_generator(seed)
    k = max(1, math.ceil(distance / step))
    path = [np.asarray(q_grasp, float)]
    for i in range(1, k + 1):
        T = T_grasp.copy()
        T[:3, 3] -= T_grasp[:3, 2] * (distance * i / k)
        r = solve_ik(arm_world, T, restarts=0, seed=rng, start=path[-1], corridor=None)
        if not r.reachable:
            return PathResult(False, None, "ik_failed", time.perf_counter() - t0)
        if np.abs(r.q_joints - path[-1]).max() > max_joint_step:
            return PathResult(False, None, "discontinuous", time.perf_counter() - t0)
        if not edge_free(arm_world, path[-1], r.q_joints, resolution):
            return PathResult(False, None, "edge_in_collision", time.perf_counter() - t0)
        path.append(r.q_joints)
    return PathResult(True, np.stack(path[::-1]), "ok", time.perf_counter() - t0)
