r"""Depth camera: intrinsics, viewpoints, depth rendering and depth noise models.

This module implements the observation model ``I ~ p(I | z, T_WC)`` of the paper (eq. 18,
section II-B): a pinhole depth camera with intrinsic matrix

.. math::

    K = \begin{pmatrix} f_x & 0 & c_x \\ 0 & f_y & c_y \\ 0 & 0 & 1 \end{pmatrix},

renders metric depth of the pybullet scene from the pose ``T_world_cam``, and a noise model
corrupts the image (section IV-A: "the additive noise model of [13] with the same parameters",
[13] = GIGA, whose ``dex`` model is :class:`DexNoise`).

Camera frame (OpenCV): x right, y down, z forward along the optical axis. ``T_world_cam`` (4 x 4)
maps camera coordinates to world coordinates; the world frame is the workspace frame F_S. A
pixel ``(u, v)`` (column, row; integer values are pixel centres) sees the ray
``K^{-1} (u, v, 1)^T`` and its depth is the z coordinate (not the ray length) of the first
surface hit:

.. math::

    u = f_x X / Z + c_x, \qquad v = f_y Y / Z + c_y .

Rendering uses pybullet's TinyRenderer. Its OpenGL camera looks along -z with y up, so the view
matrix is ``diag(1, -1, -1, 1) · T_cam_world``. Calibrated against ``rayTestBatch``,
TinyRenderer samples column ``i`` at window x = i and image row ``j`` at window y = H - 1 - j,
which gives the projection matrix (row-major here, handed to pybullet column-major)

.. math::

    P = \begin{pmatrix}
        2 f_x / W & 0 & 1 - 2 c_x / W & 0 \\
        0 & 2 f_y / H & 2 (c_y + 1) / H - 1 & 0 \\
        0 & 0 & -(f + n) / (f - n) & -2 f n / (f - n) \\
        0 & 0 & -1 & 0
    \end{pmatrix}

with near plane ``n`` and far plane ``f``. The OpenGL depth buffer ``d ∈ [0, 1]`` is linearised
to metric z-depth ``Z = f n / (f - d (f - n))``; pixels that see nothing (``d = 1``, i.e. at or
beyond the far plane) get depth 0, the "invalid" value every consumer of these images skips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import pybullet

from sbi_grasp.geometry import Workspace

__all__ = [
    "CameraIntrinsics",
    "look_at",
    "camera_on_sphere",
    "sample_viewpoint",
    "render_depth",
    "render_rgb",
    "DepthNoise",
    "NoNoise",
    "DexNoise",
]

_WORKSPACE = Workspace()


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth camera and its clipping planes.

    The defaults are a 640 x 480 camera with a 61° horizontal field of view, close to VGN's
    simulated camera and to the paper's RealSense D435 (section IV-B).

    Args:
        width: image width ``W`` in pixels.
        height: image height ``H`` in pixels.
        fx: focal length along x in pixels.
        fy: focal length along y in pixels.
        cx: principal point, column (pixel centres at integers).
        cy: principal point, row.
        near: near clipping plane in metres (surfaces closer are not seen).
        far: far clipping plane in metres (pixels beyond it read 0, "no return").
    """

    width: int = 640
    height: int = 480
    fx: float = 540.0
    fy: float = 540.0
    cx: float = 320.0
    cy: float = 240.0
    near: float = 0.05
    far: float = 2.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"camera {name} must be an integer, got {type(value).__name__}")
            if value < 1:
                raise ValueError(f"camera {name} must be at least 1 pixel, got {value}")
        for name in ("fx", "fy", "cx", "cy", "near", "far"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
                raise TypeError(f"camera {name} must be a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ValueError(f"camera {name} must be finite, got {value}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not 0 < self.near < self.far:
            raise ValueError(f"clipping planes need 0 < near < far, got near={self.near}, "
                             f"far={self.far}")

    @property
    def K(self) -> np.ndarray:
        """The intrinsic matrix ``(3, 3)``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(H, W)``."""
        return (self.height, self.width)


def _check_pose(T: Any, name: str = "T_world_cam") -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4 x 4 matrix, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name} last row must be (0, 0, 0, 1), got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation block is not a proper rotation (orthonormal, det +1)")
    return T


def _as_vector3(x: Any, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN or infinite values: {v.tolist()}")
    return v


def look_at(eye: Any, target: Any, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose of a camera at ``eye`` whose optical axis points at ``target``.

    The image x axis (right) is ``forward × up`` and y (down) is ``forward × right``, so ``up``
    appears upwards in the image.

    Args:
        eye: camera centre ``(3,)`` in world coordinates.
        target: point ``(3,)`` the optical axis passes through.
        up: world direction ``(3,)`` that should point up in the image.

    Returns:
        ``T_world_cam`` ``(4, 4)``.

    Raises:
        ValueError: when ``eye == target`` or the viewing direction is parallel to ``up``.
    """
    eye = _as_vector3(eye, "eye")
    target = _as_vector3(target, "target")
    up = _as_vector3(up, "up")
    forward = target - eye
    dist = np.linalg.norm(forward)
    if dist < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    forward = forward / dist
    right = np.cross(forward, up)
    norm = np.linalg.norm(right)
    if norm < 1e-9 * max(np.linalg.norm(up), 1e-300):
        raise ValueError("look_at: the viewing direction is parallel to `up`; pass another up "
                         "vector (or use camera_on_sphere)")
    right = right / norm
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, eye
    return T


def camera_on_sphere(centre: Any, radius: float, polar: float, azimuth: float) -> np.ndarray:
    """Camera on a sphere around ``centre``, looking at it (VGN's ``camera_on_sphere``).

    The camera centre is ``centre + r (sin θ cos φ, sin θ sin φ, cos θ)``. The image's right
    axis is the horizontal ``(-sin φ, cos φ, 0)``, which is what :func:`look_at` with
    ``up = +z`` gives for ``θ > 0`` and stays defined at ``θ = 0`` (straight down).

    Args:
        centre: look-at point ``(3,)``.
        radius: distance ``r > 0`` from the camera to ``centre`` in metres.
        polar: angle ``θ`` from the vertical, radians, in ``[0, π)``.
        azimuth: angle ``φ`` about the vertical, radians.

    Returns:
        ``T_world_cam`` ``(4, 4)``.
    """
    centre = _as_vector3(centre, "centre")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"camera radius must be positive, got {radius}")
    if not (math.isfinite(polar) and 0 <= polar < math.pi):
        raise ValueError(f"polar angle must lie in [0, pi), got {polar}")
    if not math.isfinite(azimuth):
        raise ValueError(f"azimuth must be finite, got {azimuth}")
    st, ct, sp, cp = math.sin(polar), math.cos(polar), math.sin(azimuth), math.cos(azimuth)
    outward = np.array([st * cp, st * sp, ct])
    forward = -outward
    right = np.array([-sp, cp, 0.0])
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, centre + radius * outward
    return T


def _check_range(value: Any, name: str, low: float, high: float) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in value)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a (low, high) pair of numbers, got {value!r}") from err
    if not (math.isfinite(a) and math.isfinite(b) and low <= a <= b <= high):
        raise ValueError(f"{name} must satisfy {low} <= low <= high <= {high}, got ({a}, {b})")
    return a, b


def sample_viewpoint(rng: np.random.Generator, workspace: Workspace = _WORKSPACE, *,
                     radius: tuple[float, float] = (0.5, 0.7),
                     polar: tuple[float, float] = (0.0, math.pi / 4),
                     azimuth: tuple[float, float] = (0.0, 2 * math.pi),
                     target: Any = None) -> np.ndarray:
    """Draw a camera pose on a spherical cap above the workspace, looking at its centre.

    The distribution (independent uniforms, VGN-style)::

        r ~ U(radius)   = U(0.5, 0.7) m     distance to the target
        θ ~ U(polar)    = U(0, π/4)         angle from the vertical
        φ ~ U(azimuth)  = U(0, 2π)          angle about the vertical
        T_world_cam = camera_on_sphere(target, r, θ, φ)

    ``target`` defaults to the centre of the table top, ``(l/2, l/2, table_height)`` =
    (0.15, 0.15, 0.05). VGN's single-view evaluation fixes ``r = 2 l = 0.6`` m and ``θ = π/6``
    around ``(l/2, l/2, 0)``; GIGA's random views draw ``r ~ U(1.6 l, 2.4 l)``,
    ``θ ~ U(π/4, 5π/12)``, ``φ ~ U(0, 2π)``. The default here spans VGN's view and keeps the
    central 0.2 m square of the table, up to 0.15 m above it (where packed scenes stand), inside
    the default 61° x 48° field of view; the cube's upper corners can leave the image.

    Args:
        rng: the random generator.
        workspace: the workspace (sets the default target).
        radius: ``(low, high)`` of the camera distance in metres.
        polar: ``(low, high)`` of the polar angle in radians, within ``[0, π/2)``.
        azimuth: ``(low, high)`` of the azimuth in radians.
        target: look-at point ``(3,)``; ``None`` for the table centre.

    Returns:
        ``T_world_cam`` ``(4, 4)``.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    r_lo, r_hi = _check_range(radius, "radius", 1e-6, math.inf)
    t_lo, t_hi = _check_range(polar, "polar", 0.0, math.pi / 2 - 1e-9)
    p_lo, p_hi = _check_range(azimuth, "azimuth", -math.inf, math.inf)
    if target is None:
        half = workspace.size / 2
        target = (half, half, workspace.table_height)
    r = rng.uniform(r_lo, r_hi)
    theta = rng.uniform(t_lo, t_hi)
    phi = rng.uniform(p_lo, p_hi)
    return camera_on_sphere(target, r, theta, phi)


def _view_matrix(T_world_cam: np.ndarray) -> list[float]:
    """OpenGL view matrix, column-major, of an OpenCV camera pose."""
    T_gl_world = np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(T_world_cam)
    return T_gl_world.T.ravel().tolist()


def _projection_matrix(intr: CameraIntrinsics) -> list[float]:
    """TinyRenderer projection matrix, column-major, reproducing ``K`` exactly."""
    W, H, n, f = intr.width, intr.height, intr.near, intr.far
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx / W
    P[0, 2] = 1.0 - 2.0 * intr.cx / W
    P[1, 1] = 2.0 * intr.fy / H
    P[1, 2] = 2.0 * (intr.cy + 1.0) / H - 1.0
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = -1.0
    return P.T.ravel().tolist()


def _client(world_or_client: Any) -> Any:
    client = getattr(world_or_client, "p", world_or_client)
    if client is None or not hasattr(client, "getCameraImage"):
        raise TypeError("render_depth needs a World or a pybullet BulletClient (an object with "
                        f"getCameraImage), got {type(world_or_client).__name__}")
    return client


def render_depth(world_or_client: Any, intrinsics: CameraIntrinsics, T_world_cam: Any, *,
                 return_segmentation: bool = False
                 ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Render a metric depth image with pybullet's TinyRenderer.

    Args:
        world_or_client: a :class:`~sbi_grasp.sim.world.World` or its ``BulletClient``.
        intrinsics: the camera intrinsics.
        T_world_cam: camera pose ``(4, 4)`` (OpenCV camera frame).
        return_segmentation: also return the body id seen by every pixel.

    Returns:
        ``depth: (H, W)`` float32, z-depth along the optical axis in metres, 0 where nothing is
        seen within the far plane; with ``return_segmentation`` also ``seg: (H, W)`` int32, the
        body id per pixel (-1 for background).
    """
    if not isinstance(intrinsics, CameraIntrinsics):
        raise TypeError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
    client = _client(world_or_client)
    T = _check_pose(T_world_cam)
    W, H = intrinsics.width, intrinsics.height
    flags = 0 if return_segmentation else pybullet.ER_NO_SEGMENTATION_MASK
    _, _, _, buffer, seg = client.getCameraImage(
        W, H, viewMatrix=_view_matrix(T), projectionMatrix=_projection_matrix(intrinsics),
        renderer=pybullet.ER_TINY_RENDERER, flags=flags, shadow=0)
    d = np.asarray(buffer, dtype=np.float64).reshape(H, W)
    n, f = intrinsics.near, intrinsics.far
    depth = f * n / (f - d * (f - n))
    depth[d >= 1.0] = 0.0
    depth = depth.astype(np.float32)
    if not return_segmentation:
        return depth
    return depth, np.asarray(seg, dtype=np.int32).reshape(H, W)


def _check_depth(depth: Any) -> np.ndarray:
    if not isinstance(depth, np.ndarray):
        raise TypeError(f"depth must be a numpy array, got {type(depth).__name__}")
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise TypeError(f"depth must be a floating-point image, got dtype {depth.dtype}")
    if not np.isfinite(depth).all():
        raise ValueError("depth contains NaN or infinite values (invalid pixels must be 0)")
    if (depth < 0).any():
        raise ValueError("depth contains negative values (invalid pixels must be 0)")
    return depth


def _check_rng(rng: Any) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


@runtime_checkable
class DepthNoise(Protocol):
    """A depth noise model: ``apply(depth, rng)`` returns a corrupted copy of ``depth``.

    ``depth: (H, W)`` metric depth with 0 for invalid pixels; the result has the same shape,
    dtype float32, and keeps invalid pixels at 0. ``depth`` itself is never modified.
    """

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...


@dataclass(frozen=True)
class NoNoise:
    """The noiseless sensor: returns a float32 copy of the depth image."""

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        _check_rng(rng)
        return _check_depth(depth).astype(np.float32, copy=True)


def _upsample_bilinear(grid: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of ``grid: (h, w)`` to ``shape = (H, W)``.

    Pixel centres are aligned (source coordinate ``(i + 0.5) h / H - 0.5``) and coordinates
    outside the grid are clamped to its border (edge replication).
    """

    def axis(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0, n_in - 1)
        i0 = np.floor(s).astype(np.intp)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, s - i0

    y0, y1, wy = axis(shape[0], grid.shape[0])
    x0, x1, wx = axis(shape[1], grid.shape[1])
    rows = grid[y0] * (1.0 - wy)[:, None] + grid[y1] * wy[:, None]
    return rows[:, x0] * (1.0 - wx) + rows[:, x1] * wx


@dataclass(frozen=True)
class DexNoise:
    r"""GIGA's "dex" depth noise (from Dex-Net 2.0), the model of the paper's section IV-A.

    For a depth image ``D`` with valid pixels ``V = {D > 0}``:

    .. math::

        α &\sim \mathrm{Gamma}(k, θ), \quad k = 1000,\ θ = 0.001
            \quad (E[α] = kθ = 1,\ \mathrm{sd}[α] = \sqrt{k}\,θ ≈ 0.0316), \\
        D' &= α D, \\
        &\text{with probability } p = 0.5: \quad
            ε_{ab} \sim \mathcal{N}(0, σ^2),\ σ = 0.005\ \mathrm{m} \text{ on an }
            \lfloor H/s \rfloor \times \lfloor W/s \rfloor \text{ grid},\ s = 4, \\
        &\qquad D'_{ij} \mathrel{+}= \mathrm{bilinear}(ε)_{ij} \quad \text{for } (i, j) \in V.

    The upsampled field is smooth over about ``s`` pixels: a pixel's standard deviation is
    ``σ sqrt(Σ w²)`` with its four bilinear weights ``w``, between 0.53 σ and σ. Unlike GIGA
    (which adds the field to every pixel), invalid pixels stay 0 here, and the resize replicates
    the grid's border instead of fading it to zero.

    Args:
        gamma_shape: shape ``k`` of the multiplicative Gamma factor.
        gamma_scale: scale ``θ`` of the multiplicative Gamma factor.
        gp_prob: probability ``p`` that the additive field is applied.
        gp_sigma: standard deviation ``σ`` of the additive field's grid values, metres.
        gp_scale: downsampling factor ``s`` of the grid (the field's correlation length, px).
    """

    gamma_shape: float = 1000.0
    gamma_scale: float = 0.001
    gp_prob: float = 0.5
    gp_sigma: float = 0.005
    gp_scale: float = 4.0

    def __post_init__(self) -> None:
        for name in ("gamma_shape", "gamma_scale", "gp_prob", "gp_sigma", "gp_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
                raise TypeError(f"DexNoise.{name} must be a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ValueError(f"DexNoise.{name} must be finite, got {value}")
        if not (self.gamma_shape > 0 and self.gamma_scale > 0):
            raise ValueError("DexNoise gamma_shape and gamma_scale must be positive, got "
                             f"{self.gamma_shape}, {self.gamma_scale}")
        if not 0.0 <= self.gp_prob <= 1.0:
            raise ValueError(f"DexNoise.gp_prob must lie in [0, 1], got {self.gp_prob}")
        if self.gp_sigma < 0:
            raise ValueError(f"DexNoise.gp_sigma must be non-negative, got {self.gp_sigma}")
        if not self.gp_scale >= 1:
            raise ValueError(f"DexNoise.gp_scale must be >= 1, got {self.gp_scale}")

    def grid_shape(self, shape: tuple[int, int]) -> tuple[int, int]:
        """Shape of the additive noise grid for an image of ``shape = (H, W)``."""
        return (max(1, int(shape[0] / self.gp_scale)), max(1, int(shape[1] / self.gp_scale)))

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Corrupt ``depth: (H, W)``; returns a new float32 ``(H, W)`` image."""
        _check_rng(rng)
        depth = _check_depth(depth)
        valid = depth > 0
        out = depth.astype(np.float64) * rng.gamma(self.gamma_shape, self.gamma_scale)
        if rng.random() < self.gp_prob:
            grid = rng.standard_normal(self.grid_shape(depth.shape)) * self.gp_sigma
            field = _upsample_bilinear(grid, depth.shape)
            out[valid] += field[valid]
        out[~valid] = 0.0
        return out.astype(np.float32)



def render_rgb(world_or_client: Any, intrinsics: CameraIntrinsics, T_world_cam: Any,
               ) -> np.ndarray:
    """Render the colour image ``(H, W, 3)`` uint8 seen by the same camera (for figures)."""
    client = _client(world_or_client)
    T = _check_pose(T_world_cam)
    W, H = intrinsics.width, intrinsics.height
    _, _, rgba, _, _ = client.getCameraImage(
        W, H, viewMatrix=_view_matrix(T), projectionMatrix=_projection_matrix(intrinsics),
        renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK)
    return np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[..., :3]
