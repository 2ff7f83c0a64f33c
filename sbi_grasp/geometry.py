"""Poses, quaternions and the workspace.

Conventions (see DESIGN.md):

* Units are SI. The workspace frame F_S has its origin at a corner of a cube of side
  ``WORKSPACE_SIZE = 0.30`` m; the table top is the plane z = ``TABLE_HEIGHT = 0.05``.
* Quaternions are unit and scalar-last ``(x, y, z, w)``, as in pybullet. ``q`` and ``-q`` are the
  same rotation; anything read from ``q`` by a network must be invariant to its sign, which is why
  :func:`quat_to_matrix` (quadratic in ``q``) is the encoding of choice.
* A grasp ``h = (x, q)`` of shape ``(*, 7)``: ``x`` is the tool centre point (TCP, the centre
  between the two finger pads) in F_S, and ``q`` rotates F_S onto the hand frame, whose z axis is
  the approach direction (pointing from the palm towards the object) and whose y axis is the
  direction in which the fingers open and close. A top-down grasp has its z axis along -z of F_S,
  e.g. ``q = (1, 0, 0, 0)``.
* Poses are 4 x 4 homogeneous matrices named ``T_a_b``: they map coordinates in frame b to
  coordinates in frame a.

Every function accepts NumPy arrays or torch tensors and returns the same kind, broadcasting over
leading batch dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "WORKSPACE_SIZE",
    "TABLE_HEIGHT",
    "Workspace",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "quat_rotate",
    "quat_from_axis_angle",
    "quat_angle",
    "random_quat",
    "random_grasps",
    "pose_matrix",
    "pose_inverse",
    "transform_points",
    "check_grasps",
    "TOP_DOWN",
    "yaw_to_matrix",
    "yaw_to_quat",
    "vertical_copies",
]

WORKSPACE_SIZE = 0.30
TABLE_HEIGHT = 0.05
#: Hand orientation of a top-down grasp (approach along -z of F_S, fingers along y of F_S).
TOP_DOWN = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Workspace:
    """The axis-aligned cube ``[lower, upper]^3`` in which grasps live (F_S coordinates)."""

    size: float = WORKSPACE_SIZE
    table_height: float = TABLE_HEIGHT

    def __post_init__(self) -> None:
        if not self.size > 0:
            raise ValueError(f"workspace size must be positive, got {self.size}")
        if not 0 <= self.table_height < self.size:
            raise ValueError(f"table height {self.table_height} outside [0, {self.size})")

    @property
    def lower(self) -> np.ndarray:
        return np.zeros(3)

    @property
    def upper(self) -> np.ndarray:
        return np.full(3, self.size)

    @property
    def volume(self) -> float:
        return self.size**3

    def contains(self, x, atol: float = 0.0):
        """``x: (*, 3)`` → boolean ``(*,)``: inside the closed cube, widened by ``atol``."""
        lib = torch if isinstance(x, torch.Tensor) else np
        return lib.all((x >= -atol) & (x <= self.size + atol), -1)


def _lib(a):
    return torch if isinstance(a, torch.Tensor) else np


def _stack(lib, items, axis=-1):
    return lib.stack(items, axis) if lib is np else torch.stack(items, dim=axis)


def quat_to_matrix(q):
    """Rotation matrix of unit quaternions. ``q: (*, 4)`` scalar-last → ``(*, 3, 3)``.

    Quadratic in ``q``, hence exactly invariant to ``q → -q``.
    """
    lib = _lib(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        _stack(lib, [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)]),
        _stack(lib, [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)]),
        _stack(lib, [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)]),
    ]
    return _stack(lib, rows, axis=-2)


def matrix_to_quat(R):
    """Unit quaternions (scalar-last, ``w >= 0``) of rotations ``R: (*, 3, 3)`` → ``(*, 4)``."""
    lib = _lib(R)
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate solutions; pick the numerically best per element (Shepperd's method).
    cands = [
        _stack(lib, [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1], 1 + t]),
        _stack(lib, [1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0],
                     m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]]),
        _stack(lib, [m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                     m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]]),
        _stack(lib, [m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]]),
    ]
    cands = _stack(lib, cands, axis=-2)  # (*, 4, 4)
    diag = _stack(lib, [1 + t, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]])
    best = diag.argmax(-1)
    if lib is np:
        q = np.take_along_axis(cands, best[..., None, None].repeat(4, -1), -2)[..., 0, :]
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return np.where(q[..., 3:4] < 0, -q, q)
    idx = best[..., None, None].expand(*best.shape, 1, 4)
    q = torch.gather(cands, -2, idx)[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quat_multiply(a, b):
    """Hamilton product ``a ⊗ b`` (rotation b first, then a). ``(*, 4), (*, 4) → (*, 4)``."""
    lib = _lib(a)
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return _stack(lib, [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def quat_conjugate(q):
    """Inverse of a unit quaternion. ``(*, 4) → (*, 4)``."""
    sign = q.new_tensor([-1.0, -1.0, -1.0, 1.0]) if isinstance(q, torch.Tensor) else np.array(
        [-1.0, -1.0, -1.0, 1.0])
    return q * sign


def quat_rotate(q, v):
    """Rotate vectors ``v: (*, 3)`` by ``q: (*, 4)``."""
    R = quat_to_matrix(q)
    return (R @ v[..., None])[..., 0]


def quat_from_axis_angle(axis, angle):
    """``axis: (*, 3)`` (normalised here), ``angle: (*,)`` radians → ``(*, 4)``."""
    lib = _lib(axis)
    n = lib.linalg.norm(axis, axis=-1, keepdims=True) if lib is np else axis.norm(dim=-1,
                                                                                   keepdim=True)
    axis = axis / n
    half = angle / 2
    s = lib.sin(half)[..., None]
    c = lib.cos(half)[..., None]
    return lib.concatenate([axis * s, c], -1) if lib is np else torch.cat([axis * s, c], -1)


def quat_angle(a, b):
    """Rotation angle (radians, in [0, π]) between rotations ``a`` and ``b``, ignoring sign."""
    lib = _lib(a)
    d = lib.abs((a * b).sum(-1))
    d = lib.clip(d, 0.0, 1.0) if lib is np else d.clamp(0.0, 1.0)
    return 2 * lib.arccos(d) if lib is np else 2 * torch.acos(d)


def random_quat(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` quaternions uniform on S³ (normalised Gaussians). → ``(n, 4)``."""
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def random_grasps(n: int, rng: np.random.Generator, dof: int = 6, low: float = 0.0,
                  high: float = WORKSPACE_SIZE) -> np.ndarray:
    """``n`` grasps with positions uniform in ``[low, high]^3`` and uniform orientations: 6-DoF
    ``(x, q)`` with ``q`` on S³ → ``(n, 7)``, or 4-DoF ``(x, u)`` with the yaw vector
    ``u = (cos θ, sin θ)`` on S¹ → ``(n, 5)``. Positions are drawn first, then orientations."""
    if dof not in (4, 6):
        raise ValueError(f"dof must be 4 or 6, got {dof!r}")
    x = rng.uniform(low, high, (n, 3))
    if dof == 6:
        return np.concatenate([x, random_quat(n, rng)], -1)
    theta = rng.uniform(0, 2 * np.pi, n)
    return np.concatenate([x, np.stack([np.cos(theta), np.sin(theta)], -1)], -1)


def pose_matrix(position, quat) -> np.ndarray:
    """4 x 4 pose from a translation ``(3,)`` and a scalar-last quaternion ``(4,)``."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.asarray(quat, dtype=float))
    T[:3, 3] = np.asarray(position, dtype=float)
    return T


def pose_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform ``(*, 4, 4)``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(T, p):
    """Apply ``T: (4, 4)`` to points ``p: (*, 3)``."""
    return p @ T[:3, :3].T + T[:3, 3]


def check_grasps(h, workspace: Workspace | None = None, *, atol: float = 1e-3,
                 name: str = "grasps") -> None:
    """Validate 6-DoF grasps ``h: (N, 7)`` as the simulator and the arm take them (NumPy or
    torch); raise ``ValueError`` naming the problem.

    Checks the shape, finiteness, quaternion norms (within ``atol`` of 1; zero is refused) and,
    when ``workspace`` is given, that every position lies inside it. The ratio network's inputs,
    6-DoF or 4-DoF tensors of any leading shape, are checked by
    :func:`sbi_grasp.nets.ratio.check_ratio_grasps`.
    """
    a = h.detach().cpu().numpy() if isinstance(h, torch.Tensor) else np.asarray(h)
    if a.ndim != 2 or a.shape[-1] != 7:
        raise ValueError(f"{name} must have shape (N, 7) = (x, q); got {tuple(a.shape)}")
    bad = ~np.isfinite(a).all(-1)
    if bad.any():
        raise ValueError(f"{name} contain NaN or infinite values (rows {np.flatnonzero(bad)[:5]})")
    norms = np.linalg.norm(a[:, 3:], axis=-1)
    if (norms < 1e-8).any():
        rows = np.flatnonzero(norms < 1e-8)[:5]
        raise ValueError(f"{name} contain a zero quaternion (rows {rows})")
    off = np.abs(norms - 1) > atol
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise ValueError(f"{name}: quaternion {i} is not unit (norm {norms[i]:.6f}); normalise it")
    if workspace is not None:
        out = ~workspace.contains(a[:, :3])
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise ValueError(
                f"{name}: position {i} = {a[i, :3].round(4).tolist()} is outside the workspace "
                f"[0, {workspace.size}]^3")


def yaw_to_matrix(u):
    """Top-down hand orientation turned by a yaw about the z axis of F_S.

    ``u: (*, 2)`` is the unit vector ``(cos θ, sin θ)`` on S¹ (the 4-DoF orientation) →
    ``(*, 3, 3)``, the rotation ``Rz(θ) · diag(1, -1, -1)``: approach along -z of F_S and the
    hand's y axis (the fingers' direction) along ``(s, -c, 0)``. ``θ = 0`` gives ``TOP_DOWN``.
    """
    lib = _lib(u)
    c, s = u[..., 0], u[..., 1]
    zero = c * 0
    one = zero + 1
    rows = [_stack(lib, [c, s, zero]), _stack(lib, [s, -c, zero]), _stack(lib, [zero, zero, -one])]
    return _stack(lib, rows, axis=-2)


def yaw_to_quat(u):
    """Scalar-last quaternion of :func:`yaw_to_matrix`. ``u: (*, 2)`` → ``(*, 4)``."""
    return matrix_to_quat(yaw_to_matrix(u))


def vertical_copies(h: np.ndarray, max_tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exactly top-down versions of the grasps that approach within ``max_tilt`` of straight down.

    ``h: (K, 7)`` grasps, ``max_tilt`` in radians → ``(copies (M, 7), index (M,))``: for each
    grasp ``h[index[i]]`` whose approach axis is within ``max_tilt`` of -z of F_S, the grasp with
    the same TCP, its approach along -z and its closing axis the original's projected onto the
    horizontal plane (NumPy only).
    """
    h = np.asarray(h, dtype=float).reshape(-1, 7)
    if not 0 <= max_tilt < np.pi / 2:
        raise ValueError(f"max_tilt must be in [0, π/2) radians, got {max_tilt}")
    R = quat_to_matrix(h[:, 3:])
    index = np.flatnonzero(-R[:, 2, 2] >= np.cos(max_tilt) - 1e-12)
    y = R[index, :2, 1]  # closing axes, horizontal part (|y_z| <= sin(max_tilt) < 1)
    y = y / np.linalg.norm(y, axis=1, keepdims=True)
    copies = np.concatenate([h[index, :3], yaw_to_quat(np.stack([-y[:, 1], y[:, 0]], 1))], 1)
    return copies, index
