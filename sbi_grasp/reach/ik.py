r"""Inverse kinematics with verification: θ = IK(h) of the paper's eq. 2.

For a target TCP pose T_S_TCP the end-effector target is T_S_E = T_S_TCP · (T_E_TCP)⁻¹.
pybullet's damped-least-squares solver (``calculateInverseKinematics`` with the null-space
terms: URDF joint limits, joint ranges, rest poses; up to ``iterations`` internal iterations down
to a residual of 1e-5) is started from several configurations: the home configuration, then
configurations drawn uniformly within the joint limits (each one also the rest pose of the null
space). Each result is refined without the null-space terms (which bias the solution); both the
refined and the null-space solution, clipped into the joint limits, are candidates, each
**verified by forward kinematics**: with the joints reset to θ, the TCP must lie within
``position_tol`` (1 mm) and ``angle_tol`` (1°) of the target, θ must lie inside the joint
limits, and (unless disabled) θ must be free of collisions with the table, the observed cloud
and the arm itself (:meth:`~sbi_grasp.reach.arm.ArmWorld.contacts`). A target for which no start
verifies is *unreachable*; that is a result, not an error.

The hand is symmetric under a half turn about its approach axis (its z axis), so with
``symmetric=True`` the target turned by π about the approach axis is tried as well; the result's
``grasp`` says which of the two was reached.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sbi_grasp.geometry import (
    check_grasps,
    matrix_to_quat,
    pose_matrix,
    quat_angle,
)

if TYPE_CHECKING:
    from sbi_grasp.reach.arm import ArmWorld

__all__ = ["IKResult", "solve_ik", "as_tcp_pose", "flip_grasp", "as_generator"]

_HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class IKResult:
    """Outcome of :func:`solve_ik`.

    Attributes:
        q_joints: ``(n,)`` verified joint configuration, ``None`` when unreachable.
        reachable: whether a verified configuration was found.
        position_error: TCP position error (m) of the returned (or best unverified) solution.
        angle_error: TCP orientation error (rad) of the same.
        seconds: wall-clock time of the call.
        grasp: ``(7,)`` the grasp actually reached (the target or its half-turned twin).
        reason: ``"ok"``, ``"no_solution"`` (no start met the tolerances and limits) or
            ``"collision"`` (solutions met them but collided).
        attempts: number of IK starts used.
    """

    q_joints: np.ndarray | None
    reachable: bool
    position_error: float
    angle_error: float
    seconds: float
    grasp: np.ndarray
    reason: str = "ok"
    attempts: int = 0


def as_tcp_pose(target) -> tuple[np.ndarray, np.ndarray]:
    """``(4, 4)`` pose or grasp ``h: (7,)`` → ``(T_ws_tcp (4, 4), h (7,))``; validates it."""
    a = np.asarray(target.detach().cpu().numpy() if hasattr(target, "detach") else target, float)
    if a.shape == (4, 4):
        if not np.isfinite(a).all():
            raise ValueError("target pose contains NaN or infinite values")
        R = a[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("target pose rotation is not a proper rotation matrix")
        return a, np.concatenate([a[:3, 3], matrix_to_quat(R)])
    if a.shape != (7,):
        raise ValueError(f"target must be a grasp h of shape (7,) or a (4, 4) pose, got {a.shape}")
    check_grasps(a[None], name="grasp")
    return pose_matrix(a[:3], a[3:]), a


def flip_grasp(h: np.ndarray) -> np.ndarray:
    """The grasp ``h: (7,)`` turned by π about its approach axis (same hand placement)."""
    T, _ = as_tcp_pose(h)
    T = T @ _HALF_TURN_Z
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def as_generator(seed) -> np.random.Generator:
    """``seed`` as a NumPy generator: a ``Generator`` is returned as it is, an int seeds a new one;
    ``TypeError`` otherwise."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, int | np.integer):
        return np.random.default_rng(int(seed))
    raise TypeError(f"seed must be an int or numpy.random.Generator, got {type(seed).__name__}")


def _errors(arm_world: ArmWorld, q: np.ndarray, T_target: np.ndarray) -> tuple[float, float]:
    T = arm_world.tcp_pose(q)
    pos = float(np.linalg.norm(T[:3, 3] - T_target[:3, 3]))
    ang = float(quat_angle(matrix_to_quat(T[:3, :3]), matrix_to_quat(T_target[:3, :3])))
    return pos, ang


def _dls(arm_world: ArmWorld, T_ee: np.ndarray, start: np.ndarray, rest: np.ndarray | None,
         iterations: int) -> np.ndarray:
    """One pybullet IK solve from ``start`` (null space around ``rest`` when given) → (n,)."""
    p = arm_world.world.p
    arm_world.set_config(start)
    pos = T_ee[:3, 3].tolist()
    orn = matrix_to_quat(T_ee[:3, :3]).tolist()
    kwargs = dict(maxNumIterations=iterations, residualThreshold=1e-5)
    if rest is not None:
        lower, upper, ranges, rests = [], [], [], []
        planned = dict(zip(arm_world.joint_indices, range(arm_world.n), strict=True))
        for j in arm_world.dof_indices:
            if j in planned:
                k = planned[j]
                lower.append(float(arm_world.lower[k]))
                upper.append(float(arm_world.upper[k]))
                ranges.append(float(arm_world.upper[k] - arm_world.lower[k]))
                rests.append(float(rest[k]))
            else:
                v = arm_world.held[j]
                lower.append(v)
                upper.append(v)
                ranges.append(1e-6)
                rests.append(v)
        kwargs.update(lowerLimits=lower, upperLimits=upper, jointRanges=ranges, restPoses=rests)
    sol = p.calculateInverseKinematics(arm_world.body, arm_world.ee_index, pos, orn, **kwargs)
    by_joint = dict(zip(arm_world.dof_indices, sol, strict=True))
    return np.array([by_joint[j] for j in arm_world.joint_indices])


def _wrap_into_limits(arm_world: ArmWorld, q: np.ndarray) -> np.ndarray:
    """Shift angles by multiples of 2π towards the joint range (same pose)."""
    q = q.copy()
    for k in range(len(q)):
        while q[k] > arm_world.upper[k] and q[k] - 2 * math.pi >= arm_world.lower[k] - 1e-9:
            q[k] -= 2 * math.pi
        while q[k] < arm_world.lower[k] and q[k] + 2 * math.pi <= arm_world.upper[k] + 1e-9:
            q[k] += 2 * math.pi
    return q


def solve_ik(arm_world: ArmWorld, target, *, restarts: int = 8, seed=0,
             iterations: int = 200, position_tol: float = 1e-3,
             angle_tol: float = math.radians(1.0), check_collisions: bool = True,
             symmetric: bool = False, start: np.ndarray | None = None,
             corridor: float | None = 0.05) -> IKResult:
    """Joint configuration that puts the TCP at ``target``, verified by forward kinematics.

    Args:
        arm_world: the arm and its collision world.
        target: grasp ``h: (7,)`` = (x, q) or TCP pose ``T_ws_tcp: (4, 4)`` in F_S.
        restarts: random starts after the first (from ``start`` or home).
        seed: ``int`` or ``np.random.Generator`` for the random starts.
        iterations: pybullet's internal IK iterations per start.
        position_tol: largest accepted TCP position error (m).
        angle_tol: largest accepted TCP orientation error (rad).
        check_collisions: reject solutions in collision (table, cloud, self).
        symmetric: also try the target turned by π about its approach axis.
        start: ``(n,)`` first start (defaults to the home configuration).
        corridor: approach distance (m) of the hand corridor set around the target while
            checking collisions (hand contacts inside it are the grasp model's business);
            ``None`` keeps the arm world's current corridor.

    Returns:
        :class:`IKResult`; ``reachable=False`` when nothing verifies.

    Raises:
        ValueError: malformed target (shape, NaN, non-unit quaternion).
    """
    t0 = time.perf_counter()
    T_target, h = as_tcp_pose(target)
    if not (isinstance(restarts, int | np.integer) and restarts >= 0):
        raise ValueError(f"restarts must be a non-negative int, got {restarts!r}")
    rng = as_generator(seed)
    first = arm_world.home if start is None else np.asarray(start, float)
    if first.shape != (arm_world.n,):
        raise ValueError(f"start must have shape ({arm_world.n},), got {first.shape}")
    targets = [(T_target, h)]
    if symmetric:
        T_flip = T_target @ _HALF_TURN_Z
        targets.append((T_flip, np.concatenate([T_flip[:3, 3], matrix_to_quat(T_flip[:3, :3])])))
    best = (math.inf, math.inf)
    collided = False
    attempts = 0
    starts = [first] + [rng.uniform(arm_world.lower, arm_world.upper) for _ in range(restarts)]
    saved = arm_world.corridor_state()
    try:
        for q0 in starts:
            for T, hh in targets:
                if corridor is not None:
                    arm_world.set_corridor(T, distance=corridor)
                result = _attempt(arm_world, T, hh, q0, iterations, position_tol, angle_tol,
                                  check_collisions)
                attempts += 1
                pos, ang, q, status = result
                if pos + 0.1 * ang < best[0] + 0.1 * best[1]:
                    best = (pos, ang)
                if status == "collision":
                    collided = True
                elif status == "ok":
                    return IKResult(q, True, pos, ang, time.perf_counter() - t0, hh, "ok",
                                    attempts)
    finally:
        arm_world.restore_corridor(saved)
    return IKResult(None, False, best[0], best[1], time.perf_counter() - t0, h,
                    "collision" if collided else "no_solution", attempts)


def _attempt(arm_world: ArmWorld, T: np.ndarray, h: np.ndarray, q0: np.ndarray, iterations: int,
             position_tol: float, angle_tol: float, check_collisions: bool
             ) -> tuple[float, float, np.ndarray, str]:
    """One start: solve, refine, verify → (position error, angle error, q, status)."""
    T_ee = arm_world.ee_target(T)
    q_null = _dls(arm_world, T_ee, q0, q0, iterations)
    q_free = _dls(arm_world, T_ee, q_null, None, iterations)  # refine without null-space bias
    best = (math.inf, math.inf, q_free)
    collided = False
    for q in (q_free, q_null):
        q = np.clip(_wrap_into_limits(arm_world, q), arm_world.lower, arm_world.upper)
        pos, ang = _errors(arm_world, q, T)
        if pos + 0.1 * ang < best[0] + 0.1 * best[1]:
            best = (pos, ang, q)
        if pos > position_tol or ang > angle_tol:
            continue
        if check_collisions and arm_world.in_collision(q):
            collided = True
            continue
        return pos, ang, q, "ok"
    return (*best, "collision" if collided else "no_solution")
