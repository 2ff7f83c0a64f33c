"""Planning-time collision check: the observed cloud and the table against the swept hand."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest

from sbi_grasp.collision import CollisionCheckedPlanner, cloud_collisions, hand_boxes
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN
from sbi_grasp.perception import point_cloud
from sbi_grasp.sim.camera import CameraIntrinsics, look_at, render_depth
from sbi_grasp.sim.gripper import REASONS, GraspSimulator
from sbi_grasp.sim.world import World

HALF = (0.02, 0.02, 0.03)  # a 4 x 4 x 6 cm block: narrower than the 8 cm opening
CENTRE = (0.15, 0.15, TABLE_HEIGHT + HALF[2])


def _box(p, half, position, mass=0.0):
    col = p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
    vis = p.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half))
    return p.createMultiBody(mass, col, vis, basePosition=list(position))


@pytest.fixture(scope="module")
def block_scene():
    world = World()
    _box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, TABLE_HEIGHT - 0.025))
    block = _box(world.p, HALF, CENTRE, mass=0.1)
    intr = CameraIntrinsics()
    T = look_at((0.35, 0.0, 0.6), (0.15, 0.15, 0.05))
    cloud = point_cloud(render_depth(world, intr, T), intr.K, T, np.random.default_rng(0))
    yield world, block, cloud
    world.close()


def _top_down(x, y, z):
    return np.array([x, y, z, *TOP_DOWN])


def test_hand_boxes_are_palm_and_open_fingers():
    boxes = hand_boxes()
    assert boxes.shape == (3, 2, 3) and (boxes[:, 1] > boxes[:, 0]).all()
    fingers = boxes[1:]
    # The fingers' inner faces are the 8 cm opening apart (up to pybullet's ~1 mm AABB margin).
    inner = np.sort([np.abs(f[:, 1]).min() for f in fingers])
    np.testing.assert_allclose(inner, [0.04, 0.04], atol=0.0015)


def test_predictions_agree_with_the_simulator(block_scene):
    world, block, cloud = block_scene
    top = TABLE_HEIGHT + 2 * HALF[2]
    grasps = np.stack([
        _top_down(0.15, 0.15, top - 0.02),          # fingers straddle the block: free
        _top_down(0.15, 0.15 + 0.045, top - 0.02),  # a finger lands on the block's top
        _top_down(0.25, 0.25, TABLE_HEIGHT + 0.01),  # fingertips 1.6 cm into the table
        _top_down(0.15 + 0.045, 0.15, top - 0.02),  # block against the fingers' side: free
    ])
    hits = cloud_collisions(cloud, grasps)
    np.testing.assert_array_equal(hits, [False, True, True, False])
    sim = GraspSimulator(world)
    out = sim.execute(grasps[:3], [block], finger_force=20.0, lateral_friction=1.0,
                      spinning_friction=1.0)
    reasons = [REASONS[r] for r in out.reason]
    assert reasons[0] in ("success", "slipped")
    assert reasons[1] in ("collision_pregrasp", "collision_approach")
    assert reasons[2] in ("collision_pregrasp", "collision_approach")


def test_min_points_tolerates_stray_points(block_scene):
    _, _, cloud = block_scene
    g = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)  # free air above the table
    stray = np.array([[0.25, 0.25 + 0.05, TABLE_HEIGHT + 0.07]])  # one point in a finger
    assert not cloud_collisions(cloud, g[None])[0]
    assert not cloud_collisions(np.concatenate([cloud, stray]), g[None])[0]
    assert cloud_collisions(np.concatenate([cloud, stray]), g[None], min_points=1)[0]


class _Fixed:
    """A planner that proposes the same ranked list every time."""

    name = "fixed"

    def __init__(self, grasps):
        self.grasps = grasps

    def plan(self, points, rng):
        return self.grasps


def test_checked_planner_puts_free_candidates_first(block_scene):
    _, _, cloud = block_scene
    top = TABLE_HEIGHT + 2 * HALF[2]
    ranked = np.stack([_top_down(0.15, 0.195, top - 0.02),   # collides
                       _top_down(0.15, 0.15, top - 0.02),    # free
                       _top_down(0.25, 0.25, TABLE_HEIGHT + 0.01),  # collides (table)
                       _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)])  # free
    planner = CollisionCheckedPlanner(_Fixed(ranked))
    out = planner.plan(cloud, np.random.default_rng(0))
    np.testing.assert_array_equal(out, ranked[[1, 3, 0, 2]])
    assert planner.last["first_choice_free"] is False
    assert planner.name == "fixed + cloud check"
    assert len(CollisionCheckedPlanner(_Fixed(np.zeros((0, 7)))).plan(cloud, None)) == 0


def test_bad_input_is_refused(block_scene):
    _, _, cloud = block_scene
    g = _top_down(0.15, 0.15, 0.1)[None]
    with pytest.raises(ValueError, match="points"):
        cloud_collisions(cloud[:, :2], g)
    with pytest.raises(ValueError, match="NaN"):
        cloud_collisions(cloud, np.full((1, 7), np.nan))
    with pytest.raises(ValueError, match="shape"):
        cloud_collisions(cloud, g[:, :6])
    with pytest.raises(ValueError, match="min_points"):
        cloud_collisions(cloud, g, min_points=0)
    with pytest.raises(ValueError, match="boxes"):
        cloud_collisions(cloud, g, boxes=np.zeros((2, 3)))
