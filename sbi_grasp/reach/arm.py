r"""A robot arm that carries the hand, in its own collision world.

A grasp h = (x, q) is a pose of the hand's tool centre point (TCP) in the workspace frame F_S
(:mod:`sbi_grasp.geometry`). Executing it on a robot (paper, Sec. II-D, eq. 2) needs an arm whose
end-effector link E carries the hand, a fixed transform T_E_TCP, and a joint configuration θ with

    FK(θ) · T_E_TCP = T_S_TCP(h),     FK(θ) = T_S_base · T_base_E(θ).

Frames and numbers of the two shipped arms:

* Panda (``pybullet_data/franka_panda/panda.urdf``): E = ``panda_hand``, the hand flange frame,
  the same frame as the link frame of the simulated free hand (VGN's Panda hand; its finger
  joints are at z = 0.0584 of this frame in both URDFs, the same finger meshes end at
  z = 0.1122). The TCP and the hand's shape are read from the simulated hand's spec
  (:func:`sbi_grasp.sim.hand.panda_hand`): T_E_TCP = :attr:`~sbi_grasp.sim.hand.HandSpec.
  T_link_tcp` = Trans(0, 0, 0.0872), so the arm puts its hand exactly where the simulated hand
  was. The URDF's own ``panda_grasptarget`` (z = 0.105) is the finger-tip region, not the pad
  centre, and is not used. The fingers are held open (0.04 m each).
* KUKA iiwa (``pybullet_data/kuka_iiwa/model.urdf``, no gripper): E = ``lbr_iiwa_link_7``; the
  simulated hand's URDF (the spec's :attr:`~sbi_grasp.sim.hand.HandSpec.urdf`) is carried as a
  separate body at Trans(0, 0, 0.045) of E (the media flange), so T_E_TCP = Trans(0, 0, 0.045) ·
  T_link_tcp.

Default base pose (Panda): T_S_base = Trans(−0.40, 0.15, 0.05), i.e. on the table plane, 0.40 m
behind the workspace's x = 0 face and centred in y, facing +x. Then every top-down grasp with
its TCP in [0, 0.3]² × [0.08, 0.30] lies at a horizontal distance of 0.40 … 0.74 m from the
shoulder axis, inside the Panda's top-down reach, and is reachable (measured on a 4 × 4 × 3 grid
and several yaws in the tests and the benchmark).

Collision model. The :class:`ArmWorld` owns a pybullet client, separate from the grasp
simulation, holding the arm, a nominal table (the scene's table at its mean pose: top z = 0.05,
0.5 m × 0.5 m centred on the workspace) and the observed point cloud P, voxel-downsampled
(1 cm) and turned into one compound body of small spheres (radius 5 mm) at the voxel centroids.
A configuration is in collision when

* an arm link (any link but the base) is closer than ``margin`` (1 cm) to the table, the cloud
  or an added box;
* a hand link (the hand and its fingers) penetrates the table by more than 2 mm, or comes
  closer than ``margin`` to the cloud or a box *outside the hand corridor* of the grasp being
  planned — the box swept by the hand's bounding box (the spec's
  :meth:`~sbi_grasp.sim.hand.HandSpec.bounding_box`) from the pregrasp to the grasp pose;
* two arm links that are neither adjacent nor touching at the home configuration (the rule of
  MoveIt's setup assistant for its allowed-collision matrix) interpenetrate.

The corridor exists because whether the hand itself meets the object on its approach is the
grasp model's question (the simulator's ``collision_pregrasp`` / ``collision_approach``), not
the arm's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet
import pybullet_data

from sbi_grasp.geometry import (
    TABLE_HEIGHT,
    TOP_DOWN,
    WORKSPACE_SIZE,
    matrix_to_quat,
    pose_inverse,
    pose_matrix,
)
from sbi_grasp.perception import voxel_downsample
from sbi_grasp.sim.hand import PANDA_TCP_Z, panda_hand
from sbi_grasp.sim.world import World

__all__ = [
    "ArmSpec",
    "ArmWorld",
    "panda_arm",
    "kuka_iiwa",
    "PANDA_TCP_Z",
    "DEFAULT_PANDA_BASE",
]

#: Default Panda base position in F_S (facing +x).
DEFAULT_PANDA_BASE = (-0.40, 0.15, TABLE_HEIGHT)
_KUKA_FLANGE = 0.045


def _as_pose(base) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A base pose given as a (4, 4) matrix, ``(position, quat)`` or a position → (pos, quat)."""
    if isinstance(base, np.ndarray) and base.shape == (4, 4):
        T = np.asarray(base, float)
        if not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError(f"base pose must be a finite rigid transform, got {T.tolist()}")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("base pose rotation is not a proper rotation matrix")
        return tuple(float(v) for v in T[:3, 3]), tuple(float(v) for v in matrix_to_quat(R))
    if isinstance(base, tuple | list) and len(base) == 2 and np.ndim(base[0]) == 1:
        pos, quat = base
    else:
        pos, quat = base, (0.0, 0.0, 0.0, 1.0)
    pos = np.asarray(pos, float)
    quat = np.asarray(quat, float)
    if pos.shape != (3,) or not np.isfinite(pos).all():
        raise ValueError(f"base position must be 3 finite numbers, got {pos.tolist()}")
    if quat.shape != (4,) or not np.isfinite(quat).all() or abs(np.linalg.norm(quat) - 1) > 1e-6:
        raise ValueError(f"base orientation must be a unit quaternion (x, y, z, w), got "
                         f"{quat.tolist()}")
    return tuple(float(v) for v in pos), tuple(float(v) for v in quat)


@dataclass(frozen=True)
class ArmSpec:
    """A fixed-base arm that carries the parallel-jaw hand.

    Args:
        name: a label.
        urdf: the arm's URDF.
        base_position: ``(3,)`` base position in F_S.
        base_orientation: ``(4,)`` scalar-last base orientation in F_S.
        ee_link: name of the end-effector link E (the link the TCP is attached to).
        tcp_position: ``(3,)`` TCP position in the frame of E.
        tcp_orientation: ``(4,)`` TCP orientation in the frame of E (hand z = approach).
        home: ``(n,)`` home configuration of the planned joints (radians).
        joints: names of the planned joints, ``None`` for every revolute joint of the URDF.
        held_joints: other movable joints and the position they are held at (e.g. the fingers).
        hand_links: links whose contacts are ignored inside the hand corridor (the hand and its
            fingers); :attr:`hand_urdf`'s links always count as hand links.
        hand_urdf: a hand URDF carried rigidly at ``hand_pose`` of E as collision geometry, for
            arms whose URDF has no hand; ``None`` when it does.
        hand_pose: ``(position (3,), quat (4,))`` of the carried hand's base link in E.
        hand_box: ``((3,), (3,))`` lower and upper corners of the hand's bounding box in the TCP
            frame (defines the hand corridor); ``None`` → the simulated hand's
            (:meth:`sbi_grasp.sim.hand.HandSpec.bounding_box` of :func:`~sbi_grasp.sim.hand.
            panda_hand`).
    """

    name: str
    urdf: Path
    base_position: tuple[float, float, float]
    base_orientation: tuple[float, float, float, float]
    ee_link: str
    tcp_position: tuple[float, float, float]
    tcp_orientation: tuple[float, float, float, float]
    home: tuple[float, ...]
    joints: tuple[str, ...] | None = None
    held_joints: Mapping[str, float] = field(default_factory=dict)
    hand_links: tuple[str, ...] = ()
    hand_urdf: Path | None = None
    hand_pose: tuple[tuple[float, float, float], tuple[float, float, float, float]] = (
        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    hand_box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "urdf", Path(self.urdf))
        if self.hand_box is None:
            box = panda_hand().bounding_box()
            object.__setattr__(self, "hand_box", (tuple(box[0]), tuple(box[1])))
        if self.hand_urdf is not None:
            object.__setattr__(self, "hand_urdf", Path(self.hand_urdf))
        pos, quat = _as_pose((self.base_position, self.base_orientation))
        object.__setattr__(self, "base_position", pos)
        object.__setattr__(self, "base_orientation", quat)
        tcp = np.asarray(self.tcp_position, float)
        if tcp.shape != (3,) or not np.isfinite(tcp).all():
            raise ValueError(f"tcp_position must be 3 finite numbers, got {self.tcp_position}")
        tq = np.asarray(self.tcp_orientation, float)
        if tq.shape != (4,) or abs(np.linalg.norm(tq) - 1) > 1e-6:
            raise ValueError(
                f"tcp_orientation must be a unit quaternion, got {self.tcp_orientation}")
        home = np.asarray(self.home, float)
        if home.ndim != 1 or len(home) == 0 or not np.isfinite(home).all():
            raise ValueError(f"home must be a non-empty vector of finite angles, got {self.home}")
        if self.joints is not None and len(self.joints) != len(home):
            raise ValueError(f"home has {len(home)} values for {len(self.joints)} joints")
        lo, hi = (np.asarray(c, float) for c in self.hand_box)
        if lo.shape != (3,) or hi.shape != (3,) or not (lo < hi).all():
            raise ValueError(f"hand_box must be (lower (3,), upper (3,)) with lower < upper, "
                             f"got {self.hand_box}")
        object.__setattr__(self, "held_joints", dict(self.held_joints))
        object.__setattr__(self, "home", tuple(float(v) for v in home))

    @property
    def T_ws_base(self) -> np.ndarray:
        """``(4, 4)`` pose of the arm's base in F_S."""
        return pose_matrix(self.base_position, self.base_orientation)

    @property
    def T_ee_tcp(self) -> np.ndarray:
        """``(4, 4)`` pose of the TCP in the end-effector link frame."""
        return pose_matrix(self.tcp_position, self.tcp_orientation)

    def with_base(self, base) -> ArmSpec:
        """The same arm at another base pose (``(4, 4)``, ``(pos, quat)`` or a position)."""
        pos, quat = _as_pose(base)
        return ArmSpec(**{**self.__dict__, "base_position": pos, "base_orientation": quat})


def _pybullet_data(*parts: str) -> Path:
    return Path(pybullet_data.getDataPath()).joinpath(*parts)


def panda_arm(base=DEFAULT_PANDA_BASE, urdf: str | Path | None = None) -> ArmSpec:
    """The Franka Emika Panda of ``pybullet_data`` with its hand (see the module docstring).

    Args:
        base: base pose in F_S: a ``(4, 4)`` matrix, ``(position, quat)`` or a position
            (orientation identity: the arm faces +x). Default :data:`DEFAULT_PANDA_BASE`.
        urdf: another Panda URDF with the same link and joint names.
    """
    pos, quat = _as_pose(base)
    path = Path(urdf) if urdf is not None else _pybullet_data("franka_panda", "panda.urdf")
    hand = panda_hand()
    return ArmSpec(
        name="panda", urdf=path, base_position=pos, base_orientation=quat, ee_link="panda_hand",
        tcp_position=hand.tcp_position, tcp_orientation=hand.tcp_orientation,
        home=(0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4),
        held_joints={"panda_finger_joint1": 0.04, "panda_finger_joint2": 0.04},
        hand_links=("panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_grasptarget"))


def kuka_iiwa(base=(-0.45, 0.15, 0.0), urdf: str | Path | None = None) -> ArmSpec:
    """The KUKA LBR iiwa of ``pybullet_data`` carrying the simulated hand at its flange.

    Args:
        base: base pose in F_S (as for :func:`panda_arm`); default 0.45 m behind the workspace on
            the floor plane z = 0.
        urdf: another iiwa URDF with the same link names.
    """
    pos, quat = _as_pose(base)
    path = Path(urdf) if urdf is not None else _pybullet_data("kuka_iiwa", "model.urdf")
    hand = panda_hand()
    T_ee_tcp = pose_matrix((0.0, 0.0, _KUKA_FLANGE), (0.0, 0.0, 0.0, 1.0)) @ hand.T_link_tcp
    box = hand.bounding_box()
    return ArmSpec(
        name="kuka_iiwa", urdf=path, base_position=pos, base_orientation=quat,
        ee_link="lbr_iiwa_link_7", tcp_position=tuple(float(v) for v in T_ee_tcp[:3, 3]),
        tcp_orientation=tuple(float(v) for v in matrix_to_quat(T_ee_tcp[:3, :3])),
        home=(0.0, 0.5, 0.0, -1.6, 0.0, 1.05, 0.0),
        hand_urdf=hand.urdf, hand_pose=((0.0, 0.0, _KUKA_FLANGE), (0.0, 0.0, 0.0, 1.0)),
        hand_box=(tuple(box[0]), tuple(box[1])))


class ArmWorld:
    """The arm, a nominal table and the observed cloud in a pybullet client of their own.

    Args:
        arm: the arm.
        margin: least distance (m) between a link and the table or the cloud.
        voxel: grid size (m) of the cloud downsampling.
        sphere_radius: radius (m) of the collision sphere of each cloud voxel.
        hand_table_tolerance: penetration (m) of a hand link into the table still accepted
            (grasps whose finger tips rest on the table).
        check_reach: verify at construction that a top-down grasp at the workspace centre
            (TCP at (0.15, 0.15, table + 0.10)) is reachable; raise ``ValueError`` otherwise.

    Raises:
        FileNotFoundError / RuntimeError: the arm's URDF is missing or pybullet cannot load it.
        ValueError: the spec does not match the URDF, or (``check_reach``) the base pose puts the
            workspace out of reach.
    """

    def __init__(self, arm: ArmSpec, *, margin: float = 0.01, voxel: float = 0.01,
                 sphere_radius: float = 0.005, hand_table_tolerance: float = 0.002,
                 check_reach: bool = True) -> None:
        if not isinstance(arm, ArmSpec):
            raise TypeError(f"arm must be an ArmSpec, got {type(arm).__name__}")
        for name, v in (("margin", margin), ("voxel", voxel), ("sphere_radius", sphere_radius),
                        ("hand_table_tolerance", hand_table_tolerance)):
            if not (math.isfinite(v) and v >= 0) or (name == "voxel" and v == 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {v}")
        self.arm = arm
        self.margin = float(margin)
        self.voxel = float(voxel)
        self.sphere_radius = float(sphere_radius)
        self.hand_table_tolerance = float(hand_table_tolerance)
        self.world = World()
        try:
            self._load()
        except Exception:
            self.world.close()
            raise
        self.cloud_body: int | None = None
        self.boxes: list[int] = []
        self.cloud_centres = np.zeros((0, 3))
        self.corridor: np.ndarray | None = None
        if check_reach:
            self._check_reach()

    # ------------------------------------------------------------------ loading

    def _load(self) -> None:
        arm, p = self.arm, self.world.p
        try:
            self.body = self.world.load_urdf(arm.urdf, arm.base_position, arm.base_orientation,
                                             fixed=True)
        except (FileNotFoundError, RuntimeError) as err:
            raise type(err)(f"arm {arm.name!r}: cannot load its URDF: {err}") from err
        infos = [p.getJointInfo(self.body, j) for j in range(p.getNumJoints(self.body))]
        if not infos:
            raise ValueError(f"arm URDF {arm.urdf} has no joints")
        link_index = {info[12].decode(): info[0] for info in infos}
        joint_index = {info[1].decode(): info[0] for info in infos}
        if arm.ee_link not in link_index:
            raise ValueError(f"arm URDF {arm.urdf} has no link {arm.ee_link!r} "
                             f"(links: {sorted(link_index)})")
        self.ee_index = link_index[arm.ee_link]
        movable = [info for info in infos if info[2] != pybullet.JOINT_FIXED]
        self.dof_indices = [info[0] for info in movable]
        names = (arm.joints if arm.joints is not None else
                 tuple(info[1].decode() for info in movable if info[2] == pybullet.JOINT_REVOLUTE))
        missing = [n for n in (*names, *arm.held_joints) if n not in joint_index]
        if missing:
            raise ValueError(f"arm URDF {arm.urdf} has no joints {missing}")
        if len(names) != len(arm.home):
            raise ValueError(f"arm {arm.name!r}: home has {len(arm.home)} values for "
                             f"{len(names)} joints {names}")
        self.joint_names = tuple(names)
        self.joint_indices = [joint_index[n] for n in names]
        self.held = {joint_index[n]: float(v) for n, v in arm.held_joints.items()}
        free = set(self.dof_indices) - set(self.joint_indices) - set(self.held)
        if free:
            raise ValueError(f"arm {arm.name!r}: movable joints {sorted(free)} are neither planned "
                             "nor held")
        lower, upper = [], []
        for j in self.joint_indices:
            lo, hi = infos[j][8], infos[j][9]
            if not lo < hi:
                raise ValueError(f"joint {infos[j][1].decode()} has no finite limits in the URDF")
            lower.append(lo)
            upper.append(hi)
        self.lower = np.array(lower)
        self.upper = np.array(upper)
        self.home = np.array(arm.home)
        if not self.within_limits(self.home):
            raise ValueError(f"arm {arm.name!r}: home {self.home.round(3).tolist()} is outside the "
                             f"joint limits {self.lower.round(3).tolist()} … "
                             f"{self.upper.round(3).tolist()}")
        self.n = len(self.joint_indices)
        self.parent = {info[0]: info[16] for info in infos}
        self.hand_body: int | None = None
        hand_links = set(link_index[n] for n in arm.hand_links if n in link_index)
        if arm.hand_urdf is not None:
            try:
                self.hand_body = self.world.load_urdf(arm.hand_urdf, fixed=True)
            except (FileNotFoundError, RuntimeError) as err:
                raise type(err)(f"arm {arm.name!r}: cannot load its hand: {err}") from err
            self.T_ee_hand = pose_matrix(*arm.hand_pose)
            self._T_hand_com = _com_offset(p, self.hand_body)
        self.hand_links = hand_links
        self.table_body = self._add_table()
        self.T_ee_tcp = arm.T_ee_tcp
        self.T_tcp_ee = pose_inverse(self.T_ee_tcp)
        self.set_config(self.home)
        self.self_pairs = self._self_collision_pairs()

    def _add_table(self) -> int:
        from sbi_grasp.sim.scene import TABLE_HALF_EXTENTS

        p = self.world.p
        half = list(TABLE_HALF_EXTENTS)
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        centre = [WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT - half[2]]
        return p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape, basePosition=centre)

    def _self_collision_pairs(self) -> list[tuple[int, int]]:
        """Link pairs checked for self-collision: not adjacent, apart at home."""
        p = self.world.p
        links = list(range(-1, p.getNumJoints(self.body)))
        pairs = []
        for a in links:
            for b in links:
                if b <= a or self.parent.get(b) == a or self.parent.get(a) == b:
                    continue
                if a in self.hand_links and b in self.hand_links:
                    continue
                if p.getClosestPoints(self.body, self.body, 0.0, linkIndexA=a, linkIndexB=b):
                    continue
                pairs.append((a, b))
        return pairs

    def _check_reach(self) -> None:
        from sbi_grasp.reach.ik import solve_ik

        centre = (WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT + 0.10)
        h = np.array([*centre, *TOP_DOWN])
        result = solve_ik(self, h, restarts=8, seed=0, check_collisions=False)
        if not result.reachable:
            raise ValueError(
                f"arm {self.arm.name!r} at base {self.arm.base_position} (orientation "
                f"{self.arm.base_orientation}) cannot reach a top-down grasp at the workspace "
                f"centre {centre}: the base pose puts the workspace out of reach "
                f"(best IK error {result.position_error * 1000:.1f} mm, "
                f"{math.degrees(result.angle_error):.1f}°)")

    # ------------------------------------------------------------------ state

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether ``q: (n,)`` lies inside the URDF joint limits."""
        q = np.asarray(q, float)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def set_config(self, q: np.ndarray) -> None:
        """Put the planned joints at ``q: (n,)`` (held joints at their values)."""
        p = self.world.p
        for j, v in zip(self.joint_indices, np.asarray(q, float), strict=True):
            p.resetJointState(self.body, j, float(v))
        for j, v in self.held.items():
            p.resetJointState(self.body, j, v)
        if self.hand_body is not None:
            T = self.ee_pose() @ self.T_ee_hand @ self._T_hand_com
            p.resetBasePositionAndOrientation(self.hand_body, T[:3, 3].tolist(),
                                              matrix_to_quat(T[:3, :3]).tolist())

    def config(self) -> np.ndarray:
        """Current positions ``(n,)`` of the planned joints."""
        return np.array([self.world.p.getJointState(self.body, j)[0] for j in self.joint_indices])

    def ee_pose(self) -> np.ndarray:
        """``(4, 4)`` pose of the end-effector link frame in F_S at the current configuration."""
        state = self.world.p.getLinkState(self.body, self.ee_index, computeForwardKinematics=True)
        return pose_matrix(state[4], state[5])

    def tcp_pose(self, q: np.ndarray | None = None) -> np.ndarray:
        """``(4, 4)`` TCP pose in F_S by forward kinematics at ``q: (n,)`` (current if None)."""
        if q is not None:
            self.set_config(q)
        return self.ee_pose() @ self.T_ee_tcp

    def ee_target(self, T_ws_tcp: np.ndarray) -> np.ndarray:
        """``(4, 4)`` end-effector pose that puts the TCP at ``T_ws_tcp``."""
        return T_ws_tcp @ self.T_tcp_ee

    # ------------------------------------------------------------------ obstacles

    def set_points(self, points: np.ndarray | None) -> None:
        """Replace the observed cloud ``points: (N, 3)`` (F_S) in the collision world."""
        p = self.world.p
        if self.cloud_body is not None:
            p.removeBody(self.cloud_body)
            self.cloud_body = None
        self.cloud_centres = np.zeros((0, 3))
        if points is None or len(points) == 0:
            return
        centres = voxel_downsample(points, self.voxel)
        n = len(centres)
        shape = p.createCollisionShapeArray(
            shapeTypes=[p.GEOM_SPHERE] * n, radii=[self.sphere_radius] * n,
            collisionFramePositions=centres.tolist())
        self.cloud_body = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape)
        self.cloud_centres = centres

    def add_box(self, half_extents: Sequence[float], position: Sequence[float],
                orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> int:
        """Add a static box obstacle (F_S) checked like the cloud; returns its body id."""
        half = np.asarray(half_extents, float)
        if half.shape != (3,) or not (half > 0).all():
            raise ValueError(f"half_extents must be 3 positive numbers, got {half_extents}")
        p = self.world.p
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist())
        body = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                 basePosition=list(position), baseOrientation=list(orientation))
        self.boxes.append(body)
        return body

    def clear_boxes(self) -> None:
        """Remove the boxes added by :meth:`add_box`."""
        for body in self.boxes:
            self.world.p.removeBody(body)
        self.boxes = []

    def set_corridor(self, T_ws_tcp: np.ndarray | None, distance: float = 0.05,
                     pad: float = 0.01) -> None:
        """Set the hand corridor of a grasp (``None`` clears it).

        The corridor is the hand's box (``ArmSpec.hand_box``, padded by ``pad``) swept from the
        pregrasp (``distance`` back along the approach axis) to the grasp, in the TCP frame.
        """
        if T_ws_tcp is None:
            self.corridor = None
            return
        lo = np.asarray(self.arm.hand_box[0], float) - pad
        hi = np.asarray(self.arm.hand_box[1], float) + pad
        lo[2] -= distance
        self._corridor_inv = pose_inverse(np.asarray(T_ws_tcp, float))
        self.corridor = np.stack([lo, hi])

    def corridor_state(self) -> tuple:
        """The current corridor, for :meth:`restore_corridor`."""
        return self.corridor, getattr(self, "_corridor_inv", None)

    def restore_corridor(self, state: tuple) -> None:
        self.corridor, self._corridor_inv = state

    def _in_corridor(self, point: Sequence[float]) -> bool:
        if self.corridor is None:
            return False
        local = self._corridor_inv[:3, :3] @ np.asarray(point) + self._corridor_inv[:3, 3]
        return bool(np.all(local >= self.corridor[0]) and np.all(local <= self.corridor[1]))

    def contacts(self, q: np.ndarray | None = None, margin: float | None = None
                 ) -> list[tuple[str, int, float]]:
        """Collisions at ``q: (n,)`` (current if None): ``(obstacle, link, distance)`` triples.

        ``obstacle`` is ``"table"``, ``"cloud"``, ``"box"`` or ``"self"``; contacts of hand links
        with the cloud inside the hand corridor are left out, and hand links may touch the table
        (up to ``hand_table_tolerance`` of penetration) but not dive into it (see the module
        docstring). ``link`` is the arm's link index (−2 for a carried hand body).
        """
        if q is not None:
            self.set_config(q)
        p = self.world.p
        margin = self.margin if margin is None else margin
        found = []
        obstacles = [("table", self.table_body)] + [("box", b) for b in self.boxes]
        if self.cloud_body is not None:
            obstacles.append(("cloud", self.cloud_body))
        movers = [(self.body, None)]
        if self.hand_body is not None:
            movers.append((self.hand_body, "hand"))
        for label, obstacle in obstacles:
            for mover, kind in movers:
                for pt in p.getClosestPoints(mover, obstacle, margin):
                    link = pt[3]
                    if mover == self.body and link == -1:
                        continue  # the fixed base may stand on the table
                    hand = kind == "hand" or link in self.hand_links
                    if label == "table" and hand:
                        hit = pt[8] < -self.hand_table_tolerance
                    else:
                        hit = pt[8] < margin and not (hand and self._in_corridor(pt[6]))
                    if hit:
                        found.append((label, link if kind is None else -2, float(pt[8])))
        for a, b in self.self_pairs:
            pts = p.getClosestPoints(self.body, self.body, 0.0, linkIndexA=a, linkIndexB=b)
            if any(pt[8] < 0.0 for pt in pts):
                found.append(("self", a, min(pt[8] for pt in pts)))
        return found

    def in_collision(self, q: np.ndarray | None = None) -> bool:
        """Whether ``q: (n,)`` (current if None) collides (see :meth:`contacts`)."""
        return bool(self.contacts(q))

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        if getattr(self, "world", None) is not None:
            self.world.close()
            self.world = None

    def __enter__(self) -> ArmWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _com_offset(p, body: int) -> np.ndarray:
    """``(4, 4)`` pose of a body's base inertial frame in its base link frame."""
    info = p.getDynamicsInfo(body, -1)
    return pose_matrix(info[3], info[4])
