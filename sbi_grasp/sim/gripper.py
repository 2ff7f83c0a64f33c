r"""Grasp execution with the free-floating parallel-jaw hand, S ~ p(S | h, z).

This module is the simulator of the grasp outcome (paper, Sec. IV-A, Eq. 22): given a settled
scene z in a :class:`~sbi_grasp.sim.world.World` and hand configurations h = (x, q), it returns
the binary outcome S of each grasp (and why it failed). The hand itself (its URDF, dimensions
and TCP; :class:`HandSpec`, :func:`panda_hand`) is described in :mod:`sbi_grasp.sim.hand`; the
names are importable from here too.

Frames. A grasp h = (x, q) places the tool centre point (TCP, the centre between the two finger
pads) at x ∈ F_S, with q rotating F_S onto the hand frame (z = approach direction, y = finger
direction; see :mod:`sbi_grasp.geometry`). The hand is a URDF whose base link frame L sits at the
flange; the TCP lies at a fixed transform T_L_TCP from it. pybullet places a base by its
centre-of-mass frame C (the URDF ``<inertial>`` origin, at z = 0.04 for VGN's hand), so the pose
handed to pybullet is

    T_S_C = T_S_TCP · T_TCP_L · T_L_C,    T_TCP_L = (T_L_TCP)⁻¹.

Protocol of one grasp, always started from the same saved state of the scene:

1. pregrasp: T_S_pre = T_S_TCP · Trans(0, 0, -d) (d = 5 cm back along the approach axis), fingers
   open. Any contact of the hand with another body → ``collision_pregrasp``. Decided kinematically
   (the hand is teleported and ``getClosestPoints`` queried; physics is not stepped).
2. approach: the hand is teleported along the segment T_S_pre → T_S_TCP in steps of a few mm; any
   contact → ``collision_approach`` (kinematic too; with ``allow_contact``, VGN's clutter-removal
   rule, the hand instead stops at the last contact-free step and closes there). The pregrasp
   and approach checks only query the bodies whose axis-aligned boxes overlap the box swept by
   the hand.
3. close: if, sweeping the fingers shut kinematically in steps of s with a distance tolerance
   s / 2 (any point of the swept volume is within s / 2 of a sampled finger), nothing comes near
   a finger, the fingers would close on nothing → ``empty`` without physics. Otherwise the hand is
   held at T_S_TCP by a fixed constraint, both finger motors close at a set speed with at most
   ``finger_force`` newtons each (velocity control, so a blocked finger squeezes with that force),
   and physics runs; an opening below ``min_opening`` → ``empty``.
4. lift: the constraint target rises by 10 cm along +z of F_S; afterwards the grasp is a
   ``success`` if the opening is at least ``min_opening`` and one of ``object_ids`` touches both
   fingers, else ``slipped``.

Friction. ``lateral_friction`` μ and ``spinning_friction`` γ are set on the finger links. Bullet
combines the coefficients of a contact pair as μ_pair = μ_finger · μ_object and
γ_pair = γ_finger · μ_object + γ_object · μ_finger, so they are the pair coefficients of the
paper's latent z (μ ~ U(1, 2), γ = ημ) when the objects have lateral friction 1 and spinning
friction 0.

Reason codes are indices into :data:`REASONS`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from sbi_grasp.geometry import (
    Workspace,
    check_grasps,
    matrix_to_quat,
    pose_inverse,
    pose_matrix,
    quat_to_matrix,
)
from sbi_grasp.sim.hand import HAND_ENV_VAR, HandSpec, panda_hand
from sbi_grasp.sim.world import World

__all__ = [
    "REASONS",
    "SUCCESS",
    "COLLISION_PREGRASP",
    "COLLISION_APPROACH",
    "EMPTY",
    "SLIPPED",
    "HAND_ENV_VAR",
    "HandSpec",
    "panda_hand",
    "GraspProtocol",
    "GraspOutcomes",
    "GraspSimulator",
]

#: Outcome names; the index of a name is its reason code.
REASONS = ("success", "collision_pregrasp", "collision_approach", "empty", "slipped")
SUCCESS, COLLISION_PREGRASP, COLLISION_APPROACH, EMPTY, SLIPPED = range(len(REASONS))

# Physics steps between two reads of the finger opening (early exits of the close and lift).
_CHECK_EVERY = 4


@dataclass(frozen=True)
class GraspProtocol:
    """Distances and durations of the grasp protocol (SI units).

    Args:
        pregrasp_distance: how far behind the grasp pose the approach starts.
        approach_step: spacing of the kinematic collision checks along the approach.
        closing_speed: target speed of each finger while closing (m/s).
        close_time: simulated time given to the fingers to close.
        lift_height: how far the hand rises along +z of F_S after closing.
        lift_time: simulated time of the lift.
        min_opening: an opening below this after closing (or lifting) means nothing is held.
        contact_tolerance: distance at or below which two bodies are in contact.
        sweep_step: finger travel between the kinematic checks of the closing sweep.
        hold_force: maximal force of the constraint that carries the hand (N).
        kinematic_empty_check: decide ``empty`` by the kinematic finger sweep when it finds
            nothing to close on (``False`` always runs the closing physics; same outcomes,
            slower).
    """

    pregrasp_distance: float = 0.05
    approach_step: float = 0.004
    closing_speed: float = 0.15
    close_time: float = 0.4
    lift_height: float = 0.10
    lift_time: float = 0.4
    min_opening: float = 0.008
    contact_tolerance: float = 0.0
    sweep_step: float = 0.01
    hold_force: float = 300.0
    kinematic_empty_check: bool = True

    def __post_init__(self) -> None:
        for name in ("pregrasp_distance", "approach_step", "closing_speed", "close_time",
                     "lift_height", "lift_time", "min_opening", "sweep_step", "hold_force"):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not (math.isfinite(value) and value > 0)):
                raise ValueError(f"GraspProtocol.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.contact_tolerance) and self.contact_tolerance >= 0):
            raise ValueError(
                f"GraspProtocol.contact_tolerance must be >= 0, got {self.contact_tolerance}")
        if not isinstance(self.kinematic_empty_check, bool):
            raise TypeError("GraspProtocol.kinematic_empty_check must be a bool, got "
                            f"{self.kinematic_empty_check!r}")


@dataclass(frozen=True)
class GraspOutcomes:
    """Outcomes of N grasps.

    Attributes:
        success: ``(N,)`` bool, the outcome S.
        reason: ``(N,)`` int8 codes indexing :data:`REASONS`.
        grasped: ``(N,)`` int body id of the object held after the lift, -1 if none.
        steps: ``(N,)`` int physics steps each grasp used (0 when decided kinematically).
    """

    success: np.ndarray
    reason: np.ndarray
    grasped: np.ndarray
    steps: np.ndarray

    def __len__(self) -> int:
        return len(self.success)

    def counts(self) -> dict[str, int]:
        """Number of grasps per reason name."""
        tally = np.bincount(self.reason.astype(np.int64), minlength=len(REASONS))
        return {name: int(n) for name, n in zip(REASONS, tally, strict=True)}


def _positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    ok = value >= 0 if allow_zero else value > 0
    if not (math.isfinite(value) and ok):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value}")
    return value


class GraspSimulator:
    """Executes grasps with a free-floating hand in a :class:`World`.

    The hand is loaded once, parked far from the workspace and carried by a fixed constraint to
    the world; its fingers are coupled by a gear constraint. Build the scene before or after
    constructing the simulator, let it settle, then call :meth:`execute` as often as needed: each
    call snapshots the world, runs every grasp from that snapshot and restores it at the end.

    Args:
        world: the world holding the scene (its frame is F_S).
        hand: the hand; ``None`` → :func:`panda_hand` ``()``.
        protocol: distances and durations; ``None`` → :class:`GraspProtocol` ``()``.
        park_position: ``(3,)`` where the hand waits between grasps, far from any camera.

    Attributes:
        physics_steps: total ``stepSimulation`` calls made by :meth:`execute`.
        physics_seconds: wall-clock seconds spent inside those calls.
    """

    def __init__(self, world: World, hand: HandSpec | None = None, *,
                 protocol: GraspProtocol | None = None,
                 park_position: Sequence[float] = (5.0, 5.0, 5.0)) -> None:
        if not isinstance(world, World):
            raise TypeError(
                f"world must be a sbi_grasp.sim.world.World, got {type(world).__name__}")
        hand = panda_hand() if hand is None else hand
        if not isinstance(hand, HandSpec):
            raise TypeError(f"hand must be a HandSpec, got {type(hand).__name__}")
        protocol = GraspProtocol() if protocol is None else protocol
        if not isinstance(protocol, GraspProtocol):
            raise TypeError(f"protocol must be a GraspProtocol, got {type(protocol).__name__}")
        if protocol.min_opening >= hand.max_opening:
            raise ValueError(f"protocol.min_opening {protocol.min_opening} must be below the "
                             f"hand's max_opening {hand.max_opening}")
        self.world = world
        self.hand = hand
        self.protocol = protocol
        self.physics_steps = 0
        self.physics_seconds = 0.0
        self._p = world.p
        self._T_park_tcp = pose_matrix(park_position, (0.0, 0.0, 0.0, 1.0))
        self._load_hand()

    # ------------------------------------------------------------------ set-up

    def _load_hand(self) -> None:
        p, hand = self._p, self.hand
        self.body = self.world.load_urdf(hand.urdf, self._T_park_tcp[:3, 3])
        n_joints = p.getNumJoints(self.body)
        for name, index in zip(hand.finger_joints, hand.finger_joint_indices, strict=True):
            if not 0 <= index < n_joints:
                raise ValueError(f"finger joint index {index} out of range for {hand.urdf}")
            actual = p.getJointInfo(self.body, index)[1].decode()
            if actual != name:
                raise ValueError(f"joint {index} of {hand.urdf} is {actual!r}, expected {name!r}")
        self._fingers = list(hand.finger_joint_indices)
        inertial_pos, inertial_orn = p.getDynamicsInfo(self.body, -1)[3:5]
        T_link_com = pose_matrix(inertial_pos, inertial_orn)
        self._T_tcp_com = pose_inverse(hand.T_link_tcp) @ T_link_com
        self._q_tcp_com = matrix_to_quat(self._T_tcp_com[:3, :3])
        self._constraint = p.createConstraint(self.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0],
                                              [0, 0, 0], [0, 0, 0])
        gear = p.createConstraint(self.body, self._fingers[0], self.body, self._fingers[1],
                                  p.JOINT_GEAR, [0, 1, 0], [0, 0, 0], [0, 0, 0])
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50)
        # Bounding box of the open hand in the TCP frame (parks the hand).
        boxes = self.link_boxes()
        lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
        self._local_corners = np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")
                                       ).reshape(3, -1).T

    def link_boxes(self) -> np.ndarray:
        """``(K, 2, 3)`` axis-aligned boxes (min, max) around each link of the open hand, in the
        TCP frame (read at the park pose, whose rotation is the identity; they include
        pybullet's ~1 mm AABB margin)."""
        self._park()
        links = [-1, *range(self._p.getNumJoints(self.body))]
        boxes = np.array([self._p.getAABB(self.body, j) for j in links])
        return boxes - self._T_park_tcp[:3, 3]

    def _com_pose(self, T_ws_tcp: np.ndarray) -> tuple[list[float], list[float]]:
        T = T_ws_tcp @ self._T_tcp_com
        return T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist()

    def _open_fingers(self) -> None:
        for j in self._fingers:
            self._p.resetJointState(self.body, j, self.hand.max_opening / 2, 0.0)

    def _park(self) -> None:
        """Put the hand at the park pose, open, with its motors holding still."""
        p = self._p
        pos, orn = self._com_pose(self._T_park_tcp)
        p.resetBasePositionAndOrientation(self.body, pos, orn)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        p.changeConstraint(self._constraint, jointChildPivot=pos, jointChildFrameOrientation=orn,
                           maxForce=self.protocol.hold_force)
        self._open_fingers()
        p.setJointMotorControlArray(self.body, self._fingers, p.VELOCITY_CONTROL,
                                    targetVelocities=[0.0, 0.0], forces=[100.0, 100.0])

    # ------------------------------------------------------------------ checks

    def _validate_objects(self, object_ids: Sequence[int]) -> list[int]:
        if isinstance(object_ids, str | bytes) or not isinstance(object_ids, Sequence | np.ndarray):
            raise TypeError(f"object_ids must be a sequence of body ids, got "
                            f"{type(object_ids).__name__}")
        bodies = set(self._other_bodies())
        ids = []
        for b in object_ids:
            if isinstance(b, bool) or not isinstance(b, int | np.integer):
                raise TypeError(f"object_ids must hold integer body ids, got {b!r}")
            if int(b) == self.body:
                raise ValueError(f"object_ids contains the hand's own body id {b}")
            if int(b) not in bodies:
                raise ValueError(f"object_ids: no body with id {b} in this world")
            ids.append(int(b))
        return ids

    def _other_bodies(self) -> list[int]:
        p = self._p
        ids = [p.getBodyUniqueId(i) for i in range(p.getNumBodies())]
        return [b for b in ids if b != self.body]

    def _body_aabbs(self, bodies: list[int]) -> np.ndarray:
        """``(B, 2, 3)`` boxes (min, max) around every link of each body."""
        out = np.empty((len(bodies), 2, 3))
        for k, b in enumerate(bodies):
            links = [-1, *range(self._p.getNumJoints(b))]
            boxes = np.array([self._p.getAABB(b, j) for j in links])
            out[k, 0], out[k, 1] = boxes[:, 0].min(0), boxes[:, 1].max(0)
        return out

    def _touching(self, bodies: list[int], tolerance: float, link: int | None = None) -> bool:
        p = self._p
        for b in bodies:
            if link is None:
                hit = p.getClosestPoints(self.body, b, tolerance)
            else:
                hit = p.getClosestPoints(self.body, b, tolerance, linkIndexA=link)
            if any(c[8] <= tolerance for c in hit):
                return True
        return False

    def _opening(self) -> float:
        return sum(s[0] for s in self._p.getJointStates(self.body, self._fingers))

    def _step(self) -> None:
        t0 = time.perf_counter()
        self._p.stepSimulation()
        self.physics_seconds += time.perf_counter() - t0
        self.physics_steps += 1

    # ------------------------------------------------------------------ execution

    def place_hand(self, h: np.ndarray | torch.Tensor, opening: float | None = None) -> None:
        """Teleport the hand to one grasp pose without stepping physics (for inspection).

        Args:
            h: ``(7,)`` grasp (x, q) in F_S.
            opening: finger opening in metres; ``None`` → fully open.
        """
        h = h.detach().cpu().numpy() if isinstance(h, torch.Tensor) else np.asarray(h, float)
        if h.shape != (7,):
            raise ValueError(f"place_hand takes one grasp of shape (7,), got {h.shape}")
        check_grasps(h[None], Workspace(), name="grasp")
        opening = self.hand.max_opening if opening is None else opening
        if not 0 <= opening <= self.hand.max_opening:
            raise ValueError(f"opening {opening} outside [0, {self.hand.max_opening}]")
        T = pose_matrix(h[:3], h[3:] / np.linalg.norm(h[3:]))
        self._p.resetBasePositionAndOrientation(self.body, *self._com_pose(T))
        for j in self._fingers:
            self._p.resetJointState(self.body, j, opening / 2, 0.0)

    def execute(self, h: np.ndarray | torch.Tensor, object_ids: Sequence[int], *,
                finger_force: float, lateral_friction: float,
                spinning_friction: float, keep_state: bool = False,
                allow_contact: bool = False) -> GraspOutcomes:
        """Run N grasps on the current scene, each from the same snapshot of the world.

        Args:
            h: ``(N, 7)`` grasps (x, q) in F_S, q scalar-last and unit (within 1e-3).
            object_ids: body ids that count as graspable objects (the table does not).
            finger_force: maximal force of each finger motor in newtons.
            lateral_friction: lateral friction coefficient of the finger pads.
            spinning_friction: spinning (torsional) friction coefficient of the finger pads.

            keep_state: leave the world as the (single) grasp left it — objects pushed or
                lifted stay so, the hand is parked — instead of restoring it; for
                sequential tasks such as clutter removal.
            allow_contact: VGN's clutter-removal rule: a hand that touches something on the
                approach (after a contact-free pregrasp) stops at the last contact-free step
                and closes there, instead of failing with ``collision_approach``.

        Returns:
            The outcomes; unless ``keep_state``, the world is left as it was before the call.
        """
        check_grasps(h, Workspace())
        if keep_state and len(h) != 1:
            raise ValueError(f"keep_state runs exactly one grasp, got {len(h)}")
        grasps = (h.detach().cpu().numpy() if isinstance(h, torch.Tensor) else np.asarray(h))
        grasps = grasps.astype(np.float64)
        finger_force = _positive("finger_force", finger_force)
        lateral_friction = _positive("lateral_friction", lateral_friction, allow_zero=True)
        spinning_friction = _positive("spinning_friction", spinning_friction, allow_zero=True)
        objects = self._validate_objects(object_ids)

        p = self._p
        for j in self._fingers:
            p.changeDynamics(self.body, j, lateralFriction=lateral_friction,
                             spinningFriction=spinning_friction)
        others = self._other_bodies()
        aabbs = self._body_aabbs(others)
        n = len(grasps)
        success = np.zeros(n, dtype=bool)
        reason = np.zeros(n, dtype=np.int8)
        grasped = np.full(n, -1, dtype=np.int64)
        steps = np.zeros(n, dtype=np.int64)

        x = grasps[:, :3]
        q = grasps[:, 3:] / np.linalg.norm(grasps[:, 3:], axis=-1, keepdims=True)
        R = quat_to_matrix(q)
        candidates = self._candidates(x, R, aabbs)

        state = p.saveState()
        try:
            for i in range(n):
                p.restoreState(stateId=state)
                T_ws_tcp = np.eye(4)
                T_ws_tcp[:3, :3], T_ws_tcp[:3, 3] = R[i], x[i]
                near = [others[k] for k in np.flatnonzero(candidates[i])]
                code, body, used = self._grasp(T_ws_tcp, near, objects, finger_force,
                                               allow_contact)
                reason[i], grasped[i], steps[i] = code, body, used
                success[i] = code == SUCCESS
        finally:
            if not keep_state:
                p.restoreState(stateId=state)
            p.removeState(state)
            self._park()
        return GraspOutcomes(success=success, reason=reason, grasped=grasped, steps=steps)

    def _candidates(self, x: np.ndarray, R: np.ndarray, aabbs: np.ndarray) -> np.ndarray:
        """``(N, B)`` bool: body boxes overlapping the box swept by the open hand's approach."""
        corners = np.einsum("nij,kj->nki", R, self._local_corners) + x[:, None]  # (N, 8, 3)
        back = -self.protocol.pregrasp_distance * R[:, :, 2]  # (N, 3)
        lo = np.minimum(corners.min(1), (corners + back[:, None]).min(1))
        hi = np.maximum(corners.max(1), (corners + back[:, None]).max(1))
        tol = self.protocol.contact_tolerance + 1e-3
        return ((lo[:, None] <= aabbs[None, :, 1] + tol).all(-1)
                & (aabbs[None, :, 0] <= hi[:, None] + tol).all(-1))

    def _grasp(self, T_ws_tcp: np.ndarray, near: list[int], objects: list[int],
               finger_force: float, allow_contact: bool = False) -> tuple[int, int, int]:
        """One grasp from the restored snapshot → (reason code, grasped body, physics steps)."""
        p, proto = self._p, self.protocol
        tol = proto.contact_tolerance
        self._open_fingers()
        approach = T_ws_tcp[:3, 2]
        n_checks = max(1, math.ceil(proto.pregrasp_distance / proto.approach_step))
        if near:
            T_free = T_ws_tcp
            for k in range(n_checks + 1):
                T = T_ws_tcp.copy()
                T[:3, 3] -= (1 - k / n_checks) * proto.pregrasp_distance * approach
                p.resetBasePositionAndOrientation(self.body, *self._com_pose(T))
                if self._touching(near, tol):
                    if k == 0 or not allow_contact:
                        return (COLLISION_PREGRASP if k == 0 else COLLISION_APPROACH), -1, 0
                    T_ws_tcp = T_free  # the hand stops where the approach met something
                    p.resetBasePositionAndOrientation(self.body, *self._com_pose(T_ws_tcp))
                    break
                T_free = T
        else:
            p.resetBasePositionAndOrientation(self.body, *self._com_pose(T_ws_tcp))
        if self.protocol.kinematic_empty_check and not self._closing_meets_something(near):
            return EMPTY, -1, 0
        return self._close_and_lift(T_ws_tcp, objects, finger_force)

    def _closing_meets_something(self, near: list[int]) -> bool:
        """Kinematic sweep of the fingers from open to shut; True when a body comes near one."""
        p, proto = self._p, self.protocol
        if not near:
            return False
        half = self.hand.max_opening / 2
        n = max(1, math.ceil(half / proto.sweep_step))
        tol = proto.contact_tolerance + half / n / 2 + 1e-4
        hit = False
        for k in range(1, n + 1):
            for j in self._fingers:
                p.resetJointState(self.body, j, half * (1 - k / n), 0.0)
            if any(self._touching(near, tol, link=j) for j in self._fingers):
                hit = True
                break
        self._open_fingers()
        return hit

    def _close_and_lift(self, T_ws_tcp: np.ndarray, objects: list[int],
                        finger_force: float) -> tuple[int, int, int]:
        p, proto, dt = self._p, self.protocol, self.world.dt
        pos, orn = self._com_pose(T_ws_tcp)
        p.resetBasePositionAndOrientation(self.body, pos, orn)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        p.changeConstraint(self._constraint, jointChildPivot=pos, jointChildFrameOrientation=orn,
                           maxForce=proto.hold_force)
        p.setJointMotorControlArray(self.body, self._fingers, p.VELOCITY_CONTROL,
                                    targetVelocities=[-proto.closing_speed] * 2,
                                    forces=[finger_force] * 2)
        used = 0
        n_close = max(1, round(proto.close_time / dt))
        for k in range(1, n_close + 1):
            self._step()
            used += 1
            if k % _CHECK_EVERY == 0 and self._opening() < proto.min_opening:
                return EMPTY, -1, used
        if self._opening() < proto.min_opening:
            return EMPTY, -1, used
        n_lift = max(1, round(proto.lift_time / dt))
        rise = np.linspace(0.0, proto.lift_height, n_lift + 1)[1:]
        targets = (np.asarray(pos)[None] + rise[:, None] * np.array([0.0, 0.0, 1.0])).tolist()
        for k, target in enumerate(targets, start=1):
            p.changeConstraint(self._constraint, jointChildPivot=target,
                               jointChildFrameOrientation=orn, maxForce=proto.hold_force)
            self._step()
            used += 1
            if k % _CHECK_EVERY == 0 and self._opening() < proto.min_opening:
                return SLIPPED, -1, used
        if self._opening() < proto.min_opening:
            return SLIPPED, -1, used
        held = self._held_object(objects)
        return (SUCCESS, held, used) if held >= 0 else (SLIPPED, -1, used)

    def _held_object(self, objects: list[int]) -> int:
        """The first of ``objects`` touching both fingers, -1 if none."""
        p = self._p
        for b in objects:
            if all(p.getContactPoints(self.body, b, j) for j in self._fingers):
                return b
        return -1
