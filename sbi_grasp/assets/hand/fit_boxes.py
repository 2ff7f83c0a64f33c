"""Fit the box primitives of ``hand.urdf`` to the collision shape of the Panda hand.

Run: ``.venv/bin/python sbi_grasp/assets/hand/fit_boxes.py [--tolerance 0.002] > hand.urdf``.

Pybullet collides a mesh of a moving body as the convex hull of its vertices, grown by a
collision margin of 1 mm (measured: the support of VGN's hand in every axis direction lies 1 mm
beyond the hull's). The meshes are ``franka_panda/meshes/collision/{hand,finger}.obj`` of
``pybullet_data``, the same files as VGN's ``panda/meshes/collision``. Each hull is cut into
horizontal layers (z of its own link frame). A layer becomes the box around its cross-sections,
grown by the margin in x and y (and below the lowest and above the highest layer); it grows
while each of its four sides (±x, ±y) stays within ``tolerance`` of the hull's face it stands
for (``PAD_TOLERANCE`` on the fingers' closing side, where the pads hold things): a side that
moves by ``d`` across a layer of thickness ``t`` leaves a step ``d·t / hypot(d, t)`` away from
that face. The boxes enclose pybullet's shape and the per-link bounding boxes equal pybullet's;
within a cross-section a box fills the rounded corners of the outline. Box primitives in
pybullet keep their margin inside, so a box collides at its faces.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pybullet_data
import trimesh

MARGIN = 0.001
#: Tolerance on the fingers' inner (closing) side, where the pads touch what they hold.
PAD_TOLERANCE = 0.0005
FINGER_JOINT_Z = 0.0584
FINGER_TRAVEL = 0.04


def hull(path: Path) -> trimesh.Trimesh:
    vertices = [[float(t) for t in line.split()[1:4]]
                for line in path.read_text().splitlines() if line.startswith("v ")]
    return trimesh.convex.convex_hull(np.asarray(vertices))


def layers(shape: trimesh.Trimesh, tolerance: float | tuple[float, float, float, float],
           step: float = 2.5e-4) -> list[np.ndarray]:
    """Boxes ``(2, 3)`` (min, max) of the layers of ``shape`` (see the module docstring).

    ``tolerance`` is one number or one per side, in the order (−x, +x, −y, +y).
    """
    tolerance = np.broadcast_to(np.asarray(tolerance, dtype=float), (4,))
    z_lo, z_hi = shape.bounds[:, 2]
    zs = np.linspace(z_lo, z_hi, max(3, int(np.ceil((z_hi - z_lo) / step)) + 1))
    sides = []  # (x-, x+, y-, y+) of each cross-section
    for z in np.clip(zs, z_lo + 1e-6, z_hi - 1e-6):
        section = shape.section(plane_origin=[0.0, 0.0, z], plane_normal=[0.0, 0.0, 1.0])
        b = section.bounds
        sides.append([b[0, 0], b[1, 0], b[0, 1], b[1, 1]])
    sides = np.asarray(sides)

    def box(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        chunk = sides[a:b + 1]
        return (np.array([chunk[:, 0].min(), chunk[:, 2].min(), zs[a]]),
                np.array([chunk[:, 1].max(), chunk[:, 3].max(), zs[b]]))

    boxes, start = [], 0
    while start < len(zs) - 1:
        end = start + 1
        while end + 1 < len(zs):
            chunk = sides[start:end + 2]
            change = chunk.max(0) - chunk.min(0)  # how far each side moves inside the layer
            thick = zs[end + 1] - zs[start]
            if (change * thick / np.hypot(change, thick) > tolerance).any():
                break
            end += 1
        lo, hi = box(start, end)
        boxes.append(np.array([lo - [MARGIN, MARGIN, 0.0], hi + [MARGIN, MARGIN, 0.0]]))
        start = end
    boxes[0][0, 2] -= MARGIN
    boxes[-1][1, 2] += MARGIN
    return boxes


def _box_xml(box: np.ndarray, indent: str) -> str:
    centre, size = box.mean(0), box[1] - box[0]
    c = " ".join(f"{v:.5f}" for v in centre)
    s = " ".join(f"{v:.5f}" for v in size)
    return (f'{indent}<collision>\n{indent}  <origin rpy="0 0 0" xyz="{c}"/>\n'
            f'{indent}  <geometry><box size="{s}"/></geometry>\n{indent}</collision>\n'
            f'{indent}<visual>\n{indent}  <origin rpy="0 0 0" xyz="{c}"/>\n'
            f'{indent}  <geometry><box size="{s}"/></geometry>\n'
            f'{indent}  <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>\n'
            f'{indent}</visual>\n')


def _finger_xml(name: str, joint: str, boxes: list[np.ndarray], sign: int) -> str:
    mirrored = [np.sort(b * np.array([sign, sign, 1.0]), axis=0) for b in boxes]
    body = "".join(_box_xml(b, "    ") for b in mirrored)
    mimic = '\n    <mimic joint="finger_joint_left"/>' if sign < 0 else ""
    return f"""
  <joint name="{joint}" type="prismatic">
    <parent link="hand"/>
    <child link="{name}"/>
    <origin rpy="0 0 0" xyz="0 0 {FINGER_JOINT_Z}"/>
    <axis xyz="0 {sign} 0"/>
    <limit effort="20" lower="0.0" upper="{FINGER_TRAVEL}" velocity="0.2"/>{mimic}
  </joint>

  <link name="{name}">
    <contact>
      <friction_anchor/>
      <stiffness value="30000.0"/>
      <damping value="1000.0"/>
      <spinning_friction value="0.1"/>
      <lateral_friction value="1.0"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 {0.01 * sign} 0.02"/>
      <mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
{body}  </link>
"""


def urdf(tolerance: float) -> str:
    root = Path(pybullet_data.getDataPath()) / "franka_panda" / "meshes" / "collision"
    palm = layers(hull(root / "hand.obj"), tolerance)
    # The pads' side (−y of the left finger) is where objects are held: tighter there.
    finger = layers(hull(root / "finger.obj"), (tolerance, tolerance, PAD_TOLERANCE, tolerance))
    palm_xml = "".join(_box_xml(b, "    ") for b in palm)
    return f"""<?xml version="1.0" ?>
<!--
  The Panda hand of VGN's benchmark as box primitives, written by fit_boxes.py (next to this
  file) with tolerance {tolerance} m ({PAD_TOLERANCE} m on the pads' side): horizontal layers of
  the convex hulls of pybullet_data's franka_panda/meshes/collision/hand.obj and finger.obj,
  grown by pybullet's 1 mm collision margin. Link frame at the flange, approach axis +z,
  fingers opening along +/-y; finger joints at z = {FINGER_JOINT_Z}, travel 0..{FINGER_TRAVEL} m
  each. Masses, inertias, joint limits and contact parameters are those of VGN's
  panda/hand.urdf; the base inertial frame sits at z = 0.04.
  The fingers mimic each other; pybullet ignores <mimic>, the simulator adds a gear constraint.
-->
<robot name="sbi_grasp_hand">

  <link name="hand">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.04"/>
      <mass value="0.81"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
{palm_xml}  </link>
{_finger_xml("finger_left", "finger_joint_left", finger, 1)}{_finger_xml(
        "finger_right", "finger_joint_right", finger, -1)}
</robot>
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tolerance", type=float, default=0.002,
                    help="largest excess (m) of a box over the shape it covers")
    print(urdf(ap.parse_args().tolerance), end="")


if __name__ == "__main__":
    main()
