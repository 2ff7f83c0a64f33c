r"""Reachability-aware planning: τ = Λ(τ₀, IK(h*), P), the paper's eq. 2 (Sec. II-D).

A grasp planner ranks hand configurations h for the free-floating hand; a robot can execute one
only if its arm reaches it. For a candidate h (in F_S, which is the simulation's world frame),
:func:`grasp_motion` computes

1. θ_m = IK(h) (:func:`~sbi_grasp.reach.ik.solve_ik`, verified by forward kinematics, free of
   collisions with the table and the observed cloud P, outside the hand corridor);
2. the straight approach θ_pre → θ_m along the approach axis from the pregrasp (5 cm back,
   :func:`~sbi_grasp.reach.path.approach_path`);
3. a collision-free path τ₀ = θ_home → θ_pre (:func:`~sbi_grasp.reach.path.plan_path`),

so the trajectory is τ = [τ₀ → θ_pre, approach → θ_m]. :class:`ReachablePlanner` wraps any
:class:`~sbi_grasp.evaluation.Planner`: it walks down the wrapped planner's ranked candidates,
keeps the reachable ones (in their original order) and checks at most ``max_candidates``
(by default it stops at the first reachable one); unchecked candidates are dropped. The paper
counts three unreachable candidates in a row as a failure (Sec. V-A): with
``max_candidates=3`` an empty answer is exactly that case, and the clutter-removal harness
records it as ``no_grasp``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sbi_grasp.geometry import check_grasps
from sbi_grasp.reach.arm import ArmSpec, ArmWorld, panda_arm
from sbi_grasp.reach.ik import as_tcp_pose, solve_ik
from sbi_grasp.reach.path import approach_path, plan_path

__all__ = ["GraspMotion", "grasp_motion", "ReachablePlanner"]


@dataclass
class GraspMotion:
    """Whether and how the arm executes one grasp.

    Attributes:
        reachable: whether IK, approach and (when required) the path all succeeded.
        reason: ``"ok"`` or the first failure: ``"ik_no_solution"``, ``"ik_collision"``,
            ``"approach_<reason>"``, ``"path_<reason>"`` (e.g. ``"path_timeout"``).
        grasp: ``(7,)`` the grasp as reached (possibly turned by π about its approach axis).
        q_grasp: ``(n,)`` joint configuration at the grasp, ``None`` when IK failed.
        trajectory: ``(M, n)`` joint waypoints home → pregrasp → grasp, ``None`` unless
            reachable.
        ik_seconds: time of the IK.
        path_seconds: time of the approach and path planning.
    """

    reachable: bool
    reason: str
    grasp: np.ndarray
    q_grasp: np.ndarray | None = None
    trajectory: np.ndarray | None = None
    ik_seconds: float = 0.0
    path_seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def grasp_motion(arm_world: ArmWorld, grasp, *, seed=0, require_path: bool = True,
                 pregrasp_distance: float = 0.05, ik_restarts: int = 8,
                 path_timeout: float | None = None, symmetric: bool = True) -> GraspMotion:
    """IK, approach and path for one grasp ``h: (7,)`` in the arm world's current cloud.

    Args:
        arm_world: the arm and its obstacles (call ``set_points`` with the observation first).
        grasp: the grasp ``h: (7,)`` or ``T_ws_tcp: (4, 4)``.
        seed: ``int`` or ``np.random.Generator`` for IK restarts and path sampling.
        require_path: also plan the approach and the home → pregrasp path; ``False`` stops
            after a verified IK.
        pregrasp_distance: pregrasp distance (m) back along the approach axis.
        ik_restarts: random IK restarts.
        path_timeout: optional wall-clock limit (s) of the home → pregrasp search; ``None``
            (the default) bounds it by RRT iterations only, so the result depends on the seed
            alone, not on the machine's load.
        symmetric: accept the grasp turned by π about its approach axis (the hand is
            symmetric).

    Returns:
        :class:`GraspMotion`.
    """
    from sbi_grasp.reach.ik import as_generator

    rng = as_generator(seed)
    T, h = as_tcp_pose(grasp)
    saved = arm_world.corridor_state()
    try:
        ik = solve_ik(arm_world, T, restarts=ik_restarts, seed=rng, symmetric=symmetric,
                      corridor=pregrasp_distance)
        if not ik.reachable:
            return GraspMotion(False, f"ik_{ik.reason}", h, ik_seconds=ik.seconds)
        motion = GraspMotion(True, "ok", ik.grasp, ik.q_joints, ik_seconds=ik.seconds)
        if not require_path:
            return motion
        t0 = time.perf_counter()
        arm_world.set_corridor(as_tcp_pose(ik.grasp)[0], distance=pregrasp_distance)
        approach = approach_path(arm_world, ik.q_joints, ik.grasp, distance=pregrasp_distance,
                                 seed=rng)
        if not approach.success:
            motion.reachable, motion.reason = False, f"approach_{approach.reason}"
            motion.path_seconds = time.perf_counter() - t0
            return motion
        path = plan_path(arm_world, arm_world.home, approach.path[0], seed=rng,
                         timeout=path_timeout)
        motion.path_seconds = time.perf_counter() - t0
        motion.extra["rrt_iterations"] = path.iterations
        if not path.success:
            motion.reachable, motion.reason = False, f"path_{path.reason}"
            return motion
        motion.trajectory = np.concatenate([path.path, approach.path[1:]])
        return motion
    finally:
        arm_world.restore_corridor(saved)


class ReachablePlanner:
    """A :class:`~sbi_grasp.evaluation.Planner` that keeps only grasps the arm can execute.

    Args:
        planner: the wrapped planner (``name``, ``plan(points, rng) -> (K, 7)``).
        arm: the arm; ``None`` for :func:`~sbi_grasp.reach.arm.panda_arm` at its default base.
        max_candidates: at most this many candidates are checked per call (paper: 3).
        require_path: require a collision-free path and approach, not only a verified IK.
        ik_restarts: random IK restarts per candidate.
        path_timeout: optional wall-clock limit (s) of one home → pregrasp search; ``None``
            (the default) bounds it by RRT iterations only (deterministic given ``seed``).
        symmetric: accept candidates turned by π about their approach axis (returned turned).
        stop_at_first: stop at the first reachable candidate (the clutter-removal harness
            executes only the first grasp); ``False`` checks all ``max_candidates``.
        seed: root seed of the IK restarts and path sampling; call ``k`` uses
            ``SeedSequence(seed, spawn_key=(k,))``, so the planner never draws from the ``rng``
            the harness passes (scenes and viewpoints stay those of the unwrapped planner).

    Returned grasps are the wrapped planner's candidates unchanged; when only the twin turned by
    π about the approach axis is reachable (same hand placement for the symmetric hand), the
    history's ``grasp_reached`` holds that twin, which the trajectory reaches.

    Attributes:
        history: one dict per :meth:`plan` call with ``first_choice_reachable`` (bool, ``None``
            when the wrapped planner returned nothing), ``candidates`` (returned by the wrapped
            planner), ``checked``, ``reachable`` (count), ``reasons`` (one per checked
            candidate), ``chosen`` (index of the first reachable candidate in the wrapped
            ranking, or ``None``), ``ik_seconds``, ``path_seconds`` (totals), ``trajectory``
            (``(M, n)`` of the chosen grasp or ``None``) and ``plan_seconds`` (wrapped planner).

    Raises:
        ValueError: at construction, when the arm's base pose puts the workspace out of reach.
    """

    def __init__(self, planner, arm: ArmSpec | None = None, *, max_candidates: int = 3,
                 require_path: bool = True, ik_restarts: int = 8,
                 path_timeout: float | None = None,
                 symmetric: bool = True, stop_at_first: bool = True, seed: int = 0) -> None:
        if not callable(getattr(planner, "plan", None)):
            raise TypeError(f"planner must have a plan(points, rng) method, got "
                            f"{type(planner).__name__}")
        if not (isinstance(max_candidates, int) and max_candidates >= 1):
            raise ValueError(f"max_candidates must be a positive int, got {max_candidates!r}")
        if path_timeout is not None and not (math.isfinite(path_timeout) and path_timeout > 0):
            raise ValueError(f"path_timeout must be positive or None, got {path_timeout}")
        self.planner = planner
        self.arm = panda_arm() if arm is None else arm
        self.name = f"{getattr(planner, 'name', 'planner')}+reach"
        self.max_candidates = max_candidates
        self.require_path = require_path
        self.ik_restarts = ik_restarts
        self.path_timeout = path_timeout
        self.symmetric = symmetric
        self.stop_at_first = stop_at_first
        if not isinstance(seed, int | np.integer):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        self.seed = int(seed)
        self.arm_world = ArmWorld(self.arm)
        self.history: list[dict[str, Any]] = []

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranked reachable grasps ``(K', 7)`` for ``points: (N, 3)``; ``K' = 0`` for none."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        t0 = time.perf_counter()
        candidates = np.asarray(self.planner.plan(points, rng), dtype=float).reshape(-1, 7)
        plan_seconds = time.perf_counter() - t0
        record: dict[str, Any] = {
            "candidates": len(candidates), "checked": 0, "reachable": 0, "reasons": [],
            "chosen": None, "first_choice_reachable": None, "ik_seconds": 0.0,
            "path_seconds": 0.0, "trajectory": None, "grasp_reached": None,
            "plan_seconds": plan_seconds}
        self.history.append(record)
        if len(candidates) == 0:
            return candidates
        check_grasps(candidates, name="candidate grasps")
        self.arm_world.set_points(np.asarray(points, float))
        own = np.random.default_rng(np.random.SeedSequence(self.seed,
                                                           spawn_key=(len(self.history) - 1,)))
        kept = []
        for i, h in enumerate(candidates[:self.max_candidates]):
            motion = grasp_motion(self.arm_world, h, seed=own, require_path=self.require_path,
                                  ik_restarts=self.ik_restarts, path_timeout=self.path_timeout,
                                  symmetric=self.symmetric)
            record["checked"] += 1
            record["reasons"].append(motion.reason)
            record["ik_seconds"] += motion.ik_seconds
            record["path_seconds"] += motion.path_seconds
            if i == 0:
                record["first_choice_reachable"] = motion.reachable
            if motion.reachable:
                if record["chosen"] is None:
                    record["chosen"] = i
                    record["trajectory"] = motion.trajectory
                    record["grasp_reached"] = motion.grasp
                kept.append(h)
                if self.stop_at_first:
                    break
        record["reachable"] = len(kept)
        return np.array(kept, dtype=float).reshape(-1, 7)

    def close(self) -> None:
        self.arm_world.close()
