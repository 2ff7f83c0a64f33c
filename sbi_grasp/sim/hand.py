"""The parallel-jaw hand: its URDF, its dimensions, and its geometry in the TCP frame.

One hand spec serves everything that needs the hand's shape: the grasp simulator
(:mod:`sbi_grasp.sim.gripper`) loads :attr:`HandSpec.urdf`, the planning-time collision check
(:mod:`sbi_grasp.collision`) sweeps :meth:`HandSpec.link_boxes`, and the arms of
:mod:`sbi_grasp.reach` carry the hand at :attr:`HandSpec.T_link_tcp` and keep its
:meth:`HandSpec.bounding_box` clear on the approach.

Frames. The URDF's base link frame L sits at the flange, +z is the approach axis and the fingers
open along ±y. The tool centre point (TCP), the centre between the finger pads, lies at
``T_L_TCP``: for the Panda hand (VGN's layout) the finger joints are at z = 0.0584, the fingers
0.0538 m long (tips at z = 0.1122), and the TCP half the 0.05 m finger depth behind the tips, at
z = :data:`PANDA_TCP_Z` = 0.0872.

The default hand (``sbi_grasp/assets/hand/hand.urdf``) is VGN's Panda hand built from box
primitives: horizontal layers fitted to the collision shape pybullet gives VGN's meshes (their
convex hulls grown by a 1 mm margin; ``fit_boxes.py`` next to the URDF writes it). The bounding
boxes of its links in the TCP frame match those of VGN's ``panda/hand.urdf`` to 0.1 mm; the
inner gap of the open fingers is 0.0777 m (the pads' hull sits 0.1 mm inside the joint travel,
plus the margin), the finger tips stand 0.0463 m below the palm.
"""

from __future__ import annotations

import functools
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from sbi_grasp.geometry import matrix_to_quat, pose_matrix

__all__ = [
    "HAND_ENV_VAR",
    "PANDA_FINGER_JOINT_Z",
    "PANDA_FINGER_LENGTH",
    "PANDA_TCP_Z",
    "PANDA_INNER_GAP",
    "HandSpec",
    "panda_hand",
    "shipped_hand_urdf",
]

#: Environment variable naming a hand URDF in VGN's layout, used by :func:`panda_hand`.
HAND_ENV_VAR = "SBI_GRASP_HAND"
#: Height of the Panda hand's finger joints in its link frame.
PANDA_FINGER_JOINT_Z = 0.0584
#: Length of the Panda fingers along the approach axis (tips at z = 0.1122).
PANDA_FINGER_LENGTH = 0.0538
_MAX_OPENING = 0.08
_FINGER_DEPTH = 0.05
#: Inner gap of the open Panda hand's finger pads (the module notes).
PANDA_INNER_GAP = 0.0777
#: TCP along z of the Panda hand's link frame: the finger tips minus half the finger depth.
PANDA_TCP_Z = PANDA_FINGER_JOINT_Z + PANDA_FINGER_LENGTH - _FINGER_DEPTH / 2


@dataclass(frozen=True)
class HandSpec:
    """A parallel-jaw hand: its URDF and the numbers the grasp protocol needs.

    Args:
        urdf: path to the hand's URDF (base link = the palm, two prismatic finger joints whose
            positions are each half the opening).
        finger_joints: names of the two finger joints.
        finger_joint_indices: their pybullet joint indices (checked against the names on load).
        max_opening: largest distance between the finger joints' travel limits in metres.
        finger_depth: length of the finger pads along the approach axis in metres.
        tcp_position: ``(3,)`` TCP position in the URDF base link frame.
        tcp_orientation: ``(4,)`` scalar-last rotation of the TCP frame in the link frame.
    """

    urdf: Path
    finger_joints: tuple[str, str]
    finger_joint_indices: tuple[int, int]
    max_opening: float = _MAX_OPENING
    finger_depth: float = _FINGER_DEPTH
    tcp_position: tuple[float, float, float] = (0.0, 0.0, PANDA_TCP_Z)
    tcp_orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "urdf", Path(self.urdf))
        if len(self.finger_joints) != 2 or len(set(self.finger_joints)) != 2:
            raise ValueError(f"a hand needs two distinct finger joints, got {self.finger_joints}")
        if len(self.finger_joint_indices) != 2 or len(set(self.finger_joint_indices)) != 2:
            raise ValueError(
                f"a hand needs two distinct finger joint indices, got {self.finger_joint_indices}")
        if not (math.isfinite(self.max_opening) and self.max_opening > 0):
            raise ValueError(f"max_opening must be positive, got {self.max_opening}")
        if not (math.isfinite(self.finger_depth) and self.finger_depth > 0):
            raise ValueError(f"finger_depth must be positive, got {self.finger_depth}")
        if len(self.tcp_position) != 3 or not np.isfinite(self.tcp_position).all():
            raise ValueError(f"tcp_position must be 3 finite numbers, got {self.tcp_position}")
        if len(self.tcp_orientation) != 4 or abs(np.linalg.norm(self.tcp_orientation) - 1) > 1e-6:
            raise ValueError("tcp_orientation must be a unit quaternion (x, y, z, w), "
                             f"got {self.tcp_orientation}")

    @property
    def T_link_tcp(self) -> np.ndarray:
        """``(4, 4)`` pose of the TCP in the URDF base link frame."""
        return pose_matrix(self.tcp_position, self.tcp_orientation)

    def link_boxes(self, opening: float | None = None) -> np.ndarray:
        """``(K, 2, 3)`` boxes (min, max) around the collision shape of each link, TCP frame.

        Measured in a pybullet client of their own: the support of each link (palm first, then
        the links in joint order) along ±x, ±y, ±z of the TCP frame, probed with large plates,
        so each box is tight around the shape pybullet collides with (collision margins of
        meshes included), unlike ``getAABB``, which pads.

        Args:
            opening: finger opening in metres; ``None`` → fully open.
        """
        opening = self.max_opening if opening is None else float(opening)
        if not 0 <= opening <= self.max_opening:
            raise ValueError(f"opening {opening} outside [0, {self.max_opening}]")
        return _measure_link_boxes(self, opening, _mtime(self.urdf)).copy()

    def bounding_box(self, opening: float | None = None) -> np.ndarray:
        """``(2, 3)`` box (min, max) around the whole hand in the TCP frame."""
        boxes = self.link_boxes(opening)
        return np.stack([boxes[:, 0].min(0), boxes[:, 1].max(0)])


def _mtime(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except OSError as err:
        raise FileNotFoundError(f"hand URDF not found: {path}") from err


@functools.lru_cache(maxsize=16)
def _measure_link_boxes(hand: HandSpec, opening: float, _mtime_ns: int) -> np.ndarray:
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

    p = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        body = p.loadURDF(str(hand.urdf), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0],
                          useFixedBase=True)
        for j in hand.finger_joint_indices:
            p.resetJointState(body, j, opening / 2)
        T = hand.T_link_tcp
        quat = matrix_to_quat(T[:3, :3]).tolist()
        far, half = 0.5, 0.001
        boxes = []
        for link in [-1, *range(p.getNumJoints(body))]:
            box = np.empty((2, 3))
            for axis in range(3):
                extents = [1.0, 1.0, 1.0]
                extents[axis] = half
                plate = p.createCollisionShape(p.GEOM_BOX, halfExtents=extents)
                for side, sign in enumerate((-1.0, 1.0)):
                    centre = T[:3, 3] + sign * far * T[:3, axis]
                    probe = p.createMultiBody(0.0, plate, basePosition=centre.tolist(),
                                              baseOrientation=quat)
                    hits = p.getClosestPoints(probe, body, 2 * far, linkIndexB=link)
                    p.removeBody(probe)
                    if not hits:
                        raise ValueError(f"hand URDF {hand.urdf}: link {link} has no collision "
                                         "shape")
                    box[side, axis] = sign * (far - half - min(c[8] for c in hits))
            boxes.append(box)
        return np.array(boxes)
    finally:
        p.disconnect()


def shipped_hand_urdf() -> Path:
    """Path of the default hand's URDF inside the installed package."""
    ref = resources.files("sbi_grasp").joinpath("assets", "hand", "hand.urdf")
    path = Path(str(ref))
    if not path.is_file():
        raise FileNotFoundError(f"the shipped hand URDF is missing from the installation: {ref}")
    return path


def _prismatic_joints(urdf: Path) -> tuple[tuple[str, str], tuple[int, int]]:
    """Names and pybullet indices of the two prismatic joints of a flat hand URDF."""
    try:
        root = ET.parse(urdf).getroot()
    except ET.ParseError as err:
        raise ValueError(f"hand URDF {urdf} is not valid XML: {err}") from err
    joints = root.findall("joint")
    found = [(j.get("name"), i) for i, j in enumerate(joints) if j.get("type") == "prismatic"]
    if len(found) != 2:
        raise ValueError(f"hand URDF {urdf} must have exactly two prismatic finger joints, "
                         f"found {len(found)}")
    (n0, i0), (n1, i1) = found
    return (n0, n1), (i0, i1)


def panda_hand(path: str | Path | None = None) -> HandSpec:
    """The Panda hand with VGN's dimensions (opening 0.08 m, finger depth 0.05 m).

    Args:
        path: a hand URDF in VGN's layout (``panda/hand.urdf``). ``None`` reads the environment
            variable ``SBI_GRASP_HAND`` and, when it is unset or empty, uses the box-primitive
            Panda hand shipped in ``sbi_grasp/assets/hand/``.

    Returns:
        The hand's :class:`HandSpec`; the TCP is half the finger depth behind the finger tips.
    """
    if path is None:
        path = os.environ.get(HAND_ENV_VAR) or None
        if path is None:
            path = shipped_hand_urdf()
        elif not Path(path).is_file():
            raise FileNotFoundError(f"{HAND_ENV_VAR}={path!r} does not name a hand URDF")
    if not isinstance(path, str | Path):
        raise TypeError(f"hand path must be a str or Path, got {type(path).__name__}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"hand URDF not found: {path}")
    names, indices = _prismatic_joints(path)
    return HandSpec(urdf=path, finger_joints=names, finger_joint_indices=indices)
