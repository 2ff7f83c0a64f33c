"""Planning-time collision check: the cloud, the completed shapes and the table against the hand."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sbi_grasp.collision import (
    back_off_to_free,
    backed_off,
    cloud_collisions,
    cloud_counts,
    hand_boxes,
    occupancy_collisions,
    swept_points,
)
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN, quat_to_matrix
from sbi_grasp.perception import occupancy_labels
from sbi_grasp.sim.gripper import REASONS, GraspSimulator

HALF = (0.02, 0.02, 0.03)  # the shared block_scene fixture's block (tests/conftest.py)
CENTRE = (0.15, 0.15, TABLE_HEIGHT + HALF[2])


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
    world, block, cloud = block_scene.world, block_scene.block, block_scene.cloud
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
    cloud = block_scene.cloud
    g = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)  # free air above the table
    stray = np.array([[0.25, 0.25 + 0.05, TABLE_HEIGHT + 0.07]])  # one point in a finger
    assert not cloud_collisions(cloud, g[None])[0]
    assert not cloud_collisions(np.concatenate([cloud, stray]), g[None])[0]
    assert cloud_collisions(np.concatenate([cloud, stray]), g[None], min_points=1)[0]


def test_cloud_counts_grow_with_the_margin(block_scene):
    cloud = block_scene.cloud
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


def test_bad_input_is_refused(block_scene):
    cloud = block_scene.cloud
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
        back_off_to_free(cloud, g, backoff=-0.01)
    with pytest.raises(ValueError, match="backoff_step"):
        back_off_to_free(cloud, g, backoff_step=0.0)
    with pytest.raises(ValueError, match="returned"):
        occupancy_collisions(lambda c, q: np.zeros(3), cloud, g)


# ---------------------------------------------------------------------------- occupancy term

def test_occupancy_term_catches_what_the_camera_did_not_see(hidden_scene):
    world, bodies, cloud, meshes = (hidden_scene.world, hidden_scene.bodies, hidden_scene.cloud,
                                    hidden_scene.meshes)
    HIDDEN = hidden_scene.hidden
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

    world, block, cloud = block_scene.world, block_scene.block, block_scene.cloud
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


