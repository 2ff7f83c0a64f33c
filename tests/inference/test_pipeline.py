"""The planner pipeline: its stages on real pybullet scenes and the shipped networks, the
chooser's rules, and the planner a preset builds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from inference.pipeline import (
    COLLIDES_CLOUD,
    COLLIDES_SHAPES,
    COLLIDES_TABLE,
    EMPTY,
    OVER_WIDE,
    PASSED,
    TOO_WIDE,
    Candidates,
    Chooser,
    CollisionCheck,
    EmptyCheck,
    TwinCheck,
    View,
    WidthCheck,
    load_planner,
)
from sbi_grasp.collision import cloud_collisions, hand_boxes, occupancy_collisions
from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN
from sbi_grasp.sim.gripper import REASONS, GraspSimulator
from sbi_grasp.sim.scene import VGN_GRASP_DYNAMICS


def _top_down(x, y, z):
    return np.array([x, y, z, *TOP_DOWN])


def _checked(cloud, grasps, *checks):
    cands = Candidates.of(np.asarray(grasps, float), "fixed")
    view = View(cloud)
    for check in checks:
        check(view, cands)
    return view, cands


# ----------------------------------------------------------------------------- the checks


def test_the_collision_check_fails_what_collides_and_orders_free_first(block_scene):
    cloud, top = block_scene.cloud, TABLE_HEIGHT + 2 * block_scene.half[2]
    grasps = np.stack([_top_down(0.15, 0.195, top - 0.02),   # a finger on the block
                       _top_down(0.15, 0.15, top - 0.02),    # straddles it: free
                       _top_down(0.25, 0.25, TABLE_HEIGHT + 0.01),  # fingertips in the table
                       _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)])  # free air
    _, c = _checked(cloud, grasps, CollisionCheck(occupancy=False, backoff=0.0))
    assert c.passed.tolist() == [False, True, False, True]
    assert list(c.reason) == [COLLIDES_CLOUD, PASSED, COLLIDES_TABLE, PASSED]
    assert c.check_order().tolist() == [1, 3, 0, 2]
    np.testing.assert_array_equal(c.poses, grasps)  # backoff=0 moves nothing
    assert c.flags["collision"].tolist() == [True, False, True, False]


def test_flagged_candidates_are_backed_off_to_the_nearest_free_pose(block_scene):
    """A top-down grasp 2 cm above the table, its fingers straddling the 6 cm block, has its
    fingertips 6 mm in the table and its palm in the block's top: it is backed off to the first
    2.5 mm step at which the swept hand clears both. The simulator fails the original on the
    approach and lifts the block with the backed-off one."""
    s = block_scene
    low = _top_down(*s.centre[:2], TABLE_HEIGHT + 0.02)
    free = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.06)
    _, c = _checked(s.cloud, [low, free], CollisionCheck(occupancy=False))
    boxes = hand_boxes()
    tip, palm = boxes[:, 1, 2].max(), boxes[0, 1, 2]  # fingertips and palm face, along z_h
    need = max(TABLE_HEIGHT + tip - low[2], TABLE_HEIGHT + 2 * s.half[2] - (low[2] - palm))
    expected = np.ceil(need / 0.0025 - 1e-9) * 0.0025
    assert c.passed.all() and c.backoff[0] == pytest.approx(expected) and c.backoff[1] == 0
    np.testing.assert_allclose(c.poses[0, :3], low[:3] + [0, 0, expected], atol=1e-12)
    np.testing.assert_array_equal(c.poses[0, 3:], low[3:])
    np.testing.assert_array_equal(c.proposed[0], low)
    assert c.check_order().tolist() == [1, 0]  # free first, then the backed-off one
    assert not cloud_collisions(s.cloud, c.poses[:1])[0]
    assert cloud_collisions(s.cloud, c.poses[:1] - [0, 0, 0.0025, 0, 0, 0, 0])[0]  # nearest
    # 1 cm is not enough: the candidate stays where it was, flagged
    _, short = _checked(s.cloud, [low], CollisionCheck(occupancy=False, backoff=0.01))
    assert not short.passed[0] and np.isnan(short.backoff[0])
    np.testing.assert_array_equal(short.poses[0], low)
    sim = GraspSimulator(s.world)
    res = sim.execute(np.stack([low, c.poses[0]]), [s.block], **VGN_GRASP_DYNAMICS)
    reasons = [REASONS[r] for r in res.reason]
    assert reasons[0] in ("collision_pregrasp", "collision_approach")
    assert reasons[1] == "success"


def test_backed_off_candidates_shortest_move_first(block_scene):
    deep = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.005)  # needs 2.25 cm
    shallow = _top_down(0.25, 0.20, TABLE_HEIGHT + 0.02)  # needs 7.5 mm
    _, c = _checked(block_scene.cloud, [deep, shallow], CollisionCheck(occupancy=False))
    np.testing.assert_allclose(c.backoff, [0.0225, 0.0075], atol=1e-12)
    assert c.check_order().tolist() == [1, 0]


def test_backoff_consults_the_completed_shapes(block_scene):
    """Where the completed shapes fill the cloud-free steps, the nearest step they leave free is
    taken (found by bisection): here a phantom slab 3.5 cm thick that the cloud does not see."""
    cloud = block_scene.cloud
    low = _top_down(0.25, 0.25, TABLE_HEIGHT + 0.01)
    ceiling = TABLE_HEIGHT + 0.035

    def phantom(_, queries):
        q = np.asarray(queries)
        near = (np.abs(q[:, 0] - 0.25) < 0.05) & (np.abs(q[:, 1] - 0.25) < 0.12)
        return (near & (q[:, 2] < ceiling)).astype(float)

    _, plain = _checked(cloud, [low], CollisionCheck(occupancy=False))
    _, seen = _checked(cloud, [low], CollisionCheck(occupancy=phantom, backoff=0.06))
    b = seen.poses[0]
    assert seen.passed[0] and b[2] > plain.poses[0, 2] + 0.03
    step = np.array([0, 0, 0.0025, 0, 0, 0, 0])
    assert not occupancy_collisions(phantom, cloud, b[None])[0]
    assert occupancy_collisions(phantom, cloud, (b - step)[None])[0]  # the nearest free step
    # farther than the back-off reaches: flagged, by the completed shapes
    _, short = _checked(cloud, [low], CollisionCheck(occupancy=phantom, backoff=0.03))
    assert not short.passed[0] and short.reason[0] == COLLIDES_TABLE
    _, above = _checked(cloud, [_top_down(0.25, 0.25, ceiling + 0.01)],
                        CollisionCheck(occupancy=phantom, backoff=0.0))
    assert above.reason[0] == COLLIDES_SHAPES


def test_the_occupancy_term_catches_what_the_camera_did_not_see(hidden_scene):
    """A cube behind a wall, out of the camera's view: the cloud check lets a finger onto it
    pass, the completed shapes (here a perfect network's: the true meshes) fail it."""
    from sbi_grasp.perception import occupancy_labels

    cloud, hidden = hidden_scene.cloud, hidden_scene.hidden

    def truth(_, queries):
        return occupancy_labels(hidden_scene.meshes, queries).astype(float)

    grasps = [_top_down(hidden[0], hidden[1] + 0.045, hidden[2] + 0.04),  # a finger onto it
              _top_down(0.06, 0.05, TABLE_HEIGHT + 0.10)]  # free air
    _, blind = _checked(cloud, grasps, CollisionCheck(occupancy=False, backoff=0.0))
    _, seen = _checked(cloud, grasps, CollisionCheck(occupancy=truth, backoff=0.0))
    assert blind.passed.all()
    assert seen.passed.tolist() == [False, True] and seen.reason[0] == COLLIDES_SHAPES
    _, moved = _checked(cloud, grasps, CollisionCheck(occupancy=truth))
    assert moved.passed.all() and moved.poses[0, 2] > grasps[0][2]  # backed off above it
    assert not occupancy_collisions(truth, cloud, moved.poses[:1])[0]


def test_the_empty_check_fails_grasps_that_close_on_nothing(block_scene):
    cloud, top = block_scene.cloud, TABLE_HEIGHT + 2 * block_scene.half[2]
    grasps = [_top_down(0.25, 0.25, TABLE_HEIGHT + 0.04),  # free, empty
              _top_down(0.15, 0.195, top - 0.02),          # collides
              _top_down(0.15, 0.15, top - 0.02),           # free, on the block
              _top_down(0.25, 0.20, TABLE_HEIGHT + 0.005)]  # collides, empty
    _, c = _checked(cloud, grasps, CollisionCheck(backoff=0.0, occupancy=False), EmptyCheck())
    assert c.passed.tolist() == [False, False, True, False]
    assert list(c.reason) == [EMPTY, COLLIDES_CLOUD, PASSED, COLLIDES_TABLE]
    assert c.flags["empty"].tolist() == [True, False, False, True]
    # passed first; then failed by collision only; those closing on nothing last
    assert c.check_order().tolist() == [2, 1, 0, 3]


def test_the_width_check_skips_tops_wider_than_the_hand():
    from sbi_grasp.geometry import quat_from_axis_angle, quat_multiply

    rng = np.random.default_rng(5)
    wide = np.column_stack([rng.uniform(0.08, 0.165, (800, 2)), np.full(800, 0.15)])  # 8.5 cm
    narrow = np.column_stack([rng.uniform(0.19, 0.24, (400, 2)), np.full(400, 0.12)])  # 5 cm
    cloud = np.concatenate([wide, narrow])
    down = np.array([1.0, 0, 0, 0])
    side = quat_multiply(quat_from_axis_angle(np.array([0, 1.0, 0]), np.pi / 2),
                         quat_from_axis_angle(np.array([0, 0, 1.0]), np.pi / 2))  # closes along z
    on_wide, on_narrow = [0.12, 0.12, 0.14, *down], [0.215, 0.215, 0.11, *down]
    tilted = [0.09, 0.15, 0.14, *quat_multiply(  # closing 45° off the horizontal: still across
        quat_from_axis_angle(np.array([1.0, 0, 0]), np.pi / 4), down)]
    view = View(cloud)
    c = Candidates.of(np.array([on_wide, tilted, on_narrow, on_wide]), "fixed")
    chosen, declined, order = Chooser([WidthCheck()])(view, c, rng)
    assert chosen == 2 and declined is None and order[0] == 2
    assert list(c.reason) == [TOO_WIDE, OVER_WIDE, PASSED, PASSED]  # the last never examined
    assert order.tolist() == [2, 3, 0, 1]
    c = Candidates.of(np.array([on_wide, on_wide]), "fixed")
    chosen, declined, _ = Chooser([WidthCheck()])(view, c, rng)
    assert chosen is None and TOO_WIDE in declined and not c.passed.any()
    c = Candidates.of(np.array([[0.12, 0.12, 0.14, *side]]), "fixed")  # closes vertically
    assert Chooser([WidthCheck()])(view, c, rng)[0] == 0


def test_the_twin_check_fails_what_lifts_nothing_there(block_scene):
    """Three candidates: one closing on air beside the block, one with its fingertips in the
    table, one straddling the block. Only the last lifts in the twin (a perfect network's
    block), and only it lifts the real block."""
    s = block_scene

    def block(_, queries):
        return (np.abs(np.asarray(queries) - s.centre) <= s.half).all(-1).astype(float)

    grasps = np.stack([_top_down(0.25, 0.25, TABLE_HEIGHT + 0.06),
                       _top_down(*s.centre[:2], TABLE_HEIGHT + 0.01),
                       _top_down(*s.centre[:2], TABLE_HEIGHT + 0.045)])
    _, c = _checked(s.cloud, grasps, TwinCheck(occupancy=block))
    assert c.passed.tolist() == [False, False, True]
    real = GraspSimulator(s.world).execute(grasps, [s.block], **VGN_GRASP_DYNAMICS)
    assert real.success.tolist() == [False, False, True]
    _, few = _checked(s.cloud, grasps, TwinCheck(occupancy=block, max_candidates=2))
    assert few.passed.tolist() == [False, False, True]  # the third was not tried: it stands
    for bad in ({"max_candidates": 0}, {"density": 0.0}):
        with pytest.raises(ValueError):
            TwinCheck(**bad)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="backoff must"):
        CollisionCheck(backoff=-0.01)
    with pytest.raises(ValueError, match="backoff_step"):
        CollisionCheck(backoff_step=0.0)
    with pytest.raises(TypeError, match="occupancy"):
        CollisionCheck(occupancy="yes")


# ----------------------------------------------------------------------------- the chooser


def test_the_chooser_takes_the_best_scored_passed_candidate_or_falls_back(block_scene):
    cloud, top = block_scene.cloud, TABLE_HEIGHT + 2 * block_scene.half[2]
    grasps = [_top_down(0.15, 0.195, top - 0.02),    # collides
              _top_down(0.15, 0.15, top - 0.02),     # free, on the block
              _top_down(0.152, 0.15, top - 0.02),    # free, on the block
              _top_down(0.25, 0.25, TABLE_HEIGHT + 0.04)]  # free, empty
    view, c = _checked(cloud, grasps, CollisionCheck(backoff=0.0, occupancy=False), EmptyCheck())
    rng = np.random.default_rng(0)
    assert Chooser()(view, c, rng)[0] == 1  # no ranker: the checks' order
    c.score = np.where(c.passed, [0.0, 1.0, 2.0, 0.0], np.nan)
    chosen, declined, order = Chooser(ranked=True)(view, c, rng)
    assert chosen == 2 and order.tolist() == [2, 1, 0, 3]
    chosen, declined, _ = Chooser(ranked=True, min_score=2.5)(view, c, rng)
    assert chosen is None and "below the preset's ranker_min_score" in declined
    assert Chooser(ranked=True, min_score=1.5)(view, c, rng)[0] == 2
    # nothing passed: the first failed by collision only, not one that closes on nothing
    view, none = _checked(cloud, [grasps[3], grasps[0]],
                          CollisionCheck(backoff=0.0, occupancy=False), EmptyCheck())
    assert not none.passed.any()
    assert Chooser()(view, none, rng)[0] == 1
    chosen, declined, _ = Chooser(fallback="none")(view, none, rng)
    assert chosen is None and declined == "no candidate passed the checks"
    empty = Candidates.empty()
    assert Chooser()(View(cloud), empty, rng)[:2] == (None, "no candidate proposed")


# ----------------------------------------------------------------------------- the planner


@pytest.fixture(scope="module")
def default_planner():
    return load_planner()


def test_the_default_plan_is_the_best_scored_passed_candidate(default_planner, packed_view):
    planner = default_planner
    assert planner.name == "packed_6dof:default"
    assert planner.stages() == ["map", "vertical_copy", "collision", "empty", "ranker",
                                "width", "choose"]
    res = planner.plan(packed_view, seed=3)
    n = len(res.candidates)
    assert res.candidates.shape == (n, 7) and n > 20  # the MAP's 20 and their top-down copies
    for field in ("passed", "reason", "score", "stage", "backoff", "log_prob"):
        assert getattr(res, field).shape == (n,), field
    assert set(res.stage) == {"map", "vertical_copy"}
    assert np.isnan(res.log_prob[res.stage == "vertical_copy"]).all()
    assert np.isfinite(res.log_prob[res.stage == "map"]).all()
    assert res.grasp is not None and res.declined is None
    c = res.chosen
    np.testing.assert_array_equal(res.grasp, res.candidates[c])
    assert res.passed[c] and res.reason[c] == PASSED
    assert res.score[c] == np.nanmax(res.score[res.passed])  # the best-scored passed one
    # scored: every candidate the checks before the ranker passed, and none they failed
    unranked = ~res.passed & ~np.isin(res.reason.astype(str), [TOO_WIDE, OVER_WIDE])
    assert np.isfinite(res.score[res.passed]).all() and np.isnan(res.score[unranked]).all()
    assert (res.reason[res.passed] == PASSED).all() and (res.reason[~res.passed] != PASSED).all()
    assert sorted(res.order.tolist()) == list(range(n)) and res.order[0] == c
    assert set(res.seconds) == {"map", "vertical_copy", "collision", "empty", "ranker",
                                "choose", "total"}
    assert res.preset == "default" and json.loads(res.preset_json)["width_check"] is True
    # the same view and seed: the same plan, with the networks loaded once
    again = planner.plan(packed_view, seed=3)
    np.testing.assert_array_equal(again.candidates, res.candidates)
    assert again.chosen == c
    other = planner.plan(packed_view, seed=4)
    assert other.grasp is not None


def test_the_checks_read_the_planners_own_network(default_planner, block_scene):
    view = View(block_scene.cloud, default_planner.model)
    prob = view.occupancy_probability(block_scene.cloud,
                                      np.array([block_scene.centre, (0.05, 0.25, 0.2)]))
    assert prob[0] > 0.5 > prob[1]  # the network completes the block, not the air beside it
    before = view.posterior
    view.occupancy_probability(block_scene.cloud, np.array([block_scene.centre]))
    assert view.posterior is before  # encoded once per view


def test_a_view_is_declined_with_its_reason(tmp_path, block_scene):
    """The bare heuristic with the width check, on a box wider than the hand: its only
    candidate fails the check and the view is declined; without the check it is chosen."""
    import pybullet

    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.camera import CameraIntrinsics, look_at, render_depth
    from sbi_grasp.sim.world import World

    with World() as world:
        for half, pos in (((0.5, 0.5, 0.025), (0.15, 0.15, TABLE_HEIGHT - 0.025)),
                          ((0.055, 0.055, 0.03), (0.15, 0.15, TABLE_HEIGHT + 0.03))):
            col = world.p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
            world.p.createMultiBody(0, col, basePosition=list(pos))
        intr = CameraIntrinsics()
        T = look_at((0.35, 0.0, 0.6), (0.15, 0.15, 0.05))
        cloud = point_cloud(render_depth(world, intr, T), intr.K, T, np.random.default_rng(0))
    f = tmp_path / "wide.json"
    f.write_text(json.dumps({"format": "sbi_grasp.planner/1", "model": "heuristic",
                             "extends": "bare", "width_check": True}))
    res = load_planner(preset_file=f).plan(cloud, seed=0)
    assert res.grasp is None and res.chosen is None and TOO_WIDE in res.declined
    assert len(res.ranked()) == 0 and not res.passed.any()
    assert load_planner("heuristic", "bare").plan(cloud, seed=0).grasp is not None


def test_the_reachability_check_examines_the_first_candidates(tmp_path, block_scene):
    """The heuristic behind the Panda arm's IK and path check: the block at the workspace's
    centre is reachable from above, so a grasp is chosen and reported reachable; a budget of
    none declines the view."""
    from inference.pipeline import ReachCheck

    f = tmp_path / "reach.json"
    f.write_text(json.dumps({"format": "sbi_grasp.planner/1", "model": "heuristic",
                             "extends": "default", "reachability": True}))
    planner = load_planner(preset_file=f)
    try:
        assert planner.stages()[-2:] == ["reach", "choose"]
        res = planner.plan(block_scene.cloud, seed=0)
        assert res.grasp is not None and res.reason[res.chosen] == PASSED
        view = View(block_scene.cloud)
        c = Candidates.of(res.candidates, "fixed")
        none = ReachCheck(budget=0)
        try:
            chosen, declined, _ = Chooser([none])(view, c, np.random.default_rng(0))
        finally:
            none.close()
        assert chosen is None and "not examined" in declined
    finally:
        planner.close()
