"""Object sets: URDF parsing, collision geometry against pybullet, the embedded default set."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet
import pytest
import trimesh

from sbi_grasp.sim.assets import (
    OBJECTS_ENV_VAR,
    ObjectSet,
    ObjectSpec,
    PybulletRandomObjects,
    UrdfFolder,
    object_set,
)
from sbi_grasp.sim.world import World

VGN_PACKED = Path("/work/shared/assets/vgn/packed")
needs_vgn = pytest.mark.skipif(not VGN_PACKED.is_dir(),
                               reason=f"VGN object sets not available at {VGN_PACKED}")
# pybullet's getAABB pads each side by its margins (about 5 mm for convex hulls).
AABB_TOL = 0.006
# pybullet keeps a 1 mm collision margin around convex hulls; probes have a 0.1 mm radius.
MARGIN_TOL = 0.0015


def rotated_box_bounds(local_bounds: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Bounds ``(2, 3)`` of the box ``local_bounds`` moved by ``T``: how pybullet builds an AABB.

    Pybullet's ``getAABB`` is the axis-aligned box around the body's local AABB after rotation
    (plus a margin), not the tight box of the rotated mesh.
    """
    corners = np.array([[local_bounds[i, 0], local_bounds[j, 1], local_bounds[k, 2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    corners = corners @ T[:3, :3].T + T[:3, 3]
    return np.stack([corners.min(0), corners.max(0)])


def _write_object(folder: Path, name: str, mesh: trimesh.Trimesh, *, mesh_scale: str = "1 1 1",
                  collision_origin: str = "", inertial_origin: str = "",
                  mass: float = 0.1) -> Path:
    mesh.export(folder / f"{name}_collision.obj")
    urdf = folder / f"{name}.urdf"
    urdf.write_text(f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="base_link">
    <inertial>{inertial_origin}<mass value="{mass}"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <collision>{collision_origin}
      <geometry><mesh filename="{name}_collision.obj" scale="{mesh_scale}"/></geometry>
    </collision>
  </link>
</robot>
""")
    return urdf


def _posed_in_pybullet(world: World, spec: ObjectSpec, position, quat) -> tuple[np.ndarray, int]:
    """Load ``spec`` with its link frame at (position, quat); return the posed mesh and body."""
    body = world.load_urdf(spec.urdf, position, quat, scale=spec.scale)
    pos, orn = world.body_pose(body)
    T_ws_base = np.eye(4)
    T_ws_base[:3, :3] = np.asarray(world.p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    T_ws_base[:3, 3] = pos
    mesh = spec.load_collision_mesh()
    mesh.apply_transform(T_ws_base @ np.linalg.inv(spec.T_link_base))
    return mesh, body


def _distances_to_body(world: World, body: int, points: np.ndarray) -> np.ndarray:
    """Signed distances from pybullet's collision geometry of ``body`` to ``points: (n, 3)``."""
    probe = world.p.createMultiBody(
        0.0, world.p.createCollisionShape(pybullet.GEOM_SPHERE, radius=1e-4))
    out = []
    for point in points:
        world.p.resetBasePositionAndOrientation(probe, point.tolist(), [0, 0, 0, 1])
        closest = world.p.getClosestPoints(body, probe, 0.05)
        out.append(min(c[8] for c in closest) if closest else np.inf)
    world.remove_body(probe)
    return np.asarray(out)


def test_mesh_scale_origins_and_global_scaling_match_pybullet(tmp_path):
    box = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    urdf = _write_object(tmp_path, "block", box, mesh_scale="2 1 0.5",
                         collision_origin='<origin xyz="0.01 0 0.02" rpy="0 0 0.5"/>',
                         inertial_origin='<origin xyz="0.03 -0.01 0" rpy="0 0 0"/>')
    spec = ObjectSpec.from_urdf(urdf, scale=1.5)
    assert spec.mesh_scale == (2.0, 1.0, 0.5)
    assert spec.collision_mesh == (tmp_path / "block_collision.obj").resolve()
    with World() as world:
        mesh, body = _posed_in_pybullet(world, spec, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0))
        lo, hi = (np.asarray(a) for a in world.p.getAABB(body))
        distances = _distances_to_body(world, body, np.concatenate(
            [mesh.vertices, mesh.sample(40, seed=np.random.default_rng(1))]))
        # pushed 5 mm outwards, the probes must be 5 mm away from the body
        outside = mesh.vertices + 0.005 * mesh.vertex_normals
        far = _distances_to_body(world, body, outside)
    # the mesh lies inside pybullet's padded box and on the simulated surface: every distance is
    # the same -1.1 mm (pybullet's 1 mm collision margin plus the 0.1 mm probe), so a wrong scale,
    # offset or rotation would spread them by far more than 0.3 mm
    assert np.all(mesh.bounds[0] >= lo - 1e-6) and np.all(mesh.bounds[1] <= hi + 1e-6)
    assert np.abs(distances).max() < MARGIN_TOL
    assert np.ptp(distances) < 3e-4
    assert np.all(far > 0.005 - MARGIN_TOL)
    # the base frame pybullet reports is the (scaled) inertial frame, not the link frame
    assert np.allclose(spec.T_link_base[:3, 3], [0.045, -0.015, 0.0])


def test_parts_are_the_convex_hulls_pybullet_collides_with():
    spec = PybulletRandomObjects("train").objects[3]
    parts = spec.load_collision_parts()
    assert len(parts) > 1 and all(p.is_convex and p.is_watertight for p in parts)
    rng = np.random.default_rng(0)
    with World() as world:
        mesh, body = _posed_in_pybullet(world, spec, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        distances = _distances_to_body(world, body, mesh.sample(60, seed=rng))
    # points on a piece's surface (which may lie inside another piece) are never outside the
    # simulated body, and most lie on its surface (up to the margin)
    assert max(distances) < 1e-4
    assert np.median(np.abs(distances)) < MARGIN_TOL


def test_pybullet_default_is_deterministic_split_and_fits_the_gripper():
    train, test = PybulletRandomObjects("train"), PybulletRandomObjects("test")
    again = PybulletRandomObjects("train")
    assert isinstance(train, ObjectSet)
    assert [o.name for o in train.objects] == [o.name for o in again.objects]
    assert len(train.objects) == 80 and len(test.objects) == 20
    assert not {o.name for o in train.objects} & {o.name for o in test.objects}
    for spec in train.objects + test.objects:
        extents = spec.load_collision_mesh().extents
        assert min(extents[0], extents[1]) <= 0.06 + 1e-9
        assert 0.02 - 1e-9 <= extents[2] <= 0.10 + 1e-9
        assert 0 < spec.scale <= 1.0


def test_object_set_resolution(tmp_path, monkeypatch):
    monkeypatch.delenv(OBJECTS_ENV_VAR, raising=False)
    assert isinstance(object_set(), PybulletRandomObjects)
    assert object_set(split="test").name == "pybullet_random/test"
    for split in ("train", "test"):
        (tmp_path / split).mkdir()
        _write_object(tmp_path / split, f"cube_{split}", trimesh.creation.box(extents=[0.04] * 3))
    monkeypatch.setenv(OBJECTS_ENV_VAR, str(tmp_path))
    chosen = object_set(split="test")
    assert isinstance(chosen, UrdfFolder)
    assert [o.name for o in chosen.objects] == ["cube_test"]
    assert [o.name for o in object_set(tmp_path / "train", split="test").objects] == ["cube_train"]


def test_scale_argument(tmp_path):
    _write_object(tmp_path, "cube", trimesh.creation.box(extents=[0.04] * 3))
    assert UrdfFolder(tmp_path).scale_range == (0.7, 0.9)
    assert UrdfFolder(tmp_path, scale=1.0).scale_range == (1.0, 1.0)
    with pytest.raises(ValueError, match="scale range"):
        UrdfFolder(tmp_path, scale=(0.9, 0.7))
    with pytest.raises(TypeError, match="scale"):
        UrdfFolder(tmp_path, scale="big")


def test_bad_input_names_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="object folder not found"):
        object_set(tmp_path / "missing")
    with pytest.raises(ValueError, match="empty object set"):
        UrdfFolder(tmp_path)
    with pytest.raises(ValueError, match="split"):
        object_set(tmp_path, split="val")
    with pytest.raises(TypeError):
        object_set(42)
    urdf = _write_object(tmp_path, "ghost", trimesh.creation.box(extents=[0.04] * 3))
    (tmp_path / "ghost_collision.obj").unlink()
    with pytest.raises(FileNotFoundError, match="ghost_collision.obj"):
        UrdfFolder(tmp_path)
    (tmp_path / "ghost_collision.obj").write_text("this is not a mesh\nf 1 2 3\n")
    spec = ObjectSpec.from_urdf(urdf)
    with pytest.raises(ValueError, match="ghost_collision.obj"):
        spec.load_collision_mesh()
    (tmp_path / "ghost_collision.obj").write_text("# nothing here\n")
    with pytest.raises(ValueError, match="ghost_collision.obj.*empty"):
        ObjectSpec.from_urdf(urdf).with_scale(2.0).load_collision_mesh()
    (tmp_path / "broken.urdf").write_text("<robot><link>")
    with pytest.raises(ValueError, match="broken.urdf"):
        ObjectSpec.from_urdf(tmp_path / "broken.urdf")
    with pytest.raises(ValueError, match="scale"):
        spec.with_scale(-1.0)


@needs_vgn
def test_vgn_packed_sets():
    train, test = object_set(VGN_PACKED, "train"), object_set(VGN_PACKED, "test")
    assert len(train.objects) == 114 and len(test.objects) == 16
    assert not {o.name for o in train.objects} & {o.name for o in test.objects}
    names = {o.name for o in test.objects}
    assert {"master_chef_can", "cracker_box", "wooden_block"} <= names
    with World() as world:
        for spec in test.objects[::5]:
            spec = spec.with_scale(0.8)
            mesh, body = _posed_in_pybullet(world, spec, (0.15, 0.15, 0.3),
                                            (0.0, 0.0, 0.3826834, 0.9238795))
            aabb = np.asarray(world.p.getAABB(body))
            T_ws_link = np.eye(4)
            T_ws_link[:3, :3] = np.asarray(world.p.getMatrixFromQuaternion(
                world.body_pose(body)[1])).reshape(3, 3)
            T_ws_link[:3, 3] = world.body_pose(body)[0]
            box = rotated_box_bounds(spec.load_collision_mesh().bounds, T_ws_link)
            assert np.all(mesh.bounds[0] >= aabb[0]) and np.all(mesh.bounds[1] <= aabb[1])
            # same padding on both sides: the box is centred exactly where pybullet's is
            pad_low, pad_high = box[0] - aabb[0], aabb[1] - box[1]
            assert np.allclose(pad_low, pad_high, atol=2e-4)
            assert np.all(pad_low > -1e-6) and np.all(pad_low < AABB_TOL)


def test_a_mass_far_outside_the_set_is_named_in_a_warning(tmp_path, recwarn):
    box = trimesh.creation.box(extents=[0.04] * 3)
    for k, mass in enumerate([0.05, 0.1, 0.2, 0.4]):
        _write_object(tmp_path, f"ok{k}", box, mass=mass)
    folder = UrdfFolder(tmp_path)
    assert not [w for w in recwarn if "mass" in str(w.message)]
    assert sorted(o.mass for o in folder.objects) == [0.05, 0.1, 0.2, 0.4]
    _write_object(tmp_path, "anvil", box, mass=500.0)  # kilograms typed as grams' worth
    with pytest.warns(UserWarning, match=r"anvil\.urdf has mass 500 kg, far outside"):
        UrdfFolder(tmp_path)
    (tmp_path / "anvil.urdf").unlink()
    _write_object(tmp_path, "static", box, mass=0.0)
    with pytest.warns(UserWarning, match=r"static\.urdf has mass 0.0.*static"):
        UrdfFolder(tmp_path)
