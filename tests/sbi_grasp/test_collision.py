"""Planning-time collision check: the cloud, the completed shapes and the table against the hand."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest
import trimesh

from sbi_grasp.collision import (
    CollisionCheckedPlanner,
    backed_off,
    cloud_collisions,
    cloud_counts,
    hand_boxes,
    occupancy_collisions,
    swept_points,
)
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN, quat_to_matrix
from sbi_grasp.perception import occupancy_labels, point_cloud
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


def test_cloud_counts_grow_with_the_margin(block_scene):
    _, _, cloud = block_scene
    boxes = hand_boxes()
    g = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)  # free air: no cloud point near the hand
    # two points 3 mm beyond the hand's outermost faces along its closing axis (TCP frame)
    local = np.array([[0.0, boxes[:, 1, 1].max() + 0.003, boxes[:, 1, 2].min() - 0.01],
                      [0.0, boxes[:, 0, 1].min() - 0.003, boxes[:, 1, 2].min() - 0.01]])
    R = quat_to_matrix(g[3:][None])[0]
    near = local @ R.T + g[:3]
    pts = np.concatenate([cloud, near])
    assert cloud_counts(cloud, g[None], margin=0.005)[0] == 0
    assert cloud_counts(pts, g[None])[0] == 0  # outside the boxes: the check's count
    assert not cloud_collisions(pts, g[None], min_points=1)[0]
    assert cloud_counts(pts, g[None], margin=0.002)[0] == 0
    assert cloud_counts(pts, g[None], margin=0.005)[0] == 2
    # on the block, the count is at least the check's and grows with the margin
    on = _top_down(*CENTRE[:2], TABLE_HEIGHT + 0.05)[None]
    c = [cloud_counts(cloud, on, margin=m)[0] for m in (0.0, 0.005, 0.02)]
    assert c[0] <= c[1] <= c[2] and c[2] > c[0]
    with pytest.raises(ValueError, match="margin"):
        cloud_counts(cloud, on, margin=-0.001)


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
    planner = CollisionCheckedPlanner(_Fixed(ranked), backoff=0.0)
    out = planner.plan(cloud, np.random.default_rng(0))
    np.testing.assert_array_equal(out, ranked[[1, 3, 0, 2]])
    assert planner.last["first_choice_free"] is False
    assert planner.last["free"] == 2 and planner.last["chosen"] == "free"
    assert planner.name == "fixed + cloud check"
    assert len(CollisionCheckedPlanner(_Fixed(np.zeros((0, 7)))).plan(cloud, None)) == 0


def test_backed_off_moves_along_the_approach_axis():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(4, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    h = np.concatenate([rng.uniform(0.1, 0.2, (4, 3)), q], axis=1)
    moved = backed_off(h, [0.0, 0.01, 0.02])
    assert moved.shape == (4, 3, 7)
    np.testing.assert_array_equal(moved[..., 3:], np.repeat(h[:, None, 3:], 3, axis=1))
    np.testing.assert_allclose(moved[:, 0], h)
    step = moved[:, 2, :3] - moved[:, 1, :3]
    np.testing.assert_allclose(np.linalg.norm(step, axis=1), 0.01, atol=1e-12)
    # Backwards: against the hand's z axis, the direction the approach moves the hand.
    z = np.array([trimesh.transformations.quaternion_matrix(np.roll(g[3:], 1))[:3, 2]
                  for g in h])
    np.testing.assert_allclose((step * z).sum(1), -0.01, atol=1e-12)


def test_flagged_candidates_are_backed_off_to_the_nearest_free_pose(block_scene):
    """A top-down grasp 2 cm above the table, its fingers straddling the 6 cm block, has its
    fingertips 6 mm in the table and its palm in the block's top: it is backed off to the first
    2.5 mm step at which the swept hand clears both. The simulator fails the original on the
    approach and lifts the block with the backed-off one."""
    world, block, cloud = block_scene
    low = _top_down(*CENTRE[:2], TABLE_HEIGHT + 0.02)
    free = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)
    planner = CollisionCheckedPlanner(_Fixed(np.stack([low, free])), occupancy=False)
    out = planner.plan(cloud, np.random.default_rng(0))
    np.testing.assert_array_equal(out[0], free)  # the free candidate still comes first
    boxes = hand_boxes()
    tip, palm = boxes[:, 1, 2].max(), boxes[0, 1, 2]  # fingertips and palm face, along z_h
    need = max(TABLE_HEIGHT + tip - low[2], TABLE_HEIGHT + 2 * HALF[2] - (low[2] - palm))
    expected = np.ceil(need / 0.0025 - 1e-9) * 0.0025
    assert planner.last["backoff"][0] == pytest.approx(expected)
    np.testing.assert_allclose(out[1, :3], low[:3] + [0, 0, expected], atol=1e-12)
    np.testing.assert_array_equal(out[1, 3:], low[3:])
    assert not cloud_collisions(cloud, out[1:2])[0]
    assert cloud_collisions(cloud, out[1:2] - [0, 0, 0.0025, 0, 0, 0, 0])[0]  # the nearest
    assert planner.last["free"] == 1 and planner.last["backed_off"] == 1

    # The first choice when nothing is free as planned; nothing moves with backoff=0.
    only = CollisionCheckedPlanner(_Fixed(low[None]), occupancy=False)
    np.testing.assert_allclose(only.plan(cloud, None)[0], out[1])
    assert only.last["chosen"] == "backed_off"
    assert only.last["chosen_backoff"] == pytest.approx(expected)
    short = CollisionCheckedPlanner(_Fixed(low[None]), occupancy=False, backoff=0.01)
    np.testing.assert_array_equal(short.plan(cloud, None)[0], low)  # 1 cm is not enough
    assert short.last["chosen"] == "flagged" and np.isnan(short.last["backoff"][0])
    assert short.last["chosen_backoff"] is None

    sim = GraspSimulator(world)
    res = sim.execute(np.stack([low, out[1]]), [block], finger_force=20.0, lateral_friction=1.0,
                      spinning_friction=0.1)
    reasons = [REASONS[r] for r in res.reason]
    assert reasons[0] in ("collision_pregrasp", "collision_approach")
    assert reasons[1] == "success"


def test_backed_off_candidates_shortest_move_first(block_scene):
    """Of two flagged candidates, the one that needs the shorter move goes first: the nearer a
    backed-off grasp stays to what the planner chose, the likelier it closes on the object."""
    _, _, cloud = block_scene
    deep = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.005)  # needs 2.25 cm
    shallow = _top_down(0.25, 0.20, TABLE_HEIGHT + 0.02)  # needs 7.5 mm
    planner = CollisionCheckedPlanner(_Fixed(np.stack([deep, shallow])), occupancy=False)
    out = planner.plan(cloud, None)
    assert out[0, 1] == 0.20 and out[1, 1] == 0.25
    np.testing.assert_allclose(planner.last["backoff"], [0.0225, 0.0075], atol=1e-12)
    assert planner.last["chosen_backoff"] == pytest.approx(0.0075)


def test_backoff_consults_the_completed_shapes(block_scene):
    """Where the completed shapes fill the cloud-free steps, the nearest step they leave free is
    taken (found by bisection): here a phantom slab 3.5 cm thick that the cloud does not see."""
    _, _, cloud = block_scene
    low = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.01)
    ceiling = TABLE_HEIGHT + 0.035

    def phantom(_, queries):
        q = np.asarray(queries)
        near = (np.abs(q[:, 0] - 0.25) < 0.05) & (np.abs(q[:, 1] - 0.25) < 0.12)
        return (near & (q[:, 2] < ceiling)).astype(float)

    plain = CollisionCheckedPlanner(_Fixed(low[None]), occupancy=False)
    seen = CollisionCheckedPlanner(_Fixed(low[None]), occupancy=phantom, backoff=0.06)
    a, b = plain.plan(cloud, None)[0], seen.plan(cloud, None)[0]
    assert seen.last["chosen"] == "backed_off" and b[2] > a[2] + 0.03
    step = np.array([0, 0, 0.0025, 0, 0, 0, 0])
    assert not occupancy_collisions(phantom, cloud, b[None])[0]
    assert occupancy_collisions(phantom, cloud, (b - step)[None])[0]  # the nearest free step
    assert b[2] - hand_boxes()[:, 1, 2].max() >= ceiling - 1e-9
    # Farther than the back-off reaches: the candidate stays flagged.
    short = CollisionCheckedPlanner(_Fixed(low[None]), occupancy=phantom, backoff=0.03)
    np.testing.assert_array_equal(short.plan(cloud, None)[0], low)
    assert short.last["chosen"] == "flagged"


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
    with pytest.raises(ValueError, match="backoff must"):
        CollisionCheckedPlanner(_Fixed(g), backoff=-0.01)
    with pytest.raises(ValueError, match="backoff_step"):
        CollisionCheckedPlanner(_Fixed(g), backoff_step=0.0)


# ---------------------------------------------------------------------------- occupancy term

HIDDEN = (0.12, 0.15, TABLE_HEIGHT + 0.02)  # a 4 cm cube behind a wall, out of the camera's view
WALL = ((0.005, 0.06, 0.06), (0.20, 0.15, TABLE_HEIGHT + 0.06))


@pytest.fixture(scope="module")
def hidden_scene():
    world = World()
    _box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, TABLE_HEIGHT - 0.025))
    cube = _box(world.p, (0.02, 0.02, 0.02), HIDDEN, mass=0.1)
    wall = _box(world.p, *WALL)
    intr = CameraIntrinsics()
    T = look_at((0.45, 0.15, 0.13), (0.10, 0.15, 0.08))
    cloud = point_cloud(render_depth(world, intr, T), intr.K, T, np.random.default_rng(0))
    meshes = [trimesh.creation.box(extents=[0.04] * 3,
                                   transform=trimesh.transformations.translation_matrix(HIDDEN)),
              trimesh.creation.box(extents=2 * np.asarray(WALL[0]),
                                   transform=trimesh.transformations.translation_matrix(WALL[1]))]
    yield world, (cube, wall), cloud, meshes
    world.close()


def test_occupancy_term_catches_what_the_camera_did_not_see(hidden_scene):
    world, bodies, cloud, meshes = hidden_scene
    # the camera sees the wall, not the cube behind it
    near_cube = np.linalg.norm(cloud - np.asarray(HIDDEN), axis=1) < 0.03
    assert not near_cube.any() and (np.abs(cloud[:, 0] - 0.195) < 0.01).sum() > 50
    grasps = np.stack([
        _top_down(HIDDEN[0], HIDDEN[1] + 0.045, HIDDEN[2] + 0.04),  # a finger onto the cube
        _top_down(0.06, 0.05, TABLE_HEIGHT + 0.10),  # free air
    ])
    reasons = [REASONS[r] for r in GraspSimulator(world).execute(
        grasps, list(bodies), finger_force=20.0, lateral_friction=1.0,
        spinning_friction=1.0).reason]
    assert reasons[0].startswith("collision") and reasons[1] == "empty"
    np.testing.assert_array_equal(cloud_collisions(cloud, grasps), [False, False])

    def truth(points, queries):  # the completed shape a perfect network would give
        return occupancy_labels(meshes, queries).astype(float)

    np.testing.assert_array_equal(occupancy_collisions(truth, cloud, grasps), [True, False])
    ranked = CollisionCheckedPlanner(_Fixed(grasps), occupancy=truth, backoff=0.0)
    np.testing.assert_array_equal(ranked.plan(cloud, None), grasps[[1, 0]])
    assert ranked.name == "fixed + cloud + occupancy check"
    np.testing.assert_array_equal(ranked.last["occupancy"], [True, False])
    np.testing.assert_array_equal(ranked.last["cloud"], [False, False])
    # Backed off, the finger clears the hidden cube: by its completed shape, not by the cloud.
    moved = CollisionCheckedPlanner(_Fixed(grasps), occupancy=truth).plan(cloud, None)
    np.testing.assert_array_equal(moved[0], grasps[1])
    assert moved[1, 2] > grasps[0, 2] and not occupancy_collisions(truth, cloud, moved[1:])[0]


def test_swept_points_fill_the_swept_boxes():
    boxes = hand_boxes()
    pts = swept_points(boxes, spacing=0.01)
    lo, hi = boxes[:, 0] - [0, 0, 0.05], boxes[:, 1]
    inside = ((pts[:, None] >= lo - 1e-12) & (pts[:, None] <= hi + 1e-12)).all(-1)
    assert inside.any(1).all()  # every point in a swept box
    for k in range(len(boxes)):  # and every swept box filled with neighbours <= 1 cm apart
        own = np.sort(np.unique(pts[inside[:, k]][:, 2]))
        assert own[0] == pytest.approx(lo[k, 2]) and own[-1] == pytest.approx(hi[k, 2])
        assert np.diff(own).max() <= 0.01 + 1e-12


def test_trained_planners_offer_their_occupancy_to_the_check(block_scene):
    from inference.models_store import load_trained
    from inference.planner import MapPlanner

    _, _, cloud = block_scene
    t = load_trained(None, model="packed_6dof")
    planner = MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 6-DoF")
    checked = CollisionCheckedPlanner(planner)
    assert checked.occupancy == planner.occupancy_probability
    assert checked.name == "MAP 6-DoF + cloud + occupancy check"
    assert CollisionCheckedPlanner(planner, occupancy=False).name == "MAP 6-DoF + cloud check"
    # the network's completed block: occupied at its centre, free well away from it
    prob = planner.occupancy_probability(cloud, np.array([CENTRE, (0.05, 0.25, 0.2)]))
    assert prob[0] > 0.5 > prob[1]
    again = planner.occupancy_probability(cloud.copy(), np.array([CENTRE]))  # cached encoding
    assert again[0] == pytest.approx(prob[0], abs=1e-6)
    with pytest.raises(ValueError, match="no occupancy_probability"):
        CollisionCheckedPlanner(_Fixed(np.zeros((1, 7))), occupancy=True)
    with pytest.raises(ValueError, match="returned"):
        occupancy_collisions(lambda c, q: np.zeros(3), cloud, _top_down(0.15, 0.15, 0.2)[None])


class _Listed:
    """A planner that plans the same list every time (what the width check reorders)."""

    def __init__(self, grasps, passed=None):
        self.grasps, self.last = np.asarray(grasps, float), {}
        if passed is not None:
            self.last["passed"] = passed

    def plan(self, points, rng):
        return self.grasps.copy()


def test_width_check_skips_candidates_on_tops_wider_than_the_hand():
    from sbi_grasp.collision import MAX_TOP_WIDTH, WidthCheckedPlanner
    from sbi_grasp.geometry import quat_from_axis_angle, quat_multiply

    rng = np.random.default_rng(5)
    wide = np.column_stack([rng.uniform(0.08, 0.165, (800, 2)), np.full(800, 0.15)])  # 8.5 cm
    narrow = np.column_stack([rng.uniform(0.19, 0.24, (400, 2)), np.full(400, 0.12)])  # 5 cm
    cloud = np.concatenate([wide, narrow])
    down = np.array([1.0, 0, 0, 0])
    side = quat_multiply(quat_from_axis_angle(np.array([0, 1.0, 0]), np.pi / 2),
                         quat_from_axis_angle(np.array([0, 0, 1.0]), np.pi / 2))  # closes along z
    on_wide, on_narrow = [0.12, 0.12, 0.14, *down], [0.215, 0.215, 0.11, *down]
    # closing 45° off the horizontal, elsewhere over the wide top: still across it
    tilted = [0.09, 0.15, 0.14, *quat_multiply(
        quat_from_axis_angle(np.array([1.0, 0, 0]), np.pi / 4), down)]
    planner = WidthCheckedPlanner(_Listed([on_wide, tilted, on_narrow, on_wide]))
    out = planner.plan(cloud, rng)
    np.testing.assert_allclose(out, np.array([on_narrow, on_wide, on_wide, tilted]), atol=1e-12)
    assert planner.last["width_skipped"] == 2 and not planner.last["width_declined"]
    assert planner.last["width_first"] <= 0.05 < MAX_TOP_WIDTH
    # only the candidates that passed the wrapped checks are read: none of them fits
    planner = WidthCheckedPlanner(_Listed([on_wide, on_wide, on_narrow], passed=2),
                                  candidates="passed")
    assert planner.plan(cloud, rng).shape == (0, 7) and planner.last["width_declined"]
    # none passed: returned as planned; a grasp closing vertically is not across the top
    planner = WidthCheckedPlanner(_Listed([on_wide], passed=0), candidates="passed")
    assert len(planner.plan(cloud, rng)) == 1 and not planner.last["width_declined"]
    planner = WidthCheckedPlanner(_Listed([[0.12, 0.12, 0.14, *side]]))
    assert len(planner.plan(cloud, rng)) == 1 and planner.last["width_skipped"] == 0
    with pytest.raises(ValueError, match="max_width"):
        WidthCheckedPlanner(_Listed([on_wide]), max_width=0)
    with pytest.raises(ValueError, match="link"):
        WidthCheckedPlanner(_Listed([on_wide]), link=-0.01)


# ---------------------------------------------------------------------------- the empty check


def test_closing_region_spans_the_open_fingers_inner_faces():
    from sbi_grasp.collision import closing_region
    from sbi_grasp.sim.hand import PANDA_INNER_GAP

    boxes = hand_boxes()
    lo, hi = closing_region(boxes)
    # along the closing axis: the inner gap, centred on the TCP (pybullet's ~1 mm margins)
    np.testing.assert_allclose([lo[1], hi[1]], [-PANDA_INNER_GAP / 2, PANDA_INNER_GAP / 2],
                               atol=0.0015)
    # along x and z: the range both fingers cover
    np.testing.assert_allclose([lo[0], hi[0], lo[2], hi[2]],
                               [boxes[1:, 0, 0].max(), boxes[1:, 1, 0].min(),
                                boxes[1:, 0, 2].max(), boxes[1:, 1, 2].min()])
    with pytest.raises(ValueError, match="two fingers"):
        closing_region(boxes[:2])
    with pytest.raises(ValueError, match="two fingers"):
        closing_region(boxes[[0, 1, 1]])


def test_empty_grasps_are_those_with_no_points_between_the_fingers(block_scene):
    from sbi_grasp.collision import closing_counts

    world, block, cloud = block_scene
    top = TABLE_HEIGHT + 2 * HALF[2]
    grasps = np.stack([
        _top_down(0.15, 0.15, top - 0.02),          # straddles the block
        _top_down(0.25, 0.25, TABLE_HEIGHT + 0.04),  # free air beside it
        _top_down(0.15 + 0.025, 0.15, top - 0.02),  # the fingers' edge over the block's edge
        _top_down(0.15 + 0.04, 0.15, top - 0.02),   # the fingers pass beside the block
    ])
    assert not cloud_collisions(cloud, grasps).any()  # all four are free approaches
    counts = closing_counts(cloud, grasps)
    assert counts[0] > counts[2] > 0 and counts[1] == counts[3] == 0
    sim = GraspSimulator(world)
    out = sim.execute(grasps, [block], finger_force=20.0, lateral_friction=1.0,
                      spinning_friction=1.0)
    reasons = [REASONS[r] for r in out.reason]
    assert reasons[1] == reasons[3] == "empty"
    assert reasons[0] != "empty" and reasons[2] != "empty"


def test_checked_planner_puts_empty_candidates_last(block_scene):
    _, _, cloud = block_scene
    top = TABLE_HEIGHT + 2 * HALF[2]
    ranked = np.stack([_top_down(0.25, 0.25, TABLE_HEIGHT + 0.04),  # free, empty
                       _top_down(0.15, 0.195, top - 0.02),          # collides
                       _top_down(0.15, 0.15, top - 0.02)])          # free, on the block
    rng = np.random.default_rng(0)
    plain = CollisionCheckedPlanner(_Fixed(ranked), backoff=0.0)
    np.testing.assert_array_equal(plain.plan(cloud, rng), ranked[[0, 2, 1]])
    assert plain.last["empty"] is None and plain.last["passed"] == 2
    checked = CollisionCheckedPlanner(_Fixed(ranked), backoff=0.0, empty_points=1)
    np.testing.assert_array_equal(checked.plan(cloud, rng), ranked[[2, 1, 0]])
    np.testing.assert_array_equal(checked.last["empty"], [True, False, False])
    np.testing.assert_array_equal(checked.last["passes"], [False, False, True])
    assert checked.last["passed"] == checked.last["free"] == 1
    assert checked.last["chosen"] == "free"
    only_empty = CollisionCheckedPlanner(_Fixed(ranked[:1]), empty_points=1)
    only_empty.plan(cloud, rng)
    assert only_empty.last["chosen"] == "empty" and only_empty.last["passed"] == 0
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="empty_points"):
            CollisionCheckedPlanner(_Fixed(ranked), empty_points=bad)
