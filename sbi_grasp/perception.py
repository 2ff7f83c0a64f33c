r"""From depth images to point clouds in F_S, and occupancy labels for the occupancy network.

Observation (paper section II-B, eq. 19): ``P = f(I, T_WC, K)``, a cloud of exactly 2048 points
in the workspace frame F_S. A valid pixel ``(u, v)`` with depth ``Z > 0`` back-projects to

.. math::

    p_C = Z \, K^{-1} (u, v, 1)^T = \left( \frac{(u - c_x) Z}{f_x},\ \frac{(v - c_y) Z}{f_y},\ Z
    \right), \qquad p_S = R_{WC}\, p_C + t_{WC},

(the world frame is F_S; pixel centres are at integer ``(u, v)``, as in
:mod:`sbi_grasp.sim.camera`). The paper's "segmentation model" (Fig. 3), which keeps the pixels
that belong to objects, is the geometric segmentation of :func:`object_points`: keep the points
inside the workspace cube and drop the table, ``z <= table_height + margin``. The survivors are
resampled to exactly ``num_points`` (:func:`point_cloud`).

Depth scale (:func:`table_depth_scale`): a depth camera's dominant error is a global scale of the
depth image (the Gamma factor α of :class:`~sbi_grasp.sim.camera.DexNoise`, sd ≈ 3 %, about 1.8 cm
at 0.6 m). Scaling every depth by α moves each point along its ray, ``p' = c + α (p - c)`` with
``c`` the camera centre, which maps the table top ``z = h`` to the parallel plane
``z = c_z + α (h - c_z)``: the table then passes a fixed-height cut in about a quarter of the
images (or is cut off with the objects' bases in the others). Each point gives the scale it would
have if it lay on the table, ``α_i = (p_z - c_z) / (h - c_z)``; the table's points agree on one
value, the densest mode of ``α_i`` over the workspace's footprint, and the cloud is mapped back by
``p = c + (p' - c) / α̂``. This is the known-table calibration a real cell would run; it recovers
α to about 1e-4 on packed scenes, and leaves the local additive noise (≤ 5 mm) alone, which the
1 cm table margin absorbs.

Occupancy (the label ``o`` of eq. 4): a point is occupied when it lies inside any object. Labels
come from the posed object meshes: for a watertight mesh, ray parity (an odd number of surface
crossings along a ray; both directions are cast with Embree, and where they disagree the
generalised winding number decides; a watertight mesh of several components, such as an
overlapping convex decomposition, is the union of its components); for a mesh that is not
watertight, the generalised winding number (Jacobson et al. 2013)

.. math::

    w(p) = \frac{1}{4 \pi} \sum_{f} Ω_f(p), \qquad
    \tan \frac{Ω_f}{2} = \frac{a \cdot (b \times c)}
        {|a||b||c| + (a \cdot b)|c| + (a \cdot c)|b| + (b \cdot c)|a|},

with ``a, b, c`` the triangle's vertices minus ``p``; ``p`` is inside when ``w(p) >= 1/2``. For a
closed, consistently oriented surface ``w`` is exactly 1 inside and 0 outside, even when the
mesh's vertices are not merged; for a surface with holes it degrades gracefully.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from sbi_grasp.geometry import Workspace

__all__ = [
    "EmptyCloudError",
    "TooFewPointsError",
    "MIN_OBJECT_POINTS",
    "depth_to_points",
    "table_depth_scale",
    "object_points",
    "resample_points",
    "voxel_downsample",
    "caliper_width",
    "top_width",
    "point_cloud",
    "prepare_cloud",
    "cloud_from_depth",
    "camera_matrix",
    "camera_pose_matrix",
    "read_cloud",
    "read_depth",
    "check_point_cloud",
    "occupancy_labels",
    "winding_number",
    "sample_surface",
    "occupancy_samples",
]

_WORKSPACE = Workspace()
#: Fewest distinct object points a cloud must hold to be planned on. The networks read clouds of
#: 2,048 points; below 1/8 of that, resampling repeats every point more than eight times on
#: average and the tri-plane features of the occupancy encoder are mostly empty cells.
MIN_OBJECT_POINTS = 256


class EmptyCloudError(ValueError):
    """No point of a view lies on an object: nothing inside the workspace above the table."""


class TooFewPointsError(ValueError):
    """A cloud with fewer object points than :data:`MIN_OBJECT_POINTS`."""
#: Number of (point, triangle) pairs evaluated at once by :func:`winding_number`.
_WINDING_CHUNK = 500_000


def _check_rng(rng: Any) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


def _check_points(points: Any, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (M, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} contain NaN or infinite values")
    return p


def depth_to_points(depth: np.ndarray, K: Any, T_world_cam: Any) -> np.ndarray:
    """Back-project the valid pixels of a depth image into world (F_S) coordinates.

    Args:
        depth: ``(H, W)`` z-depth in metres, 0 (or non-finite) for invalid pixels.
        K: intrinsic matrix ``(3, 3)``.
        T_world_cam: camera pose ``(4, 4)`` (OpenCV camera frame).

    Returns:
        ``(M, 3)`` float64, one point per valid pixel, in row-major pixel order.
    """
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) numpy array, got "
                         f"{getattr(depth, 'shape', type(depth).__name__)}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite 3 x 3 matrix, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError("K must have positive focal lengths and last row (0, 0, 1)")
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_world_cam must be a finite 4 x 4 matrix, got shape {T.shape}")
    d = depth.astype(np.float64, copy=False)
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u]
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) * z / fy
    x = ((u - cx) * z - skew * y) / fx
    # Written out per component: a BLAS (M, 3) @ (3, 3) product is slower and thread-bound.
    R, t = T[:3, :3], T[:3, 3]
    return np.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3)], axis=-1)


#: Range of depth scales searched by :func:`table_depth_scale` (Dex noise: α within ±6 σ).
_SCALE_RANGE = (0.8, 1.2)
#: Histogram bin of the scale search, and the half-width of the window that smooths it (bins).
_SCALE_BIN = 0.001
_SCALE_WINDOW = 10
#: A mode counts as a surface when its smoothed density is this fraction of the densest's.
_SCALE_SURFACE = 0.25
#: Points within this relative scale of the mode are the table's (the additive noise is ≤ 1 %).
_SCALE_INLIER = 0.015
#: Fewest table points for a scale estimate to be trusted.
_SCALE_MIN_INLIERS = 500


def table_depth_scale(points: Any, camera_position: Any,
                      workspace: Workspace = _WORKSPACE) -> float | None:
    r"""The global depth scale α of a view, estimated from the table top (see the module notes).

    Every point above the workspace's footprint gives ``α_i = (c_z - p_z) / (c_z - h)``, the
    scale at which it would lie on the table. Flat surfaces are dense modes of ``α_i``; the
    table is the lowest of them, i.e. the mode of largest ``α``: a flat object top (a box's lid,
    possibly seen by more pixels than the table) has a smaller ``α_i``. The estimate is the
    median of ``α_i`` within 1.5 % of the largest-``α`` mode whose smoothed density reaches a
    quarter of the densest mode's.

    Args:
        points: ``(M, 3)`` back-projected points in F_S (all valid pixels, not yet segmented).
        camera_position: the camera centre ``c`` in F_S, ``(3,)``.
        workspace: gives the table height ``h`` and the footprint searched.

    Returns:
        ``α̂`` in ``[0.8, 1.2]``, or ``None`` when fewer than 500 points agree on a table.
    """
    p = _check_points(points)
    c = np.asarray(camera_position, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"camera_position must be a finite (3,) vector, got shape {c.shape}")
    drop = c[2] - workspace.table_height
    if not drop > 0:
        raise ValueError(f"the camera (z = {c[2]:.3f}) must be above the table top "
                         f"(z = {workspace.table_height})")
    size = workspace.size
    above = (p[:, 0] >= 0) & (p[:, 0] <= size) & (p[:, 1] >= 0) & (p[:, 1] <= size)
    alpha = (c[2] - p[above, 2]) / drop
    lo, hi = _SCALE_RANGE
    alpha = alpha[(alpha > lo) & (alpha < hi)]
    if len(alpha) < _SCALE_MIN_INLIERS:
        return None
    bins = int(round((hi - lo) / _SCALE_BIN))
    hist, edges = np.histogram(alpha, bins=bins, range=(lo, hi))
    density = np.convolve(hist, np.ones(2 * _SCALE_WINDOW + 1), mode="same")
    # The last bin dense enough to be a surface, then up to the top of that mode.
    last = np.flatnonzero(density >= _SCALE_SURFACE * density.max())[-1]
    near = slice(max(0, last - 3 * _SCALE_WINDOW), last + 1)
    peak = near.start + int(np.argmax(density[near]))
    mode = 0.5 * (edges[peak] + edges[peak + 1])
    inliers = alpha[np.abs(alpha - mode) < _SCALE_INLIER]
    if len(inliers) < _SCALE_MIN_INLIERS:
        return None
    return float(np.median(inliers))


def object_points(points: Any, workspace: Workspace = _WORKSPACE,
                  table_margin: float = 0.01) -> np.ndarray:
    """Geometric segmentation: the points of ``points: (M, 3)`` that belong to objects.

    Keeps the points inside the workspace cube whose height is above the table top by more than
    ``table_margin`` (the paper's segmentation model). Returns ``(M', 3)``.
    """
    p = _check_points(points)
    if not (math.isfinite(table_margin) and table_margin >= 0):
        raise ValueError(f"table_margin must be a non-negative number, got {table_margin}")
    keep = workspace.contains(p) & (p[:, 2] > workspace.table_height + table_margin)
    return p[keep]


def resample_points(points: Any, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Resample ``points: (M, 3)`` to exactly ``num_points`` rows, in random order.

    With ``M >= num_points`` a subset without replacement; with fewer, every point once plus
    ``num_points - M`` drawn with replacement.
    """
    _check_rng(rng)
    p = _check_points(points)
    if isinstance(num_points, bool) or not isinstance(num_points, int | np.integer):
        raise TypeError(f"num_points must be an integer, got {type(num_points).__name__}")
    if num_points < 1:
        raise ValueError(f"num_points must be positive, got {num_points}")
    m = len(p)
    if m == 0:
        raise ValueError("cannot resample: there are no points")
    if m >= num_points:
        idx = rng.choice(m, size=num_points, replace=False)
    else:
        idx = np.concatenate([np.arange(m), rng.integers(0, m, size=num_points - m)])
        rng.shuffle(idx)
    return p[idx]


def voxel_downsample(points: Any, voxel: float) -> np.ndarray:
    """Centroids of the occupied cells of a grid of side ``voxel``. ``(N, 3) → (M, 3)``."""
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or infinite values")
    if not voxel > 0:
        raise ValueError(f"voxel size must be positive, got {voxel}")
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.reshape(-1), points)
    return sums / counts[:, None]


def point_cloud(depth: np.ndarray, K: Any, T_world_cam: Any, rng: np.random.Generator,
                workspace: Workspace = _WORKSPACE, num_points: int = 2048,
                table_margin: float = 0.01, correct_scale: bool = True,
                min_points: int = 1) -> np.ndarray:
    """The observation ``P = f(I, T_WC, K)`` (eq. 19): object points in F_S, exactly sized.

    Back-projects the valid pixels (:func:`depth_to_points`), undoes the view's global depth
    scale measured on the table (:func:`table_depth_scale`; skipped when the table is not seen),
    segments the objects by removing everything outside the workspace and the table
    (:func:`object_points`), and resamples to ``num_points`` (:func:`resample_points`).

    Args:
        depth: ``(H, W)`` depth image in metres (0 = invalid).
        K: intrinsic matrix ``(3, 3)``.
        T_world_cam: camera pose ``(4, 4)``.
        rng: random generator for the resampling.
        workspace: the workspace cube.
        num_points: size of the returned cloud.
        table_margin: points up to this height above the table top count as table, metres.
        correct_scale: undo the global depth scale (``False``: the raw back-projection).
        min_points: fewest distinct object points accepted.

    Returns:
        ``(num_points, 3)`` float32 in F_S.

    Raises:
        EmptyCloudError: when no object point remains (e.g. an empty table).
        TooFewPointsError: when fewer than ``min_points`` distinct object points remain.
    """
    _check_rng(rng)
    pts = depth_to_points(depth, K, T_world_cam)
    if correct_scale and len(pts):
        c = np.asarray(T_world_cam, dtype=np.float64)[:3, 3]
        alpha = table_depth_scale(pts, c, workspace)
        if alpha is not None:
            pts = c + (pts - c) / alpha
    pts = object_points(pts, workspace, table_margin)
    if len(pts) == 0:
        raise EmptyCloudError("point cloud has no points: no valid depth pixel lies inside the "
                         f"workspace above the table (z > {workspace.table_height} + "
                         f"{table_margin}); is the table empty or the camera looking away?")
    if min_points > 1:
        _check_enough(pts, min_points, num_points)
    return resample_points(pts, num_points, rng).astype(np.float32)


def _integer(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    return int(value)


def prepare_cloud(points: Any, rng: np.random.Generator, workspace: Workspace = _WORKSPACE,
                  num_points: int = 2048, table_margin: float = 0.01,
                  min_points: int = MIN_OBJECT_POINTS) -> np.ndarray:
    """A cloud given in F_S made ready for planning: object points only, exactly sized.

    Drops the points outside the workspace cube and those of the table (:func:`object_points`)
    and resamples the rest to ``num_points`` (:func:`resample_points`; a cloud that already
    holds exactly ``num_points`` object points is kept as it is, in its order).

    Args:
        points: ``(N, 3)`` in the workspace frame F_S, metres.
        rng: random generator for the resampling.
        workspace: the workspace cube and its table height.
        num_points: size of the returned cloud.
        table_margin: points up to this height above the table top count as table, metres.
        min_points: fewest distinct object points accepted (:data:`MIN_OBJECT_POINTS`).

    Returns:
        ``(num_points, 3)`` float32 in F_S.

    Raises:
        EmptyCloudError: no point lies inside the workspace above the table.
        TooFewPointsError: fewer than ``min_points`` distinct object points.
    """
    _check_rng(rng)
    min_points = _integer(min_points, "min_points")
    p = _check_points(points)
    if len(p) == 0:
        raise EmptyCloudError("the point cloud holds no points: nothing to grasp")
    obj = object_points(p, workspace, table_margin)
    if len(obj) == 0:
        raise EmptyCloudError(
            f"nothing above the table: none of the cloud's {len(p)} points lies inside the "
            f"workspace [0, {workspace.size}]^3 higher than the table top (z > "
            f"{workspace.table_height} + {table_margin} m); is the cloud in the workspace frame, "
            "in metres?")
    _check_enough(obj, min_points, num_points)
    if len(obj) == num_points:
        return obj.astype(np.float32)
    return resample_points(obj, num_points, rng).astype(np.float32)


def _check_enough(obj: np.ndarray, min_points: int, num_points: int) -> None:
    distinct = len(np.unique(obj, axis=0))
    if distinct < min_points:
        raise TooFewPointsError(
            f"the cloud holds {distinct} distinct object points above the table; planning needs "
            f"at least {min_points}: the networks read {num_points}-point clouds, and one "
            f"resampled from fewer than {min_points} points repeats each point more than "
            f"{num_points // min_points} times")


def camera_matrix(intrinsics: Any) -> np.ndarray:
    """The ``(3, 3)`` intrinsic matrix ``K`` of a pinhole camera.

    Args:
        intrinsics: ``(fx, fy, cx, cy)`` in pixels (pixel centres at integers), a ``(3, 3)``
            matrix, or an object with a ``K`` attribute such as
            :class:`~sbi_grasp.sim.camera.CameraIntrinsics`.
    """
    a = np.asarray(getattr(intrinsics, "K", intrinsics), dtype=np.float64)
    if a.shape == (4,):
        fx, fy, cx, cy = a
        a = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif a.shape != (3, 3):
        raise ValueError(f"intrinsics must be (fx, fy, cx, cy) or a 3 x 3 matrix, got shape "
                         f"{a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("intrinsics must be finite numbers")
    if not (a[0, 0] > 0 and a[1, 1] > 0):
        raise ValueError(f"focal lengths must be positive, got fx = {a[0, 0]}, fy = {a[1, 1]}")
    if not np.allclose(a[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"the intrinsic matrix's last row must be (0, 0, 1), got {a[2]}")
    return a


def camera_pose_matrix(pose: Any) -> np.ndarray:
    """The camera pose ``T_ws_cam (4, 4)``: camera frame (OpenCV axes) → workspace frame F_S.

    Args:
        pose: ``(x, y, z, qx, qy, qz, qw)`` (position in metres, scalar-last unit quaternion)
            or a ``(4, 4)`` rigid transform.
    """
    a = np.asarray(pose, dtype=np.float64)
    if a.shape not in ((7,), (4, 4)):
        raise ValueError(f"camera pose must be (x, y, z, qx, qy, qz, qw) or a 4 x 4 matrix, "
                         f"got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("camera pose must be finite numbers")
    if a.shape == (7,):
        norm = float(np.linalg.norm(a[3:]))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"the camera pose's quaternion (qx, qy, qz, qw) must have unit "
                             f"length, got {norm:.4f}")
        from sbi_grasp.geometry import pose_matrix

        return pose_matrix(a[:3], a[3:] / norm)
    R = a[:3, :3]
    if (not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0])
            or not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0):
        raise ValueError("camera pose matrix must be a rigid transform (rotation, translation, "
                         "last row (0, 0, 0, 1))")
    return a


def cloud_from_depth(depth: Any, intrinsics: Any, T_ws_cam: Any, *,
                     rng: np.random.Generator | None = None, seed: int = 0,
                     workspace: Workspace = _WORKSPACE, num_points: int = 2048,
                     table_margin: float = 0.01, min_points: int = MIN_OBJECT_POINTS,
                     correct_scale: bool = True) -> np.ndarray:
    """The cloud a planner reads, from a depth camera's image (the package's own perception).

    Back-projects the image, undoes the global depth scale measured on the table, removes the
    table and everything outside the workspace, and resamples to ``num_points``
    (:func:`point_cloud`), after checking the inputs a real camera supplies.

    Args:
        depth: ``(H, W)`` z-depth in metres; 0 or NaN where the camera has no reading.
        intrinsics: ``(fx, fy, cx, cy)`` in pixels, or ``K (3, 3)`` (:func:`camera_matrix`).
        T_ws_cam: the camera in the workspace frame, ``(x, y, z, qx, qy, qz, qw)`` or
            ``(4, 4)``, OpenCV camera axes: x right, y down, z along the view
            (:func:`camera_pose_matrix`).
        rng: random generator for the resampling (default: ``default_rng(seed)``).
        seed: seed of the default generator.
        workspace, num_points, table_margin, correct_scale: as for :func:`point_cloud`.
        min_points: fewest distinct object points accepted (:data:`MIN_OBJECT_POINTS`).

    Returns:
        ``(num_points, 3)`` float32 in F_S.

    Raises:
        ValueError: a depth image, intrinsics or pose of the wrong shape or values.
        EmptyCloudError: nothing above the table in view.
        TooFewPointsError: fewer than ``min_points`` object points in view.
    """
    if rng is None:
        rng = np.random.default_rng(seed)
    d = np.asarray(depth)
    if d.ndim != 2 or min(d.shape) < 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {d.shape}")
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise ValueError(f"depth must hold numbers, got dtype {d.dtype}")
    d = d.astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        raise EmptyCloudError("the depth image holds no reading (every pixel is 0, negative or "
                              "NaN)")
    if (np.isfinite(d) & (d < 0)).any():
        raise ValueError("depth holds negative values; mark missing readings with 0 or NaN")
    far = float(np.median(d[valid]))
    if far > 20.0:
        raise ValueError(f"depth is in metres, but its median reading is {far:.0f}: "
                         "millimetres? divide by 1000 (a 16-bit PNG is read as millimetres)")
    K = camera_matrix(intrinsics)
    h, w = d.shape
    if not (0 <= K[0, 2] <= w - 1 and 0 <= K[1, 2] <= h - 1):
        raise ValueError(f"the principal point (cx, cy) = ({K[0, 2]}, {K[1, 2]}) lies outside "
                         f"the {w} x {h} depth image; are the intrinsics those of this image?")
    T = camera_pose_matrix(T_ws_cam)
    if not T[2, 3] > workspace.table_height:
        raise ValueError(f"the camera (z = {T[2, 3]:.3f} m) must be above the table top "
                         f"(z = {workspace.table_height} m in the workspace frame)")
    return point_cloud(np.where(valid, d, 0.0), K, T, rng, workspace=workspace,
                       num_points=num_points, table_margin=table_margin,
                       correct_scale=correct_scale, min_points=min_points)


_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _read_npy(path: Path, what: str) -> np.ndarray:
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(_ZIP_MAGIC):
        raise ValueError(f"{path} is an .npz archive, not a .npy array; save the {what} alone "
                         "with numpy.save")
    if not head.startswith(_NPY_MAGIC):
        raise ValueError(f"{path} is not a .npy array (numpy.save's format)")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise ValueError(f"{path} holds Python objects, not an array of numbers") from err
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{path} holds an array of dtype {a.dtype}, not numbers")
    return a


def read_cloud(path: Any) -> np.ndarray:
    """A point cloud ``(N, 3)`` from a ``.npy`` file (``numpy.save``), as float64."""
    path = Path(path)
    a = _read_npy(path, "point cloud")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{path} holds an array of shape {a.shape}; a point cloud is (N, 3)")
    return a.astype(np.float64)


def read_depth(path: Any) -> np.ndarray:
    """A depth image ``(H, W)`` in metres: a ``.npy`` array in metres, or a 16-bit PNG in mm.

    A PNG's 0 (no reading) stays 0.
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(_PNG_MAGIC):
        from PIL import Image

        with Image.open(path) as im:
            mode = im.mode
            a = np.asarray(im)
        if mode not in ("I;16", "I;16B", "I;16L", "I") or a.ndim != 2:
            raise ValueError(f"{path} is a PNG of mode {mode!r}; a depth PNG is one 16-bit "
                             "channel in millimetres")
        return a.astype(np.float64) / 1000.0
    a = _read_npy(path, "depth image")
    if a.ndim != 2:
        raise ValueError(f"{path} holds an array of shape {a.shape}; a depth image is (H, W)")
    return a.astype(np.float64)


def check_point_cloud(P: Any, workspace: Workspace = _WORKSPACE, margin: float = 0.05, *,
                      num_points: int | None = None, name: str = "point cloud") -> None:
    """Validate a point cloud ``P: (N, 3)`` or a batch ``(B, N, 3)``; raise ``ValueError``.

    Checks the shape (``N >= 1``, and ``N == num_points`` when given), finiteness, and that no
    point lies farther than ``margin`` outside the workspace cube. Accepts numpy arrays and
    torch tensors.
    """
    if isinstance(P, torch.Tensor):
        a = P.detach().cpu().numpy()
    elif isinstance(P, np.ndarray):
        a = P
    else:
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(P).__name__}")
    if a.ndim not in (2, 3) or a.shape[-1] != 3 or a.shape[-2] < 1 or 0 in a.shape:
        raise ValueError(f"{name} must have shape (N, 3) or (B, N, 3) with N >= 1, "
                         f"got {tuple(a.shape)}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise TypeError(f"{name} must hold real numbers, got dtype {a.dtype}")
    if num_points is not None and a.shape[-2] != num_points:
        raise ValueError(f"{name} must have {num_points} points, got {a.shape[-2]}")
    finite = np.isfinite(a)
    if not finite.all():
        raise ValueError(f"{name} contains NaN or infinite values "
                         f"({int((~finite.all(-1)).sum())} points)")
    outside = ~workspace.contains(a, atol=margin)
    if outside.any():
        first = np.argwhere(outside)[0]
        raise ValueError(f"{name}: {int(outside.sum())} points lie more than {margin} m outside "
                         f"the workspace [0, {workspace.size}]^3, e.g. point {tuple(first)} = "
                         f"{a[tuple(first)].round(4).tolist()}")


def _check_meshes(meshes: Any) -> list[trimesh.Trimesh]:
    if isinstance(meshes, trimesh.Trimesh):
        raise TypeError("meshes must be a sequence of trimesh.Trimesh; wrap a single mesh in a "
                        "list")
    meshes = list(meshes)
    for i, m in enumerate(meshes):
        if not isinstance(m, trimesh.Trimesh):
            raise TypeError(f"meshes[{i}] must be a trimesh.Trimesh, got {type(m).__name__}")
        if len(m.faces) == 0:
            raise ValueError(f"meshes[{i}] has no faces")
    return meshes


def winding_number(mesh: trimesh.Trimesh, points: Any) -> np.ndarray:
    """Generalised winding number of ``mesh`` at ``points: (M, 3)`` → ``(M,)`` float64.

    Exact up to rounding (1 inside, 0 outside) for closed, consistently oriented surfaces;
    vectorised over (point, triangle) pairs in chunks.
    """
    p = _check_points(points)
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    out = np.zeros(len(p))
    step = max(1, _WINDING_CHUNK // len(tri))
    for s in range(0, len(p), step):
        q = p[s:s + step]
        # Vertex coordinates relative to the points, each (m, F).
        a, b, c = ([tri[None, :, k, i] - q[:, i, None] for i in range(3)] for k in range(3))
        la = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        lb = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        lc = np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        det = (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])
               + a[2] * (b[0] * c[1] - b[1] * c[0]))
        ab = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        ac = a[0] * c[0] + a[1] * c[1] + a[2] * c[2]
        bc = b[0] * c[0] + b[1] * c[1] + b[2] * c[2]
        den = la * lb * lc + ab * lc + ac * lb + bc * la
        out[s:s + step] = np.arctan2(det, den).sum(-1) / (2 * np.pi)
    return out


def _ray_parity(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parity of surface crossings forwards and backwards along one fixed direction."""
    direction = np.array([0.4395064455, 0.617598629942, 0.652231566745])
    m = len(points)
    origins = np.concatenate([points, points])
    dirs = np.concatenate([np.tile(direction, (m, 1)), np.tile(-direction, (m, 1))])
    _, index_ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    hits = np.bincount(index_ray, minlength=2 * m).reshape(2, m)
    return hits[0] % 2 == 1, hits[1] % 2 == 1


def _solid_contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(points), dtype=bool)
    lo, hi = mesh.bounds
    near = np.all((points >= lo) & (points <= hi), axis=-1)
    if not near.any():
        return inside
    q = points[near]
    if mesh.is_watertight:
        forward, backward = _ray_parity(mesh, q)
        result = forward.copy()
        ambiguous = forward != backward
        if ambiguous.any():
            result[ambiguous] = winding_number(mesh, q[ambiguous]) >= 0.5
    else:
        result = winding_number(mesh, q) >= 0.5
    inside[near] = result
    return inside


def _mesh_contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    if mesh.is_watertight and mesh.body_count > 1:
        # Ray parity is wrong where closed components overlap (e.g. convex decompositions):
        # treat every component as a solid and take the union.
        inside = np.zeros(len(points), dtype=bool)
        for part in mesh.split(only_watertight=False):
            todo = ~inside
            inside[todo] = _solid_contains(part, points[todo])
        return inside
    return _solid_contains(mesh, points)


def occupancy_labels(meshes: Sequence[trimesh.Trimesh], points: Any) -> np.ndarray:
    """Occupancy ``o`` of ``points: (M, 3)``: inside any of the ``meshes`` → ``(M,)`` bool.

    Meshes are posed in F_S. Watertight meshes use Embree ray parity (winding number where the
    two ray directions disagree); a watertight mesh of several connected components (e.g. a
    convex decomposition whose parts overlap) is the union of its components, each a solid;
    other meshes use the generalised winding number (:func:`winding_number`, ``w >= 1/2``).
    Every test is restricted to the points inside the mesh's bounding box.
    """
    meshes = _check_meshes(meshes)
    p = _check_points(points)
    occupied = np.zeros(len(p), dtype=bool)
    for mesh in meshes:
        todo = ~occupied
        if todo.any():
            occupied[todo] = _mesh_contains(mesh, p[todo])
    return occupied


def sample_surface(meshes: Sequence[trimesh.Trimesh], count: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``count`` points uniform over the union of the meshes' surfaces (by area) → ``(count, 3)``.

    A face is drawn with probability proportional to its area, then a point uniformly inside it
    (``r1, r2 ~ U(0, 1)``, barycentric ``(1 - √r1, √r1 (1 - r2), √r1 r2)``).
    """
    _check_rng(rng)
    meshes = _check_meshes(meshes)
    if not meshes:
        raise ValueError("cannot sample surface points: no meshes given")
    tri = np.concatenate([np.asarray(m.triangles, dtype=np.float64) for m in meshes])
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    total = area.sum()
    if not total > 0:
        raise ValueError("cannot sample surface points: the meshes have zero area")
    face = rng.choice(len(tri), size=count, p=area / total)
    r1 = np.sqrt(rng.random(count))
    r2 = rng.random(count)
    t = tri[face]
    return ((1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1]
            + (r1 * r2)[:, None] * t[:, 2])


def occupancy_samples(meshes: Sequence[trimesh.Trimesh], rng: np.random.Generator,
                      workspace: Workspace = _WORKSPACE, num_uniform: int = 2048,
                      num_surface: int = 2048, surface_sigma: float = 0.01
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Training points and labels for the occupancy network of one scene.

    ``num_uniform`` points uniform in the workspace cube, then ``num_surface`` points near the
    object surfaces: a surface sample (:func:`sample_surface`) plus an isotropic Gaussian offset
    ``N(0, surface_sigma² I)``, clipped into the cube. Labels by :func:`occupancy_labels`.

    Args:
        meshes: the object meshes, posed in F_S.
        rng: the random generator.
        workspace: the workspace cube.
        num_uniform: number of uniform points.
        num_surface: number of near-surface points (requires at least one mesh when > 0).
        surface_sigma: standard deviation of the offsets from the surface, metres.

    Returns:
        ``points: (num_uniform + num_surface, 3)`` float32, uniform points first, and
        ``labels: (num_uniform + num_surface,)`` bool (True = inside an object).
    """
    _check_rng(rng)
    meshes = _check_meshes(meshes)
    for name, value in (("num_uniform", num_uniform), ("num_surface", num_surface)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
        if value < 0:
            raise ValueError(f"{name} must be non-negative, got {value}")
    if num_uniform + num_surface == 0:
        raise ValueError("occupancy_samples: num_uniform + num_surface must be positive")
    if not (math.isfinite(surface_sigma) and surface_sigma >= 0):
        raise ValueError(f"surface_sigma must be a non-negative number, got {surface_sigma}")
    uniform = rng.uniform(0.0, workspace.size, size=(num_uniform, 3))
    if num_surface > 0:
        near = sample_surface(meshes, num_surface, rng)
        near = near + rng.normal(0.0, surface_sigma, size=near.shape)
        near = np.clip(near, 0.0, workspace.size)
    else:
        near = np.zeros((0, 3))
    points = np.concatenate([uniform, near]).astype(np.float32)
    return points, occupancy_labels(meshes, points)


def caliper_width(xy: np.ndarray) -> float:
    """The smallest width of the planar point set ``xy (N, 2)`` over all directions (the
    narrowest slot it passes through); 0 for fewer than three points or collinear ones."""
    from scipy.spatial import ConvexHull, QhullError

    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) < 3:
        return 0.0
    try:
        hull = xy[ConvexHull(xy).vertices]
    except QhullError:  # collinear or repeated points: no area, so no width
        return 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([-edges[:, 1], edges[:, 0]], 1) / np.linalg.norm(edges, axis=1)[:, None]
    spans = hull @ normals.T
    return float((spans.max(axis=0) - spans.min(axis=0)).min())


def top_width(points: np.ndarray, x: Sequence[float], *, radius: float = 0.015,
              band: float = 0.01, link: float = 0.006,
              return_top: bool = False) -> float | tuple[float, np.ndarray]:
    """The narrowest width of the top of what lies under ``x`` in the cloud ``points (N, 3)``
    (F_S): a lower bound of how far a hand must open to close across it horizontally.

    The top is the highest cloud point within ``radius`` of ``x`` horizontally; the points
    within ``band`` of its height, linked where closer than ``link`` horizontally, form the top
    faces seen there; the part holding the point nearest to ``x`` is the object's, and its
    :func:`caliper_width` the result. A camera sees part of an object, so the width is at most
    the object's. ``nan`` when no point lies within ``radius``. ``return_top`` also returns
    that part's points ``(M, 3)`` (none with ``nan``).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=float).reshape(-1, 3)
    x = np.asarray(x, dtype=float).reshape(-1)[:3]
    d = np.linalg.norm(points[:, :2] - x[:2], axis=1)
    near = d < radius
    if not near.any():
        return (float("nan"), points[:0]) if return_top else float("nan")
    top = points[np.abs(points[:, 2] - points[near, 2].max()) <= band]
    pairs = cKDTree(top[:, :2]).query_pairs(link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(top), len(top)))
    _, label = connected_components(graph, directed=False)
    seed = int(np.argmin(np.linalg.norm(top[:, :2] - x[:2], axis=1)))
    part = top[label == label[seed]]
    width = caliper_width(part[:, :2])
    return (width, part) if return_top else width
