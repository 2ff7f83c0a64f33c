"""The physics twin of a view: its bodies from completed shapes, and the planner that tries its
candidates there first (real pybullet, the fitted hand)."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest

from sbi_grasp.evaluation.protocol import FunctionPlanner
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN
from sbi_grasp.perception import point_cloud
from sbi_grasp.sim.camera import CameraIntrinsics, look_at, render_depth
from sbi_grasp.sim.gripper import REASONS, GraspSimulator
from sbi_grasp.sim.scene import VGN_GRASP_DYNAMICS
from sbi_grasp.sim.world import World
from sbi_grasp.twin import TwinCheckedPlanner, twin_scene

HALF = np.array([0.02, 0.02, 0.03])  # a 4 x 4 x 6 cm block
CENTRE = np.array([0.15, 0.15, TABLE_HEIGHT + HALF[2]])


def _box(p, half, position, mass=0.0):
    col = p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
    return p.createMultiBody(mass, col, basePosition=list(position))


def _block_occupancy(_, queries):
    """The block itself: what a perfect occupancy network completes."""
    return (np.abs(np.asarray(queries) - CENTRE) <= HALF).all(-1).astype(float)


@pytest.fixture(scope="module")
def scene():
    world = World()
    _box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, TABLE_HEIGHT - 0.025))
    block = _box(world.p, HALF, CENTRE, mass=0.1)
    world.p.changeDynamics(block, -1, lateralFriction=1.0)
    intr = CameraIntrinsics()
    T = look_at((0.35, 0.0, 0.6), (0.15, 0.15, 0.05))
    cloud = point_cloud(render_depth(world, intr, T), intr.K, T, np.random.default_rng(0))
    yield world, block, cloud
    world.close()


def _Fixed(grasps):
    """A planner that proposes the same ranked list every time."""
    return FunctionPlanner("fixed", lambda points, rng: grasps)


def _top_down(x, y, z):
    return np.array([x, y, z, *TOP_DOWN])


def test_the_twin_holds_the_completed_block(scene):
    _, _, cloud = scene
    with World() as twin:
        bodies = twin_scene(twin, _block_occupancy, cloud, density=500.0)
        assert len(bodies) == 1
        lo, hi = (np.array(v) for v in twin.p.getAABB(bodies[0]))
        # The whole cells whose centres lie in the block, and the observed points on its faces:
        # within half a cell (3.75 mm) of the block's faces, plus pybullet's collision margin.
        np.testing.assert_allclose(lo, CENTRE - HALF, atol=0.00375 + 0.002)
        np.testing.assert_allclose(hi, CENTRE + HALF, atol=0.00375 + 0.002)
        mass, volume = twin.p.getDynamicsInfo(bodies[0], -1)[0], np.prod(2 * HALF)
        assert 0.7 * 500 * volume < mass < 1.6 * 500 * volume
    with World() as empty:
        assert twin_scene(empty, lambda c, q: np.zeros(len(q)), cloud) == []


def test_candidates_that_lift_in_the_twin_go_first(scene):
    """Three candidates: one closing on air beside the block, one with its fingertips in the
    table, one straddling the block. The twin lifts only the last; it goes first, and it lifts
    the real block too while the other two fail there."""
    world, block, cloud = scene
    beside = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)
    table = _top_down(*CENTRE[:2], TABLE_HEIGHT + 0.01)
    good = _top_down(*CENTRE[:2], TABLE_HEIGHT + 0.045)
    ranked = np.stack([beside, table, good])
    planner = TwinCheckedPlanner(_Fixed(ranked), occupancy=_block_occupancy)
    out = planner.plan(cloud, np.random.default_rng(0))
    np.testing.assert_array_equal(out, ranked[[2, 0, 1]])
    last = planner.last
    assert last["twin_success"].tolist() == [False, False, True]
    assert last["twin_bodies"] == 1 and last["twin_lifts"] == 1
    assert last["chosen_twin"] is True and last["twin_pick"] == 2
    assert planner.name == "fixed + twin"
    real = GraspSimulator(world).execute(ranked, [block], **VGN_GRASP_DYNAMICS)
    assert [REASONS[r] for r in real.reason][2] == "success"
    assert not real.success[:2].any()
    # Nothing lifts in the twin: the planner's order stands.
    miss = TwinCheckedPlanner(_Fixed(ranked[:2]), occupancy=_block_occupancy)
    np.testing.assert_array_equal(miss.plan(cloud, None), ranked[:2])
    assert miss.last["chosen_twin"] is False and miss.last["twin_lifts"] == 0
    # Only the first max_candidates are tried; the others keep their place after them.
    one = TwinCheckedPlanner(_Fixed(ranked), occupancy=_block_occupancy, max_candidates=2)
    np.testing.assert_array_equal(one.plan(cloud, None), ranked)
    assert len(one.last["twin_success"]) == 2


def test_bad_input_is_refused(scene):
    _, _, cloud = scene
    with pytest.raises(ValueError, match="offers no occupancy query"):
        TwinCheckedPlanner(_Fixed(np.zeros((1, 7))))
    with pytest.raises(ValueError, match="max_candidates"):
        TwinCheckedPlanner(_Fixed(np.zeros((1, 7))), occupancy=_block_occupancy,
                           max_candidates=0)
    with pytest.raises(ValueError, match="density"):
        TwinCheckedPlanner(_Fixed(np.zeros((1, 7))), occupancy=_block_occupancy, density=0.0)
    with World() as w:
        with pytest.raises(ValueError, match="voxel"):
            twin_scene(w, _block_occupancy, cloud, voxel=0.5)
        with pytest.raises(ValueError, match="points"):
            twin_scene(w, _block_occupancy, cloud[:, :2])
