"""Benchmark dynamics of grasp execution: VGN's contact parameters and its contact rule."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN
from sbi_grasp.sim import gripper as gr
from sbi_grasp.sim.assets import object_set
from sbi_grasp.sim.gripper import REASONS, GraspSimulator
from sbi_grasp.sim.scene import VGN_DYNAMICS, build_scene
from sbi_grasp.sim.world import World

VGN = Path("/work/shared/assets/vgn")
BOX_XY = (0.15, 0.15)
BOX_HALF = (0.025, 0.025, 0.05)
BOX_TOP = TABLE_HEIGHT + 2 * BOX_HALF[2]


@pytest.fixture(autouse=True)
def _default_hand_is_the_shipped_one(monkeypatch):
    monkeypatch.delenv(gr.HAND_ENV_VAR, raising=False)


def _friction(world, body, link=-1):
    info = world.p.getDynamicsInfo(body, link)
    return info[1], info[7]  # lateral, spinning


def test_vgn_dynamics_give_a_finger_object_friction_pair_of_one():
    with World() as world:
        scene = build_scene(world, object_set(None, "test"), np.random.default_rng(4),
                            n_objects=2, placement_attempts=50)
        latent = scene.latent
        assert not 0.99 < latent.lateral_friction < 1.01  # the prior's μ is not VGN's 1.0
        kwargs = scene.use_dynamics("vgn")
        assert kwargs == {"finger_force": 20.0, "lateral_friction": 1.0,
                          "spinning_friction": 0.1}
        sim = GraspSimulator(world)
        far = np.array([[0.02, 0.02, 0.2, *TOP_DOWN]])  # in empty space: decided kinematically
        sim.execute(far, scene.object_ids, **kwargs)
        fingers = [_friction(world, sim.body, j) for j in sim.hand.finger_joint_indices]
        for body in scene.object_ids:
            mu_o, gamma_o = _friction(world, body)
            assert (mu_o, gamma_o) == (1.0, 0.0)
            for mu_f, gamma_f in fingers:
                assert mu_f * mu_o == pytest.approx(1.0)  # pybullet's pair: the product
                assert gamma_f * mu_o + gamma_o * mu_f == pytest.approx(0.1)
        prior = scene.use_dynamics("prior")
        assert prior["finger_force"] == latent.finger_force
        assert _friction(world, scene.object_ids[0]) == pytest.approx(
            (latent.lateral_friction, latent.spinning_friction))
        with pytest.raises(ValueError, match="unknown dynamics 'mujoco'"):
            scene.use_dynamics("mujoco")


@pytest.mark.skipif(not VGN.is_dir(), reason="VGN's assets are not on this machine")
def test_vgn_constants_are_those_of_vgns_urdfs():
    hand = ET.parse(VGN / "panda" / "hand.urdf").getroot()
    for link in hand.findall("link"):
        if "finger" in link.get("name"):
            contact = link.find("contact")
            assert float(contact.find("lateral_friction").get("value")) == \
                VGN_DYNAMICS["finger_lateral_friction"]
            assert float(contact.find("spinning_friction").get("value")) == \
                VGN_DYNAMICS["finger_spinning_friction"]
    efforts = {float(j.find("limit").get("effort")) for j in hand.findall("joint")
               if j.get("type") == "prismatic"}
    assert efforts == {VGN_DYNAMICS["finger_force"]}
    urdfs = sorted((VGN / "packed" / "test").glob("*.urdf"))
    assert urdfs
    for urdf in urdfs:
        contact = ET.parse(urdf).getroot().find("link").find("contact")
        assert float(contact.find("lateral_friction").get("value")) == \
            VGN_DYNAMICS["object_lateral_friction"]
        assert contact.find("spinning_friction") is None  # pybullet's default, 0


def _box_scene(world):
    p = world.p
    table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.25, 0.25, 0.025])
    p.createMultiBody(0.0, table, basePosition=[0.15, 0.15, TABLE_HEIGHT - 0.025])
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(BOX_HALF))
    box = p.createMultiBody(0.1, shape, basePosition=[*BOX_XY, TABLE_HEIGHT + BOX_HALF[2]])
    p.changeDynamics(box, -1, lateralFriction=1.0, spinningFriction=0.0)
    world.step(60)
    return box


def test_allow_contact_closes_where_the_approach_met_the_object():
    """Real physics: a grasp whose approach runs into the box top (the palm, 2 cm too deep)."""
    with World() as world:
        box = _box_scene(world)
        sim = GraspSimulator(world)
        # The palm's front face in the TCP frame: where the approach axis meets the palm.
        palm_front = sim.link_boxes()[0][1, 2]
        deep = [*BOX_XY, BOX_TOP + palm_front - 0.02, *TOP_DOWN]
        # Shifted 4 cm along the fingers: one finger lands on the box top.
        shifted = [BOX_XY[0], BOX_XY[1] + 0.04, BOX_TOP - 0.02, *TOP_DOWN]
        h = np.array([deep, shifted])
        kwargs = dict(finger_force=20.0, lateral_friction=1.0, spinning_friction=0.1)
        strict = sim.execute(h, [box], **kwargs)
        allowed = sim.execute(h, [box], allow_contact=True, **kwargs)
        assert [REASONS[r] for r in strict.reason] == ["collision_approach"] * 2
        # the hand stops above the box top and holds it between the pads
        assert REASONS[allowed.reason[0]] == "success" and allowed.grasped[0] == box
        # the finger stopped on the box top closes on nothing
        assert REASONS[allowed.reason[1]] == "empty"
