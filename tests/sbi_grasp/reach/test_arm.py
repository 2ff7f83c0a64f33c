"""Tests of the arm specs and the arm's collision world."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from sbi_grasp.geometry import TABLE_HEIGHT, TOP_DOWN, pose_matrix, yaw_to_quat
from sbi_grasp.perception import voxel_downsample
from sbi_grasp.reach.arm import ArmWorld, kuka_iiwa, panda_arm
from sbi_grasp.reach.ik import solve_ik
from sbi_grasp.sim.hand import panda_hand, shipped_hand_urdf


def test_panda_tcp_matches_the_simulated_hand():
    # The arm must put its hand link where the free-floating hand's link was.
    hand = panda_hand(path=shipped_hand_urdf())
    np.testing.assert_allclose(panda_arm().T_ee_tcp, hand.T_link_tcp, atol=1e-12)


def test_joint_limits_come_from_the_urdf(panda):
    # panda.urdf: joint 4 in [-3.1416, 0], joint 6 in [-0.0873, 3.8223].
    assert panda.joint_names[3] == "panda_joint4"
    np.testing.assert_allclose([panda.lower[3], panda.upper[3]], [-3.1416, 0.0])
    np.testing.assert_allclose([panda.lower[5], panda.upper[5]], [-0.0873, 3.8223])
    assert panda.within_limits(panda.home)
    assert not panda.in_collision(panda.home)


def test_default_base_reaches_the_workspace_top_down(panda):
    # The module docstring's claim: top-down grasps over the whole workspace footprint, from
    # just above the table to the top of the cube, at several yaws.
    misses = []
    for x in np.linspace(0.0, 0.3, 4):
        for y in np.linspace(0.0, 0.3, 4):
            for z in (TABLE_HEIGHT + 0.03, 0.18, 0.30):
                for yaw in (0.0, math.pi / 2):
                    q = yaw_to_quat(np.array([math.cos(yaw), math.sin(yaw)]))
                    r = solve_ik(panda, np.array([x, y, z, *q]), seed=0)
                    if not r.reachable:
                        misses.append((x, y, z, yaw))
    assert not misses


def test_missing_arm_asset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="cannot load its URDF"):
        ArmWorld(panda_arm(urdf=tmp_path / "nope.urdf"))
    bad = tmp_path / "bad.urdf"
    bad.write_text("this is not a URDF")
    with pytest.raises(RuntimeError, match="cannot load its URDF"):
        ArmWorld(panda_arm(urdf=bad))


def test_wrong_end_effector_link_is_a_clear_error():
    spec = panda_arm()
    spec = type(spec)(**{**spec.__dict__, "ee_link": "no_such_link"})
    with pytest.raises(ValueError, match="no link 'no_such_link'"):
        ArmWorld(spec)


def test_base_pose_out_of_reach_is_detected_at_construction():
    with pytest.raises(ValueError, match="out of reach"):
        ArmWorld(panda_arm(base=(2.0, 0.15, TABLE_HEIGHT)))
    # 1.2 m behind the workspace, given as a 4 x 4 pose facing away: 1.35 m to the centre.
    far = pose_matrix((-1.2, 0.15, TABLE_HEIGHT), (0.0, 0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="out of reach"):
        ArmWorld(panda_arm(base=far))


def test_bad_base_pose_values():
    with pytest.raises(ValueError, match="unit quaternion"):
        panda_arm(base=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 2.0)))
    with pytest.raises(ValueError, match="3 finite numbers"):
        panda_arm(base=(np.nan, 0.0, 0.0))


def test_kuka_iiwa_loads_and_reaches_the_centre():
    with ArmWorld(kuka_iiwa()) as aw:
        assert aw.n == 7 and aw.hand_body is not None
        r = solve_ik(aw, np.array([0.15, 0.15, 0.15, *TOP_DOWN]), seed=0)
        assert r.reachable
        # The carried hand follows the flange: its link frame sits at the hand pose of E.
        pos, _ = aw.world.p.getBasePositionAndOrientation(aw.hand_body)
        T_hand = aw.ee_pose() @ aw.T_ee_hand
        np.testing.assert_allclose(np.asarray(pos), (T_hand @ aw._T_hand_com)[:3, 3], atol=1e-6)


def test_voxel_downsample_gives_cell_centroids():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.05, (500, 3))
    c = voxel_downsample(pts, 0.01)
    keys = np.floor(pts / 0.01).astype(int)
    assert len(c) == len(np.unique(keys, axis=0))
    # every centroid lies in a distinct occupied cell and equals the mean of that cell's points
    ck = np.floor(c / 0.01).astype(int)
    for k, centre in zip(ck[:20], c[:20], strict=True):
        np.testing.assert_allclose(centre, pts[(keys == k).all(1)].mean(0), atol=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        voxel_downsample(np.full((2, 3), np.nan), 0.01)


def test_cloud_collides_with_arm_links_and_corridor_only_excuses_the_hand(panda):
    q = panda.home
    T_tcp = panda.tcp_pose(q)
    # A point 5 mm beyond the tip of the open left finger (y ∈ [0.04, 0.066] of the hand frame,
    # tip 0.025 in front of the TCP): inside the corridor.
    tip = T_tcp[:3, 3] + T_tcp[:3, 1] * 0.05 + T_tcp[:3, 2] * 0.03
    panda.set_points(tip[None])
    try:
        assert any(c[0] == "cloud" for c in panda.contacts(q))
        panda.set_corridor(T_tcp)
        assert not panda.contacts(q)
        # A point at the elbow (link 4 origin) is not excused by the corridor.
        elbow = np.asarray(panda.world.p.getLinkState(panda.body, 3)[4])
        panda.set_points(np.stack([tip, elbow]))
        assert any(c[0] == "cloud" and c[1] not in panda.hand_links for c in panda.contacts(q))
    finally:
        panda.set_points(None)
        panda.set_corridor(None)


def test_arms_read_the_hand_from_the_one_hand_spec(monkeypatch, tmp_path):
    # The hand corridor and the carried hand come from the simulated hand's spec, so a
    # different hand changes both arms without another edit.
    hand = panda_hand()
    np.testing.assert_allclose(panda_arm().hand_box, hand.bounding_box(), atol=1e-12)
    np.testing.assert_allclose(kuka_iiwa().hand_box, hand.bounding_box(), atol=1e-12)
    assert kuka_iiwa().hand_urdf == hand.urdf
    np.testing.assert_allclose(kuka_iiwa().T_ee_tcp,
                               pose_matrix((0.0, 0.0, 0.045), (0, 0, 0, 1)) @ hand.T_link_tcp)
    fat = tmp_path / "fat.urdf"
    text = hand.urdf.read_text()
    # widen every primitive by 1 cm on either side along x
    fat.write_text(re.sub(r'box size="([0-9.]+) ',
                          lambda m: f'box size="{float(m.group(1)) + 0.02:.5f} ', text))
    monkeypatch.setenv("SBI_GRASP_HAND", str(fat))
    wide = panda_arm().hand_box
    assert wide[1][0] == pytest.approx(hand.bounding_box()[1, 0] + 0.01, abs=1e-6)
    assert kuka_iiwa().hand_urdf == fat
