"""Tests of the depth camera: intrinsics, viewpoints, TinyRenderer depth and noise models."""

from __future__ import annotations

import math

import numpy as np
import pybullet
import pytest

from sbi_grasp.sim.camera import (
    CameraIntrinsics,
    DepthNoise,
    DexNoise,
    NoNoise,
    camera_on_sphere,
    look_at,
    render_depth,
    sample_viewpoint,
)
from sbi_grasp.sim.world import World

TABLE_TOP = 0.05
BOX_HALF = (0.03, 0.04, 0.05)


def add_box(p, half_extents, position, orientation=(0.0, 0.0, 0.0, 1.0)) -> int:
    col = p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half_extents))
    vis = p.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half_extents))
    return p.createMultiBody(0.0, col, vis, basePosition=list(position),
                             baseOrientation=list(orientation))


def add_mesh_box(p, half_extents, position, orientation=(0.0, 0.0, 0.0, 1.0)) -> int:
    """A static box whose collision shape is a triangle mesh (exact under ray tests)."""
    h = np.asarray(half_extents)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    kwargs = {"vertices": corners.tolist(), "indices": np.ravel(faces).tolist()}
    col = p.createCollisionShape(pybullet.GEOM_MESH, **kwargs)
    vis = p.createVisualShape(pybullet.GEOM_MESH, **kwargs)
    return p.createMultiBody(0.0, col, vis, basePosition=list(position),
                             baseOrientation=list(orientation))


@pytest.fixture(scope="module")
def scene():
    """A table whose top is at z = 0.05 and a turned box standing on it.

    The box is a triangle mesh: pybullet's ray test against a primitive box is off by up to
    2.5 mm on its faces (convex-cast tolerance), against a triangle mesh it is exact.
    """
    world = World()
    table = add_box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, TABLE_TOP - 0.025))
    box = add_mesh_box(world.p, BOX_HALF, (0.15, 0.12, TABLE_TOP + BOX_HALF[2]),
                  pybullet.getQuaternionFromEuler((0.0, 0.0, 0.4)))
    yield world, table, box
    world.close()


def ray_depth(p, T_world_cam, K, u, v, length=3.0):
    """z-depth and body id of the first hit along the rays of pixels (u, v)."""
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    eye = T_world_cam[:3, 3]
    ends = eye + length * dirs @ T_world_cam[:3, :3].T
    hits = p.rayTestBatch(np.repeat(eye[None], len(u), 0).tolist(), ends.tolist())
    ids = np.array([h[0] for h in hits])
    pos = np.array([h[3] for h in hits])
    z = (pos - eye) @ T_world_cam[:3, 2]
    return np.where(ids >= 0, z, 0.0), ids


# ----------------------------------------------------------------------------- intrinsics


def test_intrinsics_matrix_and_defaults():
    intr = CameraIntrinsics()
    assert intr.shape == (480, 640)
    np.testing.assert_array_equal(intr.K, [[540.0, 0, 320.0], [0, 540.0, 240.0], [0, 0, 1]])
    intr = CameraIntrinsics(width=100, height=50, fx=80.0, fy=90.0, cx=49.5, cy=20.0)
    assert intr.K[0, 0] == 80.0 and intr.K[1, 1] == 90.0 and intr.K[0, 2] == 49.5


@pytest.mark.parametrize("kwargs, error, match", [
    ({"width": 0}, ValueError, "width"),
    ({"height": 480.0}, TypeError, "height"),
    ({"fx": -1.0}, ValueError, "focal"),
    ({"near": 0.0}, ValueError, "near"),
    ({"near": 2.0, "far": 1.0}, ValueError, "near < far"),
    ({"cx": float("nan")}, ValueError, "cx"),
])
def test_intrinsics_validation(kwargs, error, match):
    with pytest.raises(error, match=match):
        CameraIntrinsics(**kwargs)


# ----------------------------------------------------------------------------- viewpoints


def assert_rigid(T):
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_look_at_axes():
    eye, target = np.array([0.6, -0.2, 0.5]), np.array([0.15, 0.15, 0.05])
    T = look_at(eye, target)
    assert_rigid(T)
    np.testing.assert_allclose(T[:3, 3], eye)
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(T[:3, 2], forward, atol=1e-12)
    # The image x axis is horizontal and world up points up in the image (negative camera y).
    assert abs(T[2, 0]) < 1e-12
    assert T[:3, 1] @ np.array([0.0, 0.0, 1.0]) < 0


def test_look_at_errors():
    with pytest.raises(ValueError, match="parallel"):
        look_at((0.15, 0.15, 1.0), (0.15, 0.15, 0.0))
    with pytest.raises(ValueError, match="coincide"):
        look_at((0.1, 0.1, 0.1), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="3-vector"):
        look_at((0.1, 0.1), (0.1, 0.1, 0.1))


def test_camera_on_sphere_matches_look_at():
    centre = np.array([0.15, 0.15, 0.05])
    for theta, phi in [(0.3, 0.0), (math.pi / 6, 2.0), (0.7, -1.3)]:
        T = camera_on_sphere(centre, 0.6, theta, phi)
        expected_eye = centre + 0.6 * np.array([math.sin(theta) * math.cos(phi),
                                                math.sin(theta) * math.sin(phi),
                                                math.cos(theta)])
        np.testing.assert_allclose(T, look_at(expected_eye, centre), atol=1e-12)
    # Straight down stays defined, unlike look_at with up = +z.
    T = camera_on_sphere(centre, 0.5, 0.0, 0.0)
    assert_rigid(T)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)
    with pytest.raises(ValueError, match="radius"):
        camera_on_sphere(centre, -1.0, 0.1, 0.0)


def test_sample_viewpoint_distribution():
    rng = np.random.default_rng(0)
    target = np.array([0.15, 0.15, 0.05])
    n = 2000
    poses = np.stack([sample_viewpoint(rng) for _ in range(n)])
    offsets = poses[:, :3, 3] - target
    r = np.linalg.norm(offsets, axis=-1)
    theta = np.arccos(offsets[:, 2] / r)
    assert r.min() >= 0.5 and r.max() <= 0.7
    assert theta.min() >= 0.0 and theta.max() <= math.pi / 4 + 1e-12
    # The optical axis passes through the target.
    np.testing.assert_allclose(poses[:, :3, 2], -offsets / r[:, None], atol=1e-12)
    # r ~ U(0.5, 0.7) and theta ~ U(0, pi/4): sample means within 5 standard errors
    # (sd(U(a, b)) = (b - a) / sqrt(12)).
    assert abs(r.mean() - 0.6) < 5 * 0.2 / math.sqrt(12 * n)
    assert abs(theta.mean() - math.pi / 8) < 5 * (math.pi / 4) / math.sqrt(12 * n)
    phi = np.arctan2(offsets[:, 1], offsets[:, 0])
    # Uniform azimuth: the mean resultant length of 2000 uniform angles is ~ 1/sqrt(n) = 0.022.
    assert abs(np.exp(1j * phi).mean()) < 0.1
    # Same seed, same pose.
    np.testing.assert_array_equal(sample_viewpoint(np.random.default_rng(3)),
                                  sample_viewpoint(np.random.default_rng(3)))


def test_sample_viewpoint_errors():
    with pytest.raises(TypeError, match="Generator"):
        sample_viewpoint(0)
    with pytest.raises(ValueError, match="polar"):
        sample_viewpoint(np.random.default_rng(0), polar=(0.0, 2.0))
    with pytest.raises(ValueError, match="radius"):
        sample_viewpoint(np.random.default_rng(0), radius=(0.7, 0.5))


def test_sample_viewpoint_sees_the_scene_region():
    # The central 0.2 m square of the table, up to 0.15 m above it (where packed scenes
    # stand), projects inside the default image from every sampled viewpoint.
    intr = CameraIntrinsics()
    corners = np.array([[x, y, z] for x in (0.05, 0.25) for y in (0.05, 0.25)
                        for z in (TABLE_TOP, TABLE_TOP + 0.15)])
    rng = np.random.default_rng(1)
    for _ in range(500):
        T = sample_viewpoint(rng)
        p = (corners - T[:3, 3]) @ T[:3, :3]
        uv = p[:, :2] / p[:, 2:] * [intr.fx, intr.fy] + [intr.cx, intr.cy]
        assert (p[:, 2] > 0).all()
        assert (uv >= 0).all() and (uv[:, 0] <= intr.width).all()
        assert (uv[:, 1] <= intr.height).all()


# ----------------------------------------------------------------------------- rendering


def box_ray_depth(p, body, half_extents, T_world_cam, K, u, v):
    """Exact z-depth of pixels' rays against a box body (slab method); inf where they miss.

    Also returns the hit points in the box frame.
    """
    pos, orn = p.getBasePositionAndOrientation(body)
    R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    h = np.asarray(half_extents)
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    d = dirs @ T_world_cam[:3, :3].T @ R  # unit z-component in the camera: t is z-depth
    o = (T_world_cam[:3, 3] - np.asarray(pos)) @ R
    with np.errstate(divide="ignore"):
        t1, t2 = (-h - o) / d, (h - o) / d
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    t = np.where(t_near <= t_far, t_near, np.inf)
    return t, o + t[:, None] * d


@pytest.mark.parametrize("intr", [
    CameraIntrinsics(),
    CameraIntrinsics(width=320, height=200, fx=300.0, fy=330.0, cx=150.5, cy=110.0),
])
def test_render_depth_matches_ray_cast(scene, intr):
    world, table, box = scene
    # A rolled camera, so that the table's depth varies along both image axes.
    T = look_at((0.55, -0.15, 0.45), (0.15, 0.13, 0.08), up=(0.3, 0.5, 1.0))
    depth, seg = render_depth(world, intr, T, return_segmentation=True)
    assert depth.shape == intr.shape and depth.dtype == np.float32
    assert seg.shape == intr.shape and set(np.unique(seg)) <= {-1, table, box}
    np.testing.assert_array_equal(render_depth(world.p, intr, T), depth)
    # Every box pixel against the exact ray-box intersection: float32 depth-buffer precision.
    v, u = np.nonzero(seg == box)
    z_exact, _ = box_ray_depth(world.p, box, BOX_HALF, T, intr.K, u, v)
    assert len(u) > 100 and np.isfinite(z_exact).all()
    np.testing.assert_allclose(depth[v, u], z_exact, atol=2e-5, rtol=0)
    # Random pixels and box pixels against pybullet's ray test, leaving out silhouette pixels
    # (a neighbour sees another body).
    rng = np.random.default_rng(0)
    on_box = rng.choice(len(u), 100, replace=False)
    u = np.concatenate([rng.integers(1, intr.width - 1, 300), u[on_box]])
    v = np.concatenate([rng.integers(1, intr.height - 1, 300), v[on_box]])
    interior = np.all([seg[v + dv, u + du] == seg[v, u]
                       for du, dv in ((1, 0), (-1, 0), (0, 1), (0, -1))], axis=0)
    z, ids = ray_depth(world.p, T, intr.K, u, v)
    same = interior & (ids == seg[v, u])
    assert same.sum() > 300 and (ids[same] == box).sum() > 50 and (ids[same] == -1).any()
    np.testing.assert_allclose(depth[v[same], u[same]], z[same], atol=1e-3, rtol=0)
    # Typical agreement is far better than the 1 mm requirement.
    assert np.median(np.abs(depth[v[same], u[same]] - z[same])) < 1e-4


def test_render_depth_background_is_zero(scene):
    world, table, box = scene
    intr = CameraIntrinsics(width=160, height=120, fx=135.0, fy=135.0, cx=80.0, cy=60.0)
    # Looking at the horizon, away from the box: the upper half of the image sees nothing.
    T = look_at((0.15, 0.0, 0.06), (0.15, -2.0, 0.06))
    depth, seg = render_depth(world, intr, T, return_segmentation=True)
    assert (seg[:50] == -1).all() and (depth[:50] == 0).all()
    assert (depth[seg >= 0] > 0).all() and (depth <= intr.far).all()
    # Surfaces beyond the far plane read 0 as well.
    short = CameraIntrinsics(width=160, height=120, fx=135.0, fy=135.0, cx=80.0, cy=60.0,
                             near=0.05, far=0.2)
    far_depth = render_depth(world, short, T)
    assert (far_depth <= 0.2).all()
    hidden = depth > 0.21
    assert hidden.any() and (far_depth[hidden] == 0).all()


def test_render_depth_errors(scene):
    world, _, _ = scene
    intr = CameraIntrinsics(width=32, height=24, fx=27.0, fy=27.0, cx=16.0, cy=12.0)
    T = look_at((0.5, 0.5, 0.5), (0.15, 0.15, 0.05))
    with pytest.raises(ValueError, match="4 x 4"):
        render_depth(world, intr, T[:3])
    bad = T.copy()
    bad[:3, 0] *= 2
    with pytest.raises(ValueError, match="rotation"):
        render_depth(world, intr, bad)
    with pytest.raises(TypeError, match="CameraIntrinsics"):
        render_depth(world, intr.K, T)
    with pytest.raises(TypeError, match="BulletClient"):
        render_depth(object(), intr, T)


# ----------------------------------------------------------------------------- noise


def test_noise_models_follow_the_protocol():
    assert isinstance(NoNoise(), DepthNoise) and isinstance(DexNoise(), DepthNoise)


def test_no_noise_is_a_float32_copy():
    depth = np.random.default_rng(0).uniform(0.3, 0.8, (12, 16))
    out = NoNoise().apply(depth, np.random.default_rng(0))
    assert out.dtype == np.float32 and out is not depth
    np.testing.assert_allclose(out, depth, rtol=1e-7)


def test_dex_noise_multiplicative_factor():
    noise = DexNoise(gp_prob=0.0)
    depth = np.full((8, 8), 0.5, dtype=np.float32)
    rng = np.random.default_rng(1)
    n = 4000
    factors = np.array([noise.apply(depth, rng) / 0.5 for _ in range(n)])
    # One factor per image.
    np.testing.assert_allclose(factors, factors[:, :1, :1].repeat(8, 1).repeat(8, 2), rtol=1e-6)
    alpha = factors[:, 0, 0]
    sd = math.sqrt(1000.0) * 0.001  # Gamma(k, θ): mean kθ = 1, sd √k θ ≈ 0.0316
    # Mean within 5 standard errors; sd within 5 % (its relative standard error is
    # 1 / sqrt(2 n) ≈ 1.1 %).
    assert abs(alpha.mean() - 1.0) < 5 * sd / math.sqrt(n)
    assert alpha.std() == pytest.approx(sd, rel=0.05)


def test_dex_noise_additive_part():
    rng = np.random.default_rng(2)
    depth = np.full((32, 32), 0.4, dtype=np.float32)
    n = 2000
    # Default model: the additive field is applied in half of the images. A noise-free image
    # is an exact multiple of the input (constant here); count the non-constant ones. The
    # fraction is within 5 binomial standard errors (sqrt(0.25 / n) ≈ 0.011) of 0.5.
    applied = np.array([np.ptp(DexNoise().apply(depth, rng)) > 1e-6 for _ in range(n)])
    assert abs(applied.mean() - 0.5) < 5 * math.sqrt(0.25 / n)
    # Always applied and a (nearly) deterministic Gamma factor (sd 1e-6): the additive part.
    field_model = DexNoise(gamma_shape=1e12, gamma_scale=1e-12, gp_prob=1.0)
    fields = np.array([field_model.apply(depth, rng) - 0.4 for _ in range(n)])
    assert abs(fields.mean()) < 5e-4
    # Bilinear interpolation of iid N(0, σ²) grid values: each interior pixel mixes four
    # values with weights w (1 - w) along each axis, w cycling through 1/8, 3/8, 5/8, 7/8 for a
    # factor-4 upsampling, so the variance averaged over interior pixels is
    # σ² · mean(w² + (1 - w)²)² = σ² · 0.65625². Tolerance 10 %: the relative standard error
    # of a variance from n draws is sqrt(2 / n) = 3 % even if all pixels were one variable.
    var = fields[:, 2:-2, 2:-2].var(axis=0).mean()
    assert var == pytest.approx(0.005**2 * 0.65625**2, rel=0.10)
    # The field is smooth: neighbouring pixels are strongly correlated, unlike white noise.
    a, b = fields[:, 8:24, 8:23].ravel(), fields[:, 8:24, 9:24].ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.8
    # Without upsampling (one grid value per pixel) the pixel sd is σ = 0.005 m; the relative
    # standard error of the pooled sd over 2000 x 64 iid values is 0.2 %, tolerance 3 %.
    fine = DexNoise(gamma_shape=1e12, gamma_scale=1e-12, gp_prob=1.0, gp_scale=1.0)
    small = np.full((8, 8), 0.4, dtype=np.float32)
    values = np.array([fine.apply(small, rng) - 0.4 for _ in range(n)])
    assert values.std() == pytest.approx(0.005, rel=0.03)


def test_dex_noise_keeps_invalid_pixels_and_input():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 0.9, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    before = depth.copy()
    noise = DexNoise(gp_prob=1.0)
    for _ in range(10):
        out = noise.apply(depth, rng)
        assert out.dtype == np.float32 and out.shape == depth.shape
        assert (out[depth == 0] == 0).all() and (out[depth > 0] > 0).all()
    np.testing.assert_array_equal(depth, before)


def test_dex_noise_seeded():
    depth = np.random.default_rng(0).uniform(0.3, 0.9, (48, 64)).astype(np.float32)
    a = DexNoise(gp_prob=1.0).apply(depth, np.random.default_rng(7))
    b = DexNoise(gp_prob=1.0).apply(depth, np.random.default_rng(7))
    c = DexNoise(gp_prob=1.0).apply(depth, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("depth, error, match", [
    (np.ones((4, 4, 1)), ValueError, r"\(H, W\)"),
    (np.full((4, 4), np.nan), ValueError, "NaN"),
    (-np.ones((4, 4)), ValueError, "negative"),
    (np.ones((4, 4), dtype=np.int64), TypeError, "floating"),
    ([[1.0]], TypeError, "numpy"),
])
def test_noise_bad_depth(depth, error, match):
    for model in (NoNoise(), DexNoise()):
        with pytest.raises(error, match=match):
            model.apply(depth, np.random.default_rng(0))


def test_dex_noise_validation():
    with pytest.raises(ValueError, match="gp_prob"):
        DexNoise(gp_prob=1.5)
    with pytest.raises(ValueError, match="gamma"):
        DexNoise(gamma_shape=0.0)
    with pytest.raises(ValueError, match="gp_scale"):
        DexNoise(gp_scale=0.5)
    with pytest.raises(TypeError, match="Generator"):
        DexNoise().apply(np.ones((4, 4)), 0)
