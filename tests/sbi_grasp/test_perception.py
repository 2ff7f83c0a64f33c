"""Tests of depth back-projection, point-cloud extraction and occupancy labels."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet
import pytest
import torch
import trimesh

from sbi_grasp.geometry import Workspace
from sbi_grasp.perception import (
    MIN_OBJECT_POINTS,
    EmptyCloudError,
    TooFewPointsError,
    camera_pose_matrix,
    check_point_cloud,
    cloud_from_depth,
    depth_to_points,
    object_points,
    occupancy_labels,
    occupancy_samples,
    point_cloud,
    prepare_cloud,
    read_cloud,
    read_depth,
    resample_points,
    sample_surface,
    table_depth_scale,
    winding_number,
)
from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, look_at, render_depth
from sbi_grasp.sim.world import World

TABLE_TOP = 0.05
BOX_HALF = np.array([0.03, 0.04, 0.05])
BOX_POS = np.array([0.15, 0.13, TABLE_TOP + 0.05])
BOX_YAW = 0.5


def add_box(p, half_extents, position, yaw=0.0) -> int:
    col = p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half_extents))
    vis = p.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half_extents))
    return p.createMultiBody(0.0, col, vis, basePosition=list(position),
                             baseOrientation=pybullet.getQuaternionFromEuler((0, 0, yaw)))


def rot_z(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_sdf(points, centre, half, R):
    """Analytic signed distance to a box (negative inside)."""
    q = np.abs((points - centre) @ R) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(q.max(-1), 0.0)


@pytest.fixture(scope="module")
def table_world():
    world = World()
    add_box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, TABLE_TOP - 0.025))
    yield world
    world.close()


@pytest.fixture(scope="module")
def box_scene():
    """A box on the table, rendered without noise (its own world)."""
    with World() as world:
        add_box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, TABLE_TOP - 0.025))
        box = add_box(world.p, BOX_HALF, BOX_POS, BOX_YAW)
        intr = CameraIntrinsics()
        T = look_at((0.5, -0.2, 0.5), (0.15, 0.15, 0.05))
        depth, seg = render_depth(world, intr, T, return_segmentation=True)
    return intr, T, depth, seg, box


# ----------------------------------------------------------------------------- back-projection


def test_depth_to_points_round_trip():
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0.0, 30.5], [0.0, 520.0, 22.0], [0.0, 0.0, 1.0]])
    depth = rng.uniform(0.3, 1.0, (40, 60))
    depth[rng.random(depth.shape) < 0.2] = 0.0
    T = look_at((0.6, -0.3, 0.7), (0.1, 0.2, 0.0))
    pts = depth_to_points(depth, K, T)
    assert pts.shape == ((depth > 0).sum(), 3)
    # Project back into the camera: pixel coordinates and depths are recovered.
    p_cam = (pts - T[:3, 3]) @ T[:3, :3]
    uvw = p_cam @ K.T
    v, u = np.nonzero(depth > 0)
    np.testing.assert_allclose(uvw[:, 0] / uvw[:, 2], u, atol=1e-9)
    np.testing.assert_allclose(uvw[:, 1] / uvw[:, 2], v, atol=1e-9)
    np.testing.assert_allclose(p_cam[:, 2], depth[v, u], atol=1e-12)


def test_depth_to_points_errors():
    K, T = CameraIntrinsics().K, np.eye(4)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        depth_to_points(np.ones(5), K, T)
    with pytest.raises(ValueError, match="K"):
        depth_to_points(np.ones((4, 4)), K[:2], T)
    with pytest.raises(ValueError, match="T_world_cam"):
        depth_to_points(np.ones((4, 4)), K, np.eye(3))


def test_box_points_lie_on_its_faces(box_scene):
    intr, T, depth, seg, box = box_scene
    R = rot_z(BOX_YAW)
    pts = depth_to_points(np.where(seg == box, depth, 0.0), intr.K, T)
    assert len(pts) > 1000
    # Rendered without noise: within 1 mm of the faces (float32 depth buffer, exact K).
    assert np.abs(box_sdf(pts, BOX_POS, BOX_HALF, R)).max() < 1e-3
    # The cloud the networks see: table removed, everything else on the box.
    cloud = point_cloud(depth, intr.K, T, np.random.default_rng(0))
    assert cloud.shape == (2048, 3) and cloud.dtype == np.float32
    assert np.abs(box_sdf(cloud.astype(float), BOX_POS, BOX_HALF, R)).max() < 1e-3
    check_point_cloud(cloud, num_points=2048)


def test_noisy_box_points(box_scene):
    intr, T, depth, seg, box = box_scene
    R = rot_z(BOX_YAW)
    mask = seg == box
    rng = np.random.default_rng(1)
    noise = DexNoise()
    worst = []
    for _ in range(20):
        noisy = noise.apply(np.where(mask, depth, 0.0), rng)
        pts = depth_to_points(noisy, intr.K, T)
        clean = depth_to_points(np.where(mask, depth, 0.0), intr.K, T)
        # Noise moves each point along its pixel's ray only.
        ray = clean - T[:3, 3]
        np.testing.assert_allclose(np.cross(pts - T[:3, 3], ray), 0.0, atol=1e-6)
        worst.append(np.abs(box_sdf(pts, BOX_POS, BOX_HALF, R)).max())
        # A point moves by |α - 1| Z + |ε| along z; bound it by 5 sd of each part:
        # 5 · 0.0316 · Z + 5 · 0.005 m (a 5-sd Gamma excursion has probability < 1e-5).
        z = depth[mask]
        assert (np.abs(noisy[mask] - z) <= 5 * 0.0316 * z + 5 * 0.005).all()
    # The faces stay recognisable: the median worst-case distance is a few centimetres at
    # most (|α - 1| Z ≈ 0.0316 · 0.6 m ≈ 2 cm at one sd).
    assert np.median(worst) < 0.05


# ----------------------------------------------------------------------------- point clouds


def test_empty_table_is_an_error(table_world):
    intr = CameraIntrinsics()
    T = look_at((0.5, -0.2, 0.5), (0.15, 0.15, 0.05))
    depth = render_depth(table_world, intr, T)
    assert (depth > 0).mean() > 0.5  # the table is seen ...
    with pytest.raises(EmptyCloudError, match="no points"):  # ... and removed
        point_cloud(depth, intr.K, T, np.random.default_rng(0))


@pytest.mark.parametrize("half, expect_more", [((0.004, 0.004, 0.01), False),
                                                ((0.06, 0.06, 0.06), True)])
def test_point_cloud_has_exactly_2048_points(table_world, half, expect_more):
    box = add_box(table_world.p, half, (0.15, 0.15, TABLE_TOP + half[2]))
    try:
        intr = CameraIntrinsics()
        T = look_at((0.45, 0.0, 0.6), (0.15, 0.15, 0.05))
        depth = render_depth(table_world, intr, T)
    finally:
        table_world.remove_body(box)
    objects = object_points(depth_to_points(depth, intr.K, T))
    assert (len(objects) > 2048) == expect_more and len(objects) > 0
    cloud = point_cloud(depth, intr.K, T, np.random.default_rng(0))
    assert cloud.shape == (2048, 3) and cloud.dtype == np.float32
    unique = np.unique(cloud, axis=0)
    if expect_more:  # a subset without replacement
        assert len(unique) == 2048
    else:  # every point at least once, the rest repeated
        assert len(unique) == len(np.unique(objects.astype(np.float32), axis=0))
    check_point_cloud(cloud)


def test_resample_points():
    rng = np.random.default_rng(0)
    pts = rng.random((10, 3))
    out = resample_points(pts, 25, rng)
    assert out.shape == (25, 3)
    assert {tuple(p) for p in out} == {tuple(p) for p in pts}
    out = resample_points(pts, 4, rng)
    assert len({tuple(p) for p in out}) == 4
    with pytest.raises(ValueError, match="no points"):
        resample_points(np.zeros((0, 3)), 4, rng)
    with pytest.raises(ValueError, match="positive"):
        resample_points(pts, 0, rng)
    with pytest.raises(TypeError, match="Generator"):
        resample_points(pts, 4, 0)


def test_object_points_segmentation():
    ws = Workspace()
    pts = np.array([[0.1, 0.1, 0.05],     # on the table
                    [0.1, 0.1, 0.059],    # within the 1 cm margin
                    [0.1, 0.1, 0.061],    # object
                    [0.35, 0.1, 0.1],     # outside the workspace
                    [0.2, 0.2, 0.29]])    # object
    np.testing.assert_array_equal(object_points(pts, ws), pts[[2, 4]])
    with pytest.raises(ValueError, match="table_margin"):
        object_points(pts, ws, table_margin=-1.0)


@pytest.mark.parametrize("alpha", [0.93, 1.0, 1.06])
def test_depth_scale_is_measured_on_the_table_and_undone(table_world, alpha):
    # A 12 cm cube on the table, seen from 0.7 m; the whole depth image scaled by alpha (the
    # Dex Gamma factor). A 7 % scale moves the table top by ~3 cm: a fixed-height cut would keep
    # the whole table (alpha < 1) or cut the cube's base off (alpha > 1).
    half = (0.06, 0.06, 0.06)
    box = add_box(table_world.p, half, (0.15, 0.15, TABLE_TOP + half[2]))
    try:
        intr = CameraIntrinsics()
        T = look_at((0.45, 0.0, 0.6), (0.15, 0.15, 0.05))
        depth = render_depth(table_world, intr, T)
    finally:
        table_world.remove_body(box)
    pts = depth_to_points(depth * alpha, intr.K, T)
    # Rendering is exact to ~0.1 mm at 0.7 m, i.e. ~1e-4 in scale.
    assert table_depth_scale(pts, T[:3, 3]) == pytest.approx(alpha, abs=5e-4)
    cloud = point_cloud(depth * alpha, intr.K, T, np.random.default_rng(0))
    # Every point is on the cube: inside its box up to 2 mm, none on the table.
    lo = np.array([0.09, 0.09, TABLE_TOP]) - 0.002
    hi = np.array([0.21, 0.21, TABLE_TOP + 0.12]) + 0.002
    assert ((cloud >= lo) & (cloud <= hi)).all()
    assert cloud[:, 2].max() == pytest.approx(TABLE_TOP + 0.12, abs=0.002)
    raw = point_cloud(depth * alpha, intr.K, T, np.random.default_rng(0), correct_scale=False)
    if alpha < 1:  # uncorrected, the raised table floods the cloud
        assert (raw[:, 2] < TABLE_TOP + 0.045).mean() > 0.5
    # The table is the lowest surface: it wins over the cube's lid with twice its points.
    true = depth_to_points(depth, intr.K, T)
    on_table, on_lid = true[:, 2] < TABLE_TOP + 1e-3, true[:, 2] > TABLE_TOP + 0.12 - 1e-3
    inside = ((true[:, :2] > 0.03) & (true[:, :2] < 0.27)).all(1)  # scaled, still above it
    table_idx = np.flatnonzero(on_table & inside)
    few = np.random.default_rng(1).choice(table_idx, on_lid.sum() // 2, replace=False)
    assert len(few) >= 500
    subset = np.concatenate([pts[on_lid], pts[few]])
    assert table_depth_scale(subset, T[:3, 3]) == pytest.approx(alpha, abs=5e-4)
    # Too few points to agree on a table: no estimate (and the cloud is left as it is).
    assert table_depth_scale(pts[few[:400]], T[:3, 3]) is None
    with pytest.raises(ValueError, match="above the table"):
        table_depth_scale(pts, (0.1, 0.1, 0.0))
    with pytest.raises(ValueError, match="camera_position"):
        table_depth_scale(pts, (0.1, 0.1))


def test_check_point_cloud():
    rng = np.random.default_rng(0)
    P = rng.uniform(0.0, 0.3, (2048, 3)).astype(np.float32)
    check_point_cloud(P)
    check_point_cloud(P[:5])
    check_point_cloud(np.stack([P, P]))
    check_point_cloud(torch.from_numpy(P), num_points=2048)
    check_point_cloud(P + 0.049)  # within the 5 cm margin
    with pytest.raises(ValueError, match="shape"):
        check_point_cloud(P[:, :2])
    with pytest.raises(ValueError, match="shape"):
        check_point_cloud(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="shape"):
        check_point_cloud(P[None, None])
    with pytest.raises(ValueError, match="2048 points"):
        check_point_cloud(P[:100], num_points=2048)
    bad = P.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        check_point_cloud(bad)
    bad = P.copy()
    bad[3] = (0.1, 0.1, 0.5)
    with pytest.raises(ValueError, match="outside the workspace"):
        check_point_cloud(bad)
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        check_point_cloud(P.tolist())


# ----------------------------------------------------------------------------- occupancy


def posed_box(extents, centre, R):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre
    return trimesh.creation.box(extents=extents, transform=T)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_occupancy_labels_of_a_box_are_exact():
    rng = np.random.default_rng(0)
    R = random_rotation(rng)
    centre = np.array([0.15, 0.14, 0.12])
    half = np.array([0.03, 0.05, 0.04])
    mesh = posed_box(2 * half, centre, R)
    assert mesh.is_watertight
    pts = np.concatenate([rng.uniform(0.0, 0.3, (5000, 3)),
                          centre + rng.uniform(-0.08, 0.08, (15000, 3))])
    truth = box_sdf(pts, centre, half, R) < 0
    assert 0.05 < truth.mean() < 0.5
    np.testing.assert_array_equal(occupancy_labels([mesh], pts), truth)
    # The winding-number path (mesh with unmerged vertices: not watertight) agrees exactly.
    soup = trimesh.Trimesh(mesh.triangles.reshape(-1, 3), np.arange(36).reshape(-1, 3),
                           process=False)
    assert not soup.is_watertight
    np.testing.assert_array_equal(occupancy_labels([soup], pts), truth)
    w = winding_number(soup, pts)
    np.testing.assert_allclose(w, truth.astype(float), atol=1e-9)


def test_occupancy_labels_union_of_overlapping_parts():
    # Two overlapping boxes in one mesh, as in a convex decomposition: ray parity alone would
    # call their intersection empty.
    rng = np.random.default_rng(1)
    a_c, a_h = np.array([0.12, 0.15, 0.1]), np.array([0.04, 0.02, 0.03])
    b_c, b_h = np.array([0.15, 0.15, 0.1]), np.array([0.03, 0.04, 0.02])
    mesh = trimesh.util.concatenate([posed_box(2 * a_h, a_c, np.eye(3)),
                                     posed_box(2 * b_h, b_c, np.eye(3))])
    assert mesh.is_watertight and mesh.body_count == 2
    pts = rng.uniform(0.05, 0.25, (20000, 3))
    in_a = box_sdf(pts, a_c, a_h, np.eye(3)) < 0
    in_b = box_sdf(pts, b_c, b_h, np.eye(3)) < 0
    assert (in_a & in_b).sum() > 100
    np.testing.assert_array_equal(occupancy_labels([mesh], pts), in_a | in_b)


def test_occupancy_labels_several_meshes_and_sphere():
    rng = np.random.default_rng(2)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    sphere.apply_translation([0.2, 0.2, 0.1])
    box = posed_box([0.04, 0.04, 0.08], np.array([0.08, 0.1, 0.09]), rot_z(0.3))
    pts = rng.uniform(0.0, 0.3, (20000, 3))
    labels = occupancy_labels([sphere, box], pts)
    truth = occupancy_labels([sphere], pts) | occupancy_labels([box], pts)
    np.testing.assert_array_equal(labels, truth)
    # Against the analytic sphere, away from the 1.2 mm chordal error of the tessellation.
    d = np.linalg.norm(pts - [0.2, 0.2, 0.1], axis=-1)
    far = np.abs(d - 0.05) > 2e-3
    np.testing.assert_array_equal(occupancy_labels([sphere], pts)[far], (d < 0.05)[far])
    assert not occupancy_labels([], pts).any()


def test_occupancy_labels_errors():
    box = trimesh.creation.box()
    with pytest.raises(TypeError, match="sequence"):
        occupancy_labels(box, np.zeros((3, 3)))
    with pytest.raises(TypeError, match="Trimesh"):
        occupancy_labels(["box"], np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        occupancy_labels([box], np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        occupancy_labels([box], np.full((3, 3), np.nan))


def test_sample_surface_is_area_weighted():
    rng = np.random.default_rng(3)
    half = np.array([0.01, 0.02, 0.05])
    mesh = posed_box(2 * half, np.array([0.15, 0.15, 0.1]), np.eye(3))
    n = 20000
    pts = sample_surface([mesh], n, rng)
    local = pts - [0.15, 0.15, 0.1]
    assert np.abs(box_sdf(pts, np.array([0.15, 0.15, 0.1]), half, np.eye(3))).max() < 1e-12
    # Face pairs normal to x, y, z hold fractions proportional to their areas; each count is
    # within 5 binomial standard errors.
    on = np.abs(np.abs(local) - half) < 1e-9
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    expected = areas / areas.sum()
    frac = on.mean(0)
    assert np.all(np.abs(frac - expected) < 5 * np.sqrt(expected * (1 - expected) / n))


def test_occupancy_samples():
    rng = np.random.default_rng(4)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    sphere.apply_translation([0.2, 0.15, 0.1])
    box = posed_box([0.05, 0.03, 0.1], np.array([0.08, 0.12, 0.1]), rot_z(1.0))
    pts, labels = occupancy_samples([sphere, box], rng, num_uniform=3000, num_surface=3000)
    assert pts.shape == (6000, 3) and pts.dtype == np.float32
    assert labels.shape == (6000,) and labels.dtype == bool
    assert Workspace().contains(pts).all()
    np.testing.assert_array_equal(labels, occupancy_labels([sphere, box], pts))
    # Uniform part: the occupied fraction estimates the objects' volume fraction of the cube
    # (5 binomial standard errors).
    vol = (sphere.volume + box.volume) / 0.3**3
    assert abs(labels[:3000].mean() - vol) < 5 * math.sqrt(vol * (1 - vol) / 3000)
    # Near-surface part: Gaussian offsets (σ = 1 cm) put about half the points inside.
    dist = np.minimum(np.abs(np.linalg.norm(pts[3000:] - [0.2, 0.15, 0.1], axis=-1) - 0.04),
                      np.abs(box.nearest.signed_distance(pts[3000:])))
    assert np.median(dist) < 0.01 and 0.3 < labels[3000:].mean() < 0.7
    # Same seed, same samples.
    again = occupancy_samples([sphere, box], np.random.default_rng(4), num_uniform=3000,
                              num_surface=3000)
    np.testing.assert_array_equal(again[0], pts)
    with pytest.raises(ValueError, match="no meshes"):
        occupancy_samples([], rng, num_surface=10)
    with pytest.raises(ValueError, match="surface_sigma"):
        occupancy_samples([box], rng, surface_sigma=-0.1)
    with pytest.raises(TypeError, match="Generator"):
        occupancy_samples([box], 0)
    only_uniform = occupancy_samples([], rng, num_uniform=100, num_surface=0)
    assert only_uniform[0].shape == (100, 3) and not only_uniform[1].any()


# ----------------------------------------------------------------------------- a real camera


def _pose7(T):
    from sbi_grasp.geometry import matrix_to_quat

    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def test_cloud_from_depth_is_the_package_perception(box_scene):
    intr, T, depth, _, _ = box_scene
    K = intr.K
    expected = point_cloud(depth, K, T, np.random.default_rng(3))
    fx_fy_cx_cy = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for intrinsics, pose in ((fx_fy_cx_cy, _pose7(T)), (K, T), (intr, T)):
        cloud = cloud_from_depth(depth, intrinsics, pose, rng=np.random.default_rng(3))
        np.testing.assert_allclose(cloud, expected, atol=1e-6)
    # NaN marks a missing reading as 0 does.
    holes = np.where(depth > 0, depth, np.nan)
    np.testing.assert_allclose(cloud_from_depth(holes, K, T, seed=3), expected, atol=1e-6)


def test_depth_files_round_trip(box_scene, tmp_path):
    from sbi_grasp.demo import write_view

    intr, T, depth, _, _ = box_scene
    cloud = point_cloud(depth, intr.K, T, np.random.default_rng(0))
    write_view(tmp_path, depth, intr.K, T, cloud)
    np.testing.assert_array_equal(read_depth(tmp_path / "depth.npy"), depth.astype(np.float32))
    png = read_depth(tmp_path / "depth.png")
    assert np.abs(png - depth).max() <= 0.0005 + 1e-9  # millimetres, rounded
    np.testing.assert_array_equal(png == 0, depth == 0)
    intrinsics = [float(v) for v in (tmp_path / "intrinsics.txt").read_text().split(",")]
    pose = [float(v) for v in (tmp_path / "camera_pose.txt").read_text().split(",")]
    np.testing.assert_allclose(camera_pose_matrix(pose), T, atol=1e-7)
    from_png = cloud_from_depth(png, intrinsics, pose, seed=0)
    # Millimetre steps move points by at most ~1 mm along their rays.
    assert np.abs(box_sdf(from_png.astype(float), BOX_POS, BOX_HALF, rot_z(BOX_YAW))).max() < 2e-3
    np.testing.assert_array_equal(read_cloud(tmp_path / "cloud.npy"), cloud)


def test_cloud_from_depth_refuses_bad_inputs(box_scene, table_world):
    intr, T, depth, _, _ = box_scene
    K = intr.K
    with pytest.raises(ValueError, match=r"\(H, W\) image"):
        cloud_from_depth(np.stack([depth] * 3, -1), K, T)
    with pytest.raises(ValueError, match="millimetres"):
        cloud_from_depth(depth * 1000, K, T)
    with pytest.raises(ValueError, match="negative"):
        cloud_from_depth(depth - 0.7, K, T)
    with pytest.raises(EmptyCloudError, match="no reading"):
        cloud_from_depth(np.zeros_like(depth), K, T)
    with pytest.raises(ValueError, match=r"\(fx, fy, cx, cy\)"):
        cloud_from_depth(depth, (540.0, 540.0, 320.0), T)
    with pytest.raises(ValueError, match="focal lengths"):
        cloud_from_depth(depth, (-540.0, 540.0, 320.0, 240.0), T)
    with pytest.raises(ValueError, match="principal point"):
        cloud_from_depth(depth, (540.0, 540.0, 900.0, 240.0), T)
    with pytest.raises(ValueError, match="unit length"):
        cloud_from_depth(depth, K, [*T[:3, 3], 0.0, 0.0, 0.0, 2.0])
    with pytest.raises(ValueError, match=r"\(x, y, z, qx, qy, qz, qw\)"):
        cloud_from_depth(depth, K, T[:3])
    below = T.copy()
    below[2, 3] = 0.01
    with pytest.raises(ValueError, match="above the table top"):
        cloud_from_depth(depth, K, below)
    # An empty table: nothing above it.
    T_table = look_at((0.5, -0.2, 0.5), (0.15, 0.15, 0.05))
    table = render_depth(table_world, intr, T_table)
    with pytest.raises(EmptyCloudError):
        cloud_from_depth(table, K, T_table)
    # A few pixels of an object are not enough to plan from.
    few = np.where(np.arange(depth.size).reshape(depth.shape) % 97 == 0, depth, 0.0)
    with pytest.raises(TooFewPointsError, match=f"at least {MIN_OBJECT_POINTS}"):
        cloud_from_depth(few, K, T, correct_scale=False)


def test_prepare_cloud():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(0, 0.3, (3000, 2)), np.full(3000, TABLE_TOP + 0.002)]
    objects = rng.uniform([0.1, 0.1, 0.07], [0.2, 0.2, 0.12], (1500, 3))
    outside = rng.uniform([0.4, 0.0, 0.1], [0.6, 0.3, 0.2], (100, 3))
    cloud = prepare_cloud(np.concatenate([table, objects, outside]), np.random.default_rng(1))
    assert cloud.shape == (2048, 3) and cloud.dtype == np.float32
    # Exactly the object points survive (each at least once, nothing else).
    assert {tuple(p) for p in cloud} == {tuple(p) for p in objects.astype(np.float32)}
    exact = rng.uniform([0.1, 0.1, 0.07], [0.2, 0.2, 0.12], (2048, 3))
    np.testing.assert_array_equal(prepare_cloud(exact, rng), exact.astype(np.float32))
    with pytest.raises(EmptyCloudError, match="nothing above the table"):
        prepare_cloud(table, rng)
    with pytest.raises(EmptyCloudError, match="no points"):
        prepare_cloud(np.zeros((0, 3)), rng)
    with pytest.raises(TooFewPointsError, match=r"holds 100 distinct .* at least 256"):
        prepare_cloud(np.concatenate([table, np.repeat(objects[:100], 30, axis=0)]), rng)
    assert issubclass(EmptyCloudError, ValueError) and issubclass(TooFewPointsError, ValueError)


def test_cloud_files_are_checked(tmp_path):
    np.save(tmp_path / "ok.npy", np.ones((5, 3)))
    assert read_cloud(tmp_path / "ok.npy").shape == (5, 3)
    (tmp_path / "text.npy").write_text("0.1 0.2 0.3\n")
    with pytest.raises(ValueError, match=r"text\.npy is not a \.npy array"):
        read_cloud(tmp_path / "text.npy")
    np.savez(tmp_path / "many.npz", a=np.ones((5, 3)))
    with pytest.raises(ValueError, match=r"\.npz archive"):
        read_cloud(tmp_path / "many.npz")
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="Python objects"):
        read_cloud(tmp_path / "objects.npy")
    np.save(tmp_path / "flat.npy", np.ones((5, 2)))
    with pytest.raises(ValueError, match=r"shape \(5, 2\); a point cloud is \(N, 3\)"):
        read_cloud(tmp_path / "flat.npy")
    from PIL import Image

    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "grey.png")
    with pytest.raises(ValueError, match="16-bit"):
        read_depth(tmp_path / "grey.png")


def _top_face(rng, centre, size, yaw, n=600):
    """Points on the horizontal square top ``size`` wide at ``centre``, turned by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    xy = rng.uniform(-size / 2, size / 2, (n, 2)) @ np.array([[c, s], [-s, c]])
    return np.column_stack([xy + centre[:2], np.full(n, centre[2])])


def test_caliper_and_top_width_measure_the_object_under_the_grasp():
    from sbi_grasp.perception import caliper_width, top_width

    rng = np.random.default_rng(4)
    corners = np.array([[0, 0], [0.06, 0], [0.06, 0.09], [0, 0.09]], float)
    c, s = np.cos(0.5), np.sin(0.5)
    inside = np.concatenate([corners, rng.uniform(0, 1, (50, 2)) * [0.06, 0.09]])
    assert caliper_width(inside @ np.array([[c, s], [-s, c]])) == pytest.approx(0.06, abs=1e-9)
    assert caliper_width(np.array([[0, 0], [1, 1], [2, 2.0]])) == 0.0
    # a wide top (8.5 cm square, 15 cm high) with a narrow, lower one 2 mm beside it and a
    # taller narrow one 2 mm beside it on the other side
    wide = _top_face(rng, np.array([0.15, 0.15, 0.15]), 0.085, 0.3)
    low = _top_face(rng, np.array([0.15 + 0.0425 + 0.002 + 0.02, 0.15, 0.10]), 0.04, 0.0)
    tall = _top_face(rng, np.array([0.15 - 0.0425 - 0.002 - 0.02, 0.15, 0.20]), 0.04, 0.0)
    cloud = np.concatenate([wide, low, tall])
    assert 0.080 < top_width(cloud, [0.15, 0.15, 0.16]) <= 0.085
    for other in ([0.2145, 0.15, 0.11], [0.0855, 0.15, 0.21]):
        assert 0.035 < top_width(cloud, other) <= 0.040  # the neighbours are not merged in
    assert np.isnan(top_width(cloud, [0.29, 0.29, 0.1]))


_VGN_TEST = Path("/work/shared/assets/vgn/packed/test")


@pytest.mark.skipif(not (_VGN_TEST / "wooden_block.urdf").is_file(),
                    reason="VGN's packed/test objects are not on this machine")
def test_top_width_of_a_rendered_block_tells_whether_the_hand_fits(tmp_path):
    from sbi_grasp.perception import top_width
    from sbi_grasp.sim.assets import UrdfFolder
    from sbi_grasp.sim.camera import CameraIntrinsics, NoNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    for f in _VGN_TEST.glob("wooden_block*"):
        (tmp_path / f.name).symlink_to(f)
    intr = CameraIntrinsics()
    widths = {}
    for scale in (0.7, 0.95):  # 9.2 cm at scale 1: 6.5 and 8.8 cm, either side of the 7.4 limit
        world = World()
        scene = build_scene(world, UrdfFolder(tmp_path, scale=scale), np.random.default_rng(0),
                            n_objects=1)
        top = scene.posed_meshes()[0].bounds
        rng = np.random.default_rng(1)
        T = sample_viewpoint(rng)
        cloud = point_cloud(NoNoise().apply(render_depth(world, intr, T), rng), intr.K, T, rng)
        widths[scale] = top_width(cloud, [*top.mean(0)[:2], top[1, 2] - 0.01])
        world.close()
    # the camera sees part of the top, so the width is at most the true one (and not far below)
    assert 0.055 < widths[0.7] < 0.0737 < widths[0.95] < 0.088
