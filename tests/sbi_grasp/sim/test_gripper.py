"""Tests of the free-floating hand and grasp execution against physics it must get right."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import sbi_grasp
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN, quat_multiply, random_quat
from sbi_grasp.sim import gripper as gr
from sbi_grasp.sim.gripper import (
    REASONS,
    GraspOutcomes,
    GraspProtocol,
    GraspSimulator,
    HandSpec,
    panda_hand,
)
from sbi_grasp.sim.world import World

VGN_HAND = Path("/work/shared/assets/vgn/panda/hand.urdf")
PHYSICS = dict(finger_force=20.0, lateral_friction=1.0, spinning_friction=0.002)
BOX_XY = (0.15, 0.15)
BOX_HALF = (0.025, 0.025, 0.05)  # 5 x 5 x 10 cm
BOX_TOP = TABLE_HEIGHT + 2 * BOX_HALF[2]
# TCP 2 cm below the box top: the pads (2.5 cm either side of the TCP along the approach) hold
# the top 4.5 cm of the box and the palm stays 1.2 mm above it.
GRASP_Z = BOX_TOP - 0.02


def code(name: str) -> int:
    return REASONS.index(name)


def make_scene(world: World, boxes=(BOX_XY,)) -> list[int]:
    """A fixed table whose top is z = 0.05 and upright 5 x 5 x 10 cm boxes of 0.1 kg, settled."""
    p = world.p
    table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.25, 0.25, 0.025])
    p.createMultiBody(0.0, table, basePosition=[0.15, 0.15, TABLE_HEIGHT - 0.025])
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(BOX_HALF))
    ids = []
    for xy in boxes:
        b = p.createMultiBody(0.1, shape, basePosition=[*xy, TABLE_HEIGHT + BOX_HALF[2]])
        p.changeDynamics(b, -1, lateralFriction=1.0, spinningFriction=0.0)
        ids.append(b)
    world.step(60)
    return ids


def grasp(x, y, z, q=TOP_DOWN) -> list[float]:
    return [x, y, z, *q]


@pytest.fixture(autouse=True)
def _default_hand_is_the_shipped_one(monkeypatch):
    monkeypatch.delenv(gr.HAND_ENV_VAR, raising=False)


@pytest.fixture
def scene():
    with World() as world:
        boxes = make_scene(world)
        sim = GraspSimulator(world)
        yield world, sim, boxes


# ---------------------------------------------------------------------------- hand spec


def test_shipped_hand_is_found_inside_the_package(monkeypatch, tmp_path):
    monkeypatch.delenv(gr.HAND_ENV_VAR, raising=False)
    monkeypatch.chdir(tmp_path)
    spec = panda_hand()
    package = Path(sbi_grasp.__file__).parent
    assert spec.urdf.is_file() and package in spec.urdf.parents
    assert spec.max_opening == pytest.approx(0.08) and spec.finger_depth == pytest.approx(0.05)
    assert len(spec.finger_joints) == 2


def test_env_var_selects_the_hand(monkeypatch, tmp_path):
    if not VGN_HAND.is_file():
        pytest.skip(f"VGN hand not available at {VGN_HAND}")
    monkeypatch.setenv(gr.HAND_ENV_VAR, str(VGN_HAND))
    assert panda_hand().urdf == VGN_HAND
    assert panda_hand().finger_joints == ("panda_finger_joint1", "panda_finger_joint2")
    monkeypatch.setenv(gr.HAND_ENV_VAR, str(tmp_path / "missing.urdf"))
    with pytest.raises(FileNotFoundError, match=gr.HAND_ENV_VAR):
        panda_hand()


def test_hand_spec_rejects_bad_values(tmp_path):
    with pytest.raises(FileNotFoundError, match="hand URDF not found"):
        panda_hand(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='r'><link name='a'/></robot>")
    with pytest.raises(ValueError, match="two prismatic"):
        panda_hand(bad)
    with pytest.raises(TypeError, match="str or Path"):
        panda_hand(3)
    good = panda_hand()
    with pytest.raises(ValueError, match="max_opening"):
        HandSpec(good.urdf, good.finger_joints, good.finger_joint_indices, max_opening=-1.0)
    with pytest.raises(ValueError, match="distinct finger joints"):
        HandSpec(good.urdf, ("a", "a"), (0, 1))
    with pytest.raises(ValueError, match="unit quaternion"):
        HandSpec(good.urdf, good.finger_joints, good.finger_joint_indices,
                 tcp_orientation=(0.0, 0.0, 0.0, 2.0))
    with pytest.raises(ValueError, match="hold_force"):
        GraspProtocol(hold_force=0.0)


HANDS = [
    pytest.param(None, id="shipped"),
    pytest.param(VGN_HAND, id="vgn", marks=pytest.mark.skipif(
        not VGN_HAND.is_file(), reason=f"VGN hand not available at {VGN_HAND}")),
]


@pytest.mark.parametrize("path", HANDS)
def test_tcp_sits_between_the_finger_pads(path):
    # Places the hand by its TCP and measures distances from the fingers to probes. This checks
    # the centre-of-mass offset (4 cm for both hands): ignoring it would move the fingers 4 cm.
    with World() as world:
        p = world.p
        spec = panda_hand(path)
        sim = GraspSimulator(world, spec)
        x = np.array([0.12, 0.17, 0.20])
        sim.place_hand(np.array(grasp(*x)))
        # A 2 mm plate at the TCP, normal along the fingers, and a floor 1 cm below the tips.
        plate = p.createMultiBody(0.0, p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[0.004, 0.001, 0.004]), basePosition=x.tolist())
        floor_top = x[2] - spec.finger_depth / 2 - 0.01
        floor = p.createMultiBody(0.0, p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[0.1, 0.1, 0.005]), basePosition=[*x[:2], floor_top - 0.005])
        # Mesh hands carry a collision margin of about 1 mm; boxes are exact.
        tol = 1.5e-3
        for j in spec.finger_joint_indices:
            to_plate = min(c[8] for c in p.getClosestPoints(sim.body, plate, 0.1, linkIndexA=j))
            to_floor = min(c[8] for c in p.getClosestPoints(sim.body, floor, 0.1, linkIndexA=j))
            assert to_plate == pytest.approx(spec.max_opening / 2 - 0.001, abs=tol)
            assert to_floor == pytest.approx(0.01, abs=tol)
        # The palm stays about a finger length (4.6 cm below the palm) higher than the tips.
        to_palm = min(c[8] for c in p.getClosestPoints(sim.body, floor, 0.2, linkIndexA=-1))
        assert 0.01 + 0.04 < to_palm < 0.01 + spec.finger_depth + tol


# ---------------------------------------------------------------------------- outcomes


@pytest.mark.parametrize("path", HANDS)
def test_centred_top_down_grasp_lifts_the_box(path):
    with World() as world:
        (box,) = make_scene(world)
        sim = GraspSimulator(world, panda_hand(path))
        z0 = world.body_pose(box)[0][2]
        out = sim.execute(np.array([grasp(*BOX_XY, GRASP_Z)]), [box], **PHYSICS)
        assert isinstance(out, GraspOutcomes) and len(out) == 1
        assert out.reason[0] == code("success"), REASONS[out.reason[0]]
        assert out.success[0] and out.grasped[0] == box and out.steps[0] > 0
        # The scene is restored after the call.
        assert world.body_pose(box)[0][2] == z0


def test_top_down_with_yaw_lifts_the_box(scene):
    world, sim, (box,) = scene
    yaw = np.pi / 2  # fingers along x of F_S, still across a 5 cm side
    q = quat_multiply(np.array([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]), np.array(TOP_DOWN))
    out = sim.execute(np.array([grasp(*BOX_XY, GRASP_Z, q)]), [box], **PHYSICS)
    assert out.reason[0] == code("success"), REASONS[out.reason[0]]


def test_low_friction_grasp_slips(scene):
    # Friction capacity 2 * mu * F = 2 * 0.01 * 20 N = 0.4 N < weight 0.98 N: the box must fall.
    world, sim, (box,) = scene
    out = sim.execute(np.array([grasp(*BOX_XY, GRASP_Z)]), [box], finger_force=20.0,
                      lateral_friction=0.01, spinning_friction=0.0)
    assert out.reason[0] == code("slipped") and not out.success[0] and out.grasped[0] == -1


def test_grasp_in_empty_space_is_empty(scene):
    world, sim, (box,) = scene
    out = sim.execute(np.array([grasp(0.05, 0.05, 0.12), grasp(0.25, 0.06, 0.09)]), [box],
                      **PHYSICS)
    assert (out.reason == code("empty")).all() and not out.success.any()
    assert (out.steps == 0).all()  # decided by the kinematic sweep, no physics


def test_kinematic_empty_check_agrees_with_physics():
    # Top-down grasps slid off the box across the fingers' width (2.1 cm): the fingers overlap
    # the box side, just miss it (the sweep's tolerance sends those to physics) or miss it
    # clearly, plus random grasps around it. Skipping the closing physics when the finger sweep
    # meets nothing must not change any outcome.
    rng = np.random.default_rng(3)
    edge = np.array([grasp(BOX_XY[0] + d, BOX_XY[1], GRASP_Z + 0.005)
                     for d in np.linspace(0.03, 0.045, 12)])
    n = 8
    x = np.column_stack([rng.uniform(0.06, 0.24, n), rng.uniform(0.06, 0.24, n),
                         rng.uniform(GRASP_Z, 0.2, n)])
    h = np.concatenate([edge, np.concatenate([x, np.tile(TOP_DOWN, (n, 1))], 1)])
    outs = []
    for fast in (True, False):
        with World() as world:
            (box,) = make_scene(world)
            sim = GraspSimulator(world, protocol=GraspProtocol(kinematic_empty_check=fast))
            outs.append(sim.execute(h, [box], **PHYSICS))
    fast, slow = outs
    empty = fast.reason == code("empty")
    # The comparison is not vacuous: successes, empties found by physics and by the sweep.
    assert fast.success.sum() >= 2 and (empty & (fast.steps > 0)).sum() >= 2
    assert (empty & (fast.steps == 0)).sum() >= 4 and (slow.steps[empty] > 0).all()
    np.testing.assert_array_equal(fast.reason, slow.reason)
    np.testing.assert_array_equal(fast.grasped, slow.grasped)


def test_pregrasp_through_the_table_is_a_pregrasp_collision(scene):
    world, sim, (box,) = scene
    # Approach pointing up (q = identity): the pregrasp pose 5 cm below lies inside the table.
    up = grasp(0.05, 0.05, TABLE_HEIGHT + 0.03, (0.0, 0.0, 0.0, 1.0))
    # A side grasp just above the table: the 20 cm palm, vertical, cuts the table top.
    side = grasp(0.05, 0.25, TABLE_HEIGHT + 0.03, (0.5, 0.5, 0.5, 0.5))
    out = sim.execute(np.array([up, side]), [box], **PHYSICS)
    assert (out.reason == code("collision_pregrasp")).all(), [REASONS[r] for r in out.reason]
    assert (out.steps == 0).all()


def test_approach_onto_the_box_top_is_an_approach_collision(scene):
    world, sim, (box,) = scene
    # Shifted 4 cm along the fingers: one finger lands on the box top (z = 0.15) on the way down,
    # while at the pregrasp pose (5 cm higher) the fingertips are still 3 cm above it.
    shifted = grasp(BOX_XY[0], BOX_XY[1] + 0.04, GRASP_Z)
    # Too deep: the palm would have to go through the box top.
    deep = grasp(*BOX_XY, BOX_TOP - 0.04)
    out = sim.execute(np.array([shifted, deep]), [box], **PHYSICS)
    assert (out.reason == code("collision_approach")).all(), [REASONS[r] for r in out.reason]
    assert (out.steps == 0).all()


def test_repeated_execution_is_deterministic(scene):
    world, sim, boxes = scene
    rng = np.random.default_rng(0)
    h = near_box_grasps(rng, 6)
    first = sim.execute(h, boxes, **PHYSICS)
    second = sim.execute(h, boxes, **PHYSICS)
    for field in ("success", "reason", "grasped", "steps"):
        np.testing.assert_array_equal(getattr(first, field), getattr(second, field))


def near_box_grasps(rng: np.random.Generator, n: int) -> np.ndarray:
    """Top-down grasps jittered around the box (a mix of successes and failures)."""
    x = np.column_stack([BOX_XY[0] + rng.uniform(-0.03, 0.03, n),
                         BOX_XY[1] + rng.uniform(-0.03, 0.03, n),
                         rng.uniform(GRASP_Z - 0.01, GRASP_Z + 0.03, n)])
    yaw = rng.uniform(0, 2 * np.pi, n)
    qz = np.column_stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)])
    q = quat_multiply(qz, np.tile(TOP_DOWN, (n, 1)))
    return np.concatenate([x, q], 1)


def test_batch_equals_one_by_one():
    rng = np.random.default_rng(1)
    with World() as world:
        boxes = make_scene(world, boxes=[(0.09, 0.15), (0.21, 0.15)])
        sim = GraspSimulator(world)
        near = near_box_grasps(rng, 4)
        other = near.copy()
        other[:, 0] += 0.06  # around the second box
        uniform = np.concatenate([rng.uniform(0, 0.3, (4, 3)), random_quat(4, rng)], 1)
        h = np.concatenate([near, other, uniform])
        batch = sim.execute(torch.as_tensor(h), boxes, **PHYSICS)
        single = [sim.execute(h[i:i + 1], boxes, **PHYSICS) for i in range(len(h))]
    assert batch.steps.max() > 0  # some grasps ran physics
    for field in ("success", "reason", "grasped", "steps"):
        np.testing.assert_array_equal(getattr(batch, field),
                                      np.concatenate([getattr(s, field) for s in single]))


def test_only_listed_objects_count_as_grasped():
    with World() as world:
        boxes = make_scene(world, boxes=[(0.09, 0.15), (0.21, 0.15)])
        sim = GraspSimulator(world)
        h = np.array([grasp(0.09, 0.15, GRASP_Z), grasp(0.21, 0.15, GRASP_Z)])
        out = sim.execute(h, boxes, **PHYSICS)
        np.testing.assert_array_equal(out.grasped, boxes)
        out = sim.execute(h, boxes[1:], **PHYSICS)
        assert out.reason[0] == code("slipped") and out.grasped[1] == boxes[1]


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("h, message", [
    (np.zeros(7), "shape"),
    (np.array([[0.1, 0.1, np.nan, 1, 0, 0, 0]]), "NaN"),
    (np.array([[0.1, 0.1, 0.1, 0, 0, 0, 0]]), "zero quaternion"),
    (np.array([[0.1, 0.1, 0.1, 2, 0, 0, 0]]), "not unit"),
    (np.array([[0.1, 0.1, 0.5, 1, 0, 0, 0]]), "outside the workspace"),
])
def test_bad_grasps_raise(scene, h, message):
    world, sim, boxes = scene
    with pytest.raises(ValueError, match=message):
        sim.execute(h, boxes, **PHYSICS)


def test_bad_arguments_raise(scene):
    world, sim, boxes = scene
    h = np.array([grasp(0.05, 0.05, 0.12)])
    with pytest.raises(ValueError, match="finger_force"):
        sim.execute(h, boxes, **{**PHYSICS, "finger_force": 0.0})
    with pytest.raises(ValueError, match="lateral_friction"):
        sim.execute(h, boxes, **{**PHYSICS, "lateral_friction": -1.0})
    with pytest.raises(ValueError, match="spinning_friction"):
        sim.execute(h, boxes, **{**PHYSICS, "spinning_friction": float("nan")})
    with pytest.raises(TypeError, match="finger_force"):
        sim.execute(h, boxes, **{**PHYSICS, "finger_force": "20"})
    with pytest.raises(ValueError, match="hand's own body"):
        sim.execute(h, [sim.body], **PHYSICS)
    with pytest.raises(ValueError, match="no body with id 99"):
        sim.execute(h, [99], **PHYSICS)
    with pytest.raises(TypeError, match="object_ids"):
        sim.execute(h, boxes[0], **PHYSICS)
    with pytest.raises(TypeError, match="World"):
        GraspSimulator(object())
    with pytest.raises(TypeError, match="HandSpec"):
        GraspSimulator(world, hand="hand.urdf")
    with pytest.raises(ValueError, match="min_opening"):
        GraspSimulator(world, protocol=GraspProtocol(min_opening=0.1))
