"""Packed and pile scenes: seeding, plausibility, exact rebuilds from the latent, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE, pose_matrix, quat_to_matrix
from sbi_grasp.sim.assets import PybulletRandomObjects, UrdfFolder, object_set
from sbi_grasp.sim.scene import PILE_BOX_INNER_WIDTH, Scene, SceneLatent, build_scene
from sbi_grasp.sim.world import World

VGN_PACKED = Path("/work/shared/assets/vgn/packed")
needs_vgn = pytest.mark.skipif(not VGN_PACKED.is_dir(),
                               reason=f"VGN object sets not available at {VGN_PACKED}")
# Objects may press into each other or the table by pybullet's contact slop (about 1 mm).
MAX_PENETRATION = 0.002
# pybullet's getAABB pads the rotated local box by its margins (about 5 mm).
AABB_TOL = 0.006


@pytest.fixture(scope="module")
def objects():
    return PybulletRandomObjects("train")


@pytest.fixture
def world():
    with World() as w:
        yield w


def _tilt(quat) -> float:
    """Angle (rad) between an object's z axis and the world's z axis."""
    return float(math.acos(np.clip(quat_to_matrix(np.asarray(quat))[2, 2], -1.0, 1.0)))


def _check_plausible(scene: Scene) -> list[float]:
    """Assert objects are inside the workspace and not interpenetrating; return tilts (deg)."""
    p = scene.world.p
    ids = scene.object_ids
    assert len(ids) == scene.latent.n_objects <= scene.latent.n_requested
    tilts = []
    for i, a in enumerate(ids):
        pos, quat = scene.world.body_pose(a)
        assert np.all(pos >= 0) and np.all(pos <= WORKSPACE_SIZE), pos
        assert pos[2] > TABLE_HEIGHT
        tilts.append(math.degrees(_tilt(quat)))
        for b in ids[i + 1:] + [scene.table_id]:
            closest = p.getClosestPoints(a, b, 0.0)
            assert min((c[8] for c in closest), default=1.0) >= -MAX_PENETRATION
    return tilts


def test_same_seed_same_latent_and_json_round_trip(world, objects):
    a = build_scene(world, objects, np.random.default_rng(7), n_objects=4).latent
    b = build_scene(world, objects, np.random.default_rng(7), n_objects=4).latent
    c = build_scene(world, objects, np.random.default_rng(8), n_objects=4).latent
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != c.to_dict()
    text = json.dumps(a.to_dict())
    again = SceneLatent.from_dict(json.loads(text))
    assert again == a
    assert again.n_objects == len(again.object_names) == a.poses_array().shape[0]


def test_placements_follow_the_packed_protocol(world, objects):
    # without settling, the placements themselves are visible: upright, 2 mm above the table,
    # inside the placement square of the table frame, and apart from each other
    scene = build_scene(world, objects, np.random.default_rng(2), n_objects=5,
                        placement_attempts=50, settle_max_steps=0)
    assert scene.latent.n_objects == 5
    T_table_ws = np.linalg.inv(scene.latent.T_ws_table)
    for mesh, pose in zip(scene.posed_meshes(), scene.latent.poses_array(), strict=True):
        assert _tilt(pose[3:]) < 1e-6
        assert mesh.bounds[0, 2] == pytest.approx(TABLE_HEIGHT + 0.002, abs=1e-6)
        uv = T_table_ws[:3, :3] @ pose[:3] + T_table_ws[:3, 3]
        assert np.all(np.abs(uv[:2]) <= 0.07 + 1e-9)
    _check_plausible(scene)


def test_scenes_are_physically_plausible(world, objects):
    tilts = []
    for seed in range(5):
        scene = build_scene(world, objects, np.random.default_rng(seed), n_objects=5)
        assert scene.latent.n_objects >= 1
        tilts += _check_plausible(scene)
        # settled: a further second of physics moves nothing by more than 2 mm
        before = scene.object_poses()
        world.step(240)
        assert np.abs(scene.object_poses()[:, :3] - before[:, :3]).max() < 0.002
    # blobs are placed upright; those with a rounded base roll over. Over 20 scenes 72 % end
    # within 30 degrees of upright; 40 % leaves three binomial standard deviations for ~20 objects
    assert np.mean(np.asarray(tilts) < 30.0) > 0.4


def test_from_latent_rebuilds_the_settled_scene(objects):
    with World() as w1, World() as w2:
        scene = build_scene(w1, objects, np.random.default_rng(3), n_objects=5)
        rebuilt = Scene.from_latent(w2, SceneLatent.from_dict(scene.latent.to_dict()))
        assert rebuilt.latent == scene.latent
        assert [rebuilt.specs[b].name for b in rebuilt.object_ids] == list(
            scene.latent.object_names)
        assert np.allclose(rebuilt.object_poses(), scene.object_poses(), atol=1e-9)
        assert np.allclose(rebuilt.object_poses(), scene.latent.poses_array(), atol=1e-9)
        for a, b in zip(scene.posed_meshes(), rebuilt.posed_meshes(), strict=True):
            assert np.allclose(a.vertices, b.vertices, atol=1e-9)
        for body in rebuilt.object_ids:
            dynamics = w2.p.getDynamicsInfo(body, -1)
            assert dynamics[1] == pytest.approx(scene.latent.lateral_friction)
            assert dynamics[7] == pytest.approx(scene.latent.spinning_friction)


def test_posed_meshes_match_pybullet_bounds(world, objects):
    scene = build_scene(world, objects, np.random.default_rng(11), n_objects=5)
    meshes = scene.posed_meshes()
    assert len(meshes) == len(scene.object_ids) >= 2
    for body, mesh, parts in zip(scene.object_ids, meshes, scene.posed_parts(), strict=True):
        aabb = np.asarray(world.p.getAABB(body))
        spec = scene.specs[body]
        pos, quat = world.body_pose(body)
        T_ws_base = pose_matrix(pos, quat)
        local = spec.load_collision_mesh()
        local.apply_transform(np.linalg.inv(spec.T_link_base))
        # the tight mesh bounds lie inside pybullet's box
        assert np.all(mesh.bounds[0] >= aabb[0] - 1e-6) and np.all(mesh.bounds[1] <= aabb[1] + 1e-6)
        # pybullet's box is the rotated local box of the mesh
        corners = np.array([[local.bounds[i, 0], local.bounds[j, 1], local.bounds[k, 2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        corners = corners @ T_ws_base[:3, :3].T + T_ws_base[:3, 3]
        box = np.stack([corners.min(0), corners.max(0)])
        # same padding on both sides: the box is centred exactly where pybullet's is
        pad_low, pad_high = box[0] - aabb[0], aabb[1] - box[1]
        assert np.allclose(pad_low, pad_high, atol=2e-4)
        assert np.all(pad_low > -1e-6) and np.all(pad_low < AABB_TOL)
        assert sum(len(p.faces) for p in parts) == len(mesh.faces)
        # every object rests on something: its lowest point is near the table top or above it
        assert mesh.bounds[0, 2] > TABLE_HEIGHT - MAX_PENETRATION


def test_remove_object(world, objects):
    scene = build_scene(world, objects, np.random.default_rng(5), n_objects=3)
    n = len(scene.object_ids)
    victim = scene.object_ids[0]
    scene.remove_object(victim)
    assert victim not in scene.object_ids and len(scene.posed_meshes()) == n - 1
    assert world.p.getNumBodies() == n  # the table and the remaining objects
    with pytest.raises(ValueError, match="not an object"):
        scene.remove_object(victim)
    with pytest.raises(ValueError, match="not an object"):
        scene.remove_object(scene.table_id)


def test_prior_draws_stay_in_their_supports(world, objects):
    seen_n = set()
    for seed in range(12):
        latent = build_scene(world, objects, np.random.default_rng(seed),
                             placement_attempts=1).latent
        seen_n.add(latent.n_requested)
        assert latent.n_requested >= 1 and latent.n_objects <= 1
        assert 1.0 <= latent.lateral_friction <= 2.0
        # η ~ N(0.002, 0.0001²): 6 standard deviations either side
        assert 0.0014 < latent.spinning_friction / latent.lateral_friction < 0.0026
        assert 17.5 <= latent.finger_force <= 20.0
        x, y, yaw = latent.table_pose
        assert abs(x) < 0.048 and abs(y) < 0.048  # 6 standard deviations of 0.008 m
        assert abs(yaw) <= math.radians(5.0)
        assert 0 <= latent.noise_seed < 2**31
    assert len(seen_n) > 2  # N ~ Pois(4) + 1 varies


def test_bad_input(world, objects):
    rng = np.random.default_rng(0)
    with pytest.raises(TypeError, match="Generator"):
        build_scene(world, objects, 0)
    with pytest.raises(TypeError, match="ObjectSet"):
        build_scene(world, ["not", "a", "set"], rng)
    with pytest.raises(ValueError, match="n_objects"):
        build_scene(world, objects, rng, n_objects=0)
    with pytest.raises(ValueError, match="placement_attempts"):
        build_scene(world, objects, rng, placement_attempts=0)
    good = build_scene(world, objects, rng, n_objects=2).latent.to_dict()
    with pytest.raises(ValueError, match="missing keys.*finger_force"):
        SceneLatent.from_dict({k: v for k, v in good.items() if k != "finger_force"})
    with pytest.raises(ValueError, match="unknown keys"):
        SceneLatent.from_dict({**good, "colour": "red"})
    with pytest.raises(ValueError, match="n_objects"):
        SceneLatent.from_dict({**good, "n_objects": 9})
    with pytest.raises(ValueError, match="object_poses"):
        SceneLatent.from_dict({**good, "object_poses": [[0.0] * 6] * len(good["object_names"])})
    with pytest.raises(TypeError, match="SceneLatent"):
        Scene.from_latent(world, good)


@needs_vgn
@pytest.mark.parametrize("split", ["train", "test"])
def test_vgn_packed_scenes(world, split):
    objects = object_set(VGN_PACKED, split)
    placed, tilts = [], []
    for seed in range(3):
        scene = build_scene(world, objects, np.random.default_rng(seed), n_objects=5)
        tilts += _check_plausible(scene)
        placed.append(scene.latent.n_objects)
        for mesh in scene.posed_meshes():
            assert mesh.bounds[0, 2] > TABLE_HEIGHT - MAX_PENETRATION
    assert max(placed) >= 2
    # VGN's objects stand on flat bases: 96 % of them end within 30 degrees of upright over 20
    # scenes; a tall one occasionally topples. 70 % is three standard deviations below for ~11.
    assert np.mean(np.asarray(tilts) < 30.0) > 0.7


def test_pile_scenes_drop_objects_into_a_box_that_is_then_removed(world, objects):
    tilts, spreads = [], []
    for seed in range(3):
        scene = build_scene(world, objects, np.random.default_rng(seed), n_objects=5,
                            scenario="pile")
        assert scene.latent.scenario == "pile"
        # the four walls are gone: only the table and the objects remain
        assert world.p.getNumBodies() == 1 + len(scene.object_ids)
        assert scene.latent.n_objects >= 3
        tilts += _check_plausible(scene)
        before = scene.object_poses()
        world.step(240)
        assert np.abs(scene.object_poses()[:, :3] - before[:, :3]).max() < 0.002
        # dropped into the middle third, the heap stays near the table centre
        T_table_ws = np.linalg.inv(scene.latent.T_ws_table)
        uv = before[:, :3] @ T_table_ws[:3, :3].T + T_table_ws[:3, 3]
        spreads.append(np.abs(uv[:, :2]).max())
        rebuilt = Scene.from_latent(world, SceneLatent.from_dict(scene.latent.to_dict()))
        assert rebuilt.latent.scenario == "pile"
        assert np.allclose(rebuilt.object_poses(), before, atol=1e-9)
    # random drop orientations: unlike packed scenes, most objects do not stand upright (in 15
    # objects about 80 % end more than 10 degrees from upright; half leaves a wide margin)
    assert np.mean(np.asarray(tilts) > 10.0) > 0.5
    assert max(spreads) < PILE_BOX_INNER_WIDTH / 2


def test_pile_and_packed_share_the_prior_draws_and_scale_like_vgn(world, tmp_path):
    box = trimesh.creation.box(extents=[0.05, 0.04, 0.03])
    box.export(tmp_path / "block_collision.obj")
    (tmp_path / "block.urdf").write_text(_URDF.format(name="block"))
    folder = UrdfFolder(tmp_path)  # VGN's packed scale U(0.7, 0.9) by default
    for seed in range(3):
        packed = build_scene(world, folder, np.random.default_rng(seed), n_objects=3).latent
        pile = build_scene(world, folder, np.random.default_rng(seed), n_objects=3,
                           scenario="pile").latent
        assert pile.table_pose == packed.table_pose
        assert pile.lateral_friction == packed.lateral_friction
        assert pile.noise_seed == packed.noise_seed
        assert all(0.7 <= s <= 0.9 for s in packed.scales)
        assert all(0.8 <= s <= 1.0 for s in pile.scales)  # VGN's pile scale


_URDF = """<?xml version="1.0"?>
<robot name="{name}"><link name="base_link">
  <inertial><mass value="0.1"/>
    <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
  <collision><geometry><mesh filename="{name}_collision.obj"/></geometry></collision>
</link></robot>
"""


def test_pile_bad_input(world, objects, tmp_path):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown scenario 'heap'.*packed, pile"):
        build_scene(world, objects, rng, scenario="heap")
    big = trimesh.creation.box(extents=[0.40, 0.05, 0.05])  # longer than the floor's diagonal
    big.export(tmp_path / "plank_collision.obj")
    (tmp_path / "plank.urdf").write_text(_URDF.format(name="plank"))
    with pytest.raises(ValueError, match="'plank'.*too large for the pile box"):
        build_scene(world, UrdfFolder(tmp_path), rng, n_objects=2, scenario="pile")
    # the packed scenario has no box: the same plank is placed
    assert build_scene(world, UrdfFolder(tmp_path, scale=0.5), rng, n_objects=1).latent.n_objects
    # a long, thin object (a table leg, 0.28 m) lies across the box's floor and is dropped
    leg_dir = tmp_path / "leg"
    leg_dir.mkdir()
    trimesh.creation.box(extents=[0.28, 0.03, 0.03]).export(leg_dir / "leg_collision.obj")
    (leg_dir / "leg.urdf").write_text(_URDF.format(name="leg"))
    assert build_scene(world, UrdfFolder(leg_dir), rng, n_objects=1,
                       scenario="pile").latent.n_objects == 1


def test_cli_scenario_is_recorded_and_checked(tmp_path):
    from click.testing import CliRunner

    from sbi_grasp.cli import main

    out = tmp_path / "ds"
    args = ["simulate", "--scenes", "1", "--grasps-per-scene", "2", "--n-objects", "2",
            "--occupancy-uniform", "8", "--occupancy-surface", "8", "--out", str(out)]
    result = CliRunner().invoke(main, [*args, "--scenario", "pile"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["config"]["scenario"] == "pile"
    from sbi_grasp.data.generate import load_dataset

    latent = json.loads(str(load_dataset(out)["latent"][0]))
    assert latent["scenario"] == "pile"
    bad = CliRunner().invoke(main, [*args, "--scenario", "heap"])
    assert bad.exit_code == 2 and "'heap' is not one of 'packed', 'pile'" in bad.output
    bad = CliRunner().invoke(main, ["train", "--run-dir", str(tmp_path / "r"), "--scenario", "x"])
    assert bad.exit_code == 2 and "'x' is not one of 'packed', 'pile'" in bad.output


def test_nearest_object_is_the_one_holding_or_nearest_the_point(world, objects):
    scene = build_scene(world, objects, np.random.default_rng(5), n_objects=3)
    assert len(scene.object_ids) >= 2
    for body, parts in zip(scene.object_ids, scene.posed_parts(), strict=True):
        piece = max(parts, key=lambda m: m.volume)
        # the centre of a convex piece is inside it, so inside this body and no other's
        assert scene.nearest_object(piece.centroid) == body
        # 3 cm straight above the body's top: nearer to it than to any neighbour's shape
        top = max(m.vertices[:, 2].max() for m in parts)
        above = np.array([*piece.centroid[:2], top + 0.03])
        others = [m for b, ps in zip(scene.object_ids, scene.posed_parts(), strict=True)
                  if b != body for m in ps]
        nearest_other = min(float(np.linalg.norm(m.nearest.on_surface([above])[0][0] - above))
                            for m in others)
        if nearest_other > 0.035:  # a neighbour as close is a fair tie; skip it
            assert scene.nearest_object(above) == body
    for body in list(scene.object_ids):
        scene.remove_object(body)
    assert scene.nearest_object([0.15, 0.15, 0.1]) is None
