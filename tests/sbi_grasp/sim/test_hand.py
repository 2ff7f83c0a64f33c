"""The default hand is VGN's Panda hand: its link boxes, inner gap and finger depth."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pybullet_data
import pytest
import trimesh

from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN
from sbi_grasp.sim.gripper import REASONS, GraspSimulator
from sbi_grasp.sim.hand import PANDA_TCP_Z, panda_hand, shipped_hand_urdf
from sbi_grasp.sim.world import World

VGN_HAND = Path("/work/shared/assets/vgn/panda/hand.urdf")
PANDA_MESHES = Path(pybullet_data.getDataPath()) / "franka_panda" / "meshes" / "collision"
# The bar for "the same hand": every face of every link box within 1 mm.
FAITHFUL = 1e-3
# pybullet grows a mesh's convex hull by a collision margin of 1 mm.
MARGIN = 1e-3


@pytest.fixture(autouse=True)
def _default_hand(monkeypatch):
    monkeypatch.delenv("SBI_GRASP_HAND", raising=False)


def _inner_gap(boxes: np.ndarray) -> float:
    return float(boxes[1, 0, 1] - boxes[2, 1, 1])


def _finger_depth(boxes: np.ndarray) -> float:
    """How far the finger tips reach beyond the palm along the approach axis."""
    return float(min(boxes[1, 1, 2], boxes[2, 1, 2]) - boxes[0, 1, 2])


@pytest.mark.skipif(not VGN_HAND.is_file(), reason=f"VGN hand not available at {VGN_HAND}")
def test_default_hand_matches_vgn_panda_hand_within_a_millimetre():
    ours, vgn = panda_hand(), panda_hand(VGN_HAND)
    assert ours.urdf == shipped_hand_urdf()
    np.testing.assert_allclose(ours.T_link_tcp, vgn.T_link_tcp)
    a, b = ours.link_boxes(), vgn.link_boxes()
    assert a.shape == b.shape == (3, 2, 3)  # palm, left finger, right finger
    np.testing.assert_allclose(a, b, atol=FAITHFUL)
    assert _inner_gap(a) == pytest.approx(_inner_gap(b), abs=FAITHFUL)
    assert _finger_depth(a) == pytest.approx(_finger_depth(b), abs=FAITHFUL)
    # half closed, the fingers still agree
    np.testing.assert_allclose(ours.link_boxes(0.04), vgn.link_boxes(0.04), atol=FAITHFUL)


def _hull_bounds(name: str) -> np.ndarray:
    text = (PANDA_MESHES / name).read_text().splitlines()
    v = np.array([[float(t) for t in line.split()[1:4]] for line in text if line.startswith("v ")])
    return trimesh.convex.convex_hull(v).bounds


def test_default_hand_boxes_are_the_panda_meshes_grown_by_the_margin():
    # Independent of VGN's folder: pybullet_data ships the same collision meshes.
    boxes = panda_hand().link_boxes() + [0.0, 0.0, PANDA_TCP_Z]  # back to the link frame
    palm = _hull_bounds("hand.obj")
    np.testing.assert_allclose(boxes[0], palm + [[-MARGIN] * 3, [MARGIN] * 3], atol=2e-4)
    finger = _hull_bounds("finger.obj") + [0.0, 0.04, 0.0584]  # left finger, fully open
    np.testing.assert_allclose(boxes[1], finger + [[-MARGIN] * 3, [MARGIN] * 3], atol=2e-4)
    # the right finger is the left one turned half a turn about z
    np.testing.assert_allclose(boxes[2], np.sort(boxes[1] * [-1, -1, 1], axis=0), atol=2e-4)


def test_link_boxes_are_tight_around_the_box_primitives():
    # The measurement against the URDF's own numbers: boxes collide at their faces, so each
    # link's measured box is the union of its primitives.
    root = ET.parse(shipped_hand_urdf()).getroot()
    measured = panda_hand().link_boxes() + [0.0, 0.0, PANDA_TCP_Z]
    offsets = {"hand": np.zeros(3), "finger_left": np.array([0.0, 0.04, 0.0584]),
                "finger_right": np.array([0.0, -0.04, 0.0584])}
    for k, link in enumerate(root.findall("link")):
        lo, hi = [], []
        for c in link.findall("collision"):
            centre = np.array([float(v) for v in c.find("origin").get("xyz").split()])
            size = np.array([float(v) for v in c.find("geometry/box").get("size").split()])
            lo.append(centre - size / 2)
            hi.append(centre + size / 2)
        union = np.stack([np.min(lo, 0), np.max(hi, 0)]) + offsets[link.get("name")]
        np.testing.assert_allclose(measured[k], union, atol=1e-6)
    assert len(root.findall("link/collision")) > 3  # layered, not one box per link


def _block(world: World, width: float) -> int:
    p = world.p
    table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.25, 0.25, 0.025])
    p.createMultiBody(0.0, table, basePosition=[0.15, 0.15, TABLE_HEIGHT - 0.025])
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.01, width / 2, 0.04])
    return p.createMultiBody(0.1, shape, basePosition=[0.15, 0.15, TABLE_HEIGHT + 0.04])


@pytest.mark.parametrize(("width", "fits"), [(0.0765, True), (0.0790, False)])
def test_the_simulated_hand_has_the_panda_inner_gap(width, fits):
    # VGN's open fingers are 0.0777 m apart at the pads (not the 0.08 m of the joint travel):
    # a 7.9 cm block is hit on the way down, a 7.65 cm one passes between the pads.
    with World() as world:
        block = _block(world, width)
        sim = GraspSimulator(world)
        h = np.array([[0.15, 0.15, TABLE_HEIGHT + 0.08 - 0.02, *TOP_DOWN]])
        reason = REASONS[sim.execute(h, [block], finger_force=20.0, lateral_friction=1.0,
                                     spinning_friction=0.002).reason[0]]
    assert reason.startswith("collision") != fits, reason


def test_shipped_urdf_is_what_fit_boxes_writes():
    # The URDF is generated: rerunning its script with the default tolerance reproduces it.
    import importlib.util

    script = shipped_hand_urdf().with_name("fit_boxes.py")
    spec = importlib.util.spec_from_file_location("fit_boxes", script)
    fit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fit)
    assert fit.urdf(0.002) == shipped_hand_urdf().read_text()
