r"""The likelihood-to-evidence ratio classifier r(S | h, o, P) and its ensemble.

Paper section III-B (eqs. 5-11), section V-A (4-DoF variant) and Fig. 3.

The classifier ``d_φ(S, h, o, P) = σ(ℓ_φ(S, h, P))`` separates joint tuples from tuples of the
product of marginals; at the optimum ``d / (1 - d) = r`` (eq. 8), so the log-ratio is the logit
itself (eq. 9):  ``log r_φ(S | h, o, P) = ℓ_φ(S, h, P)``. Probabilities are never formed.

Inputs of ℓ_φ, for a grasp ``h = (x, q)`` (6-DoF, ``(*, 7)``) or ``h = (x, u)`` (4-DoF top-down,
``(*, 5)``, ``u = (cos θ, sin θ)``):

* local features Ψ(P, h): on each used plane, an ``r x r`` window of side ``crop_size`` metres
  (the gripper's scale), centred on the projection of ``x``, is resampled with
  ``F.affine_grid`` + ``F.grid_sample`` (``align_corners=False``, as the encoder's scatter).
  With ``rotate_crop`` the window on the xy plane turns with the hand: its second axis follows the
  projection onto xy of the hand's closing axis ``y_h = R(q) e_y`` (for 4-DoF
  ``y_h = (sin θ, -cos θ, 0)``, always horizontal). When that projection is shorter than
  ``1e-3`` (fingers closing vertically) the xy window stays axis-aligned. Windows on xz and yz are
  axis-aligned. Three convolutions with separate weights per plane, flattened: a 1x1 channel
  projection (applied to the planes before resampling, which is exactly equivalent because an
  affine map per cell commutes with bilinear interpolation), then two 3x3 with stride 2, each
  followed by a ReLU;
* ψ(P, x), the sum of the used planes' bilinear samples at ``x`` (section III-A);
* the grasp: ``2 x / l - 1``, and the orientation as the 9 entries of the rotation matrix
  ``R(q)`` (quadratic in ``q``, so ℓ is exactly invariant to ``q → -q``) or, for 4-DoF, ``u``;
* the outcome as ``2 S - 1``;

then fully connected layers (ReLU) to the logit.

Ensemble (eq. 11):  ``r̂ = (1/n) Σ_i r_i``, i.e. ``log r̂ = logsumexp_i(log r_i) - log n``. The
members share one frozen occupancy encoder: the planes are computed once per scene; the window
grids and ψ, which hold no parameters, once per grasp for all members.

One forward pass serves the estimator, the ensemble and :class:`BoundRatios`: the members run
as one network, their windows resampled once for all of them, their two 3x3 convolutions as
grouped convolutions (a group per plane and member) and their heads as batched matrix products;
a single estimator is an ensemble of one. Inference (:class:`BoundRatios`): a planner evaluates
``Σ_k log r̂_k`` of every round's ensemble on one scene thousands of times (MAP steps, HMC
leapfrogs); bound to the scene, the projected planes and the stacked weights of all rounds'
members are computed once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sbi_grasp.nets.convonet import (
    PLANE_AXES,
    POINT_MARGIN,
    ConvONetConfig,
    Planes,
    _to_scene_batch,
    normalize_coordinates,
    plane_columns,
    seeded_init,
)

__all__ = [
    "RatioConfig",
    "RatioEnsembleConfig",
    "GraspInputs",
    "RatioEstimator",
    "RatioEnsemble",
    "BoundRatios",
    "check_ratio_grasps",
    "check_ratio_planes",
    "check_outcomes",
]

_NORM_ATOL = 1e-3
_DEGENERATE = 1e-3


@dataclass(frozen=True)
class RatioConfig:
    """Sizes of the ratio classifier.

    Attributes:
        dof: 6 (``h = (x, q)``, ``(*, 7)``) or 4 (top-down, ``h = (x, u)``, ``(*, 5)``).
        crop_size: side (m) of the local windows; 0.1 covers the 0.08 m opening and the 0.05 m
            finger depth.
        crop_resolution: ``r``, samples per side of each window.
        conv_channels: output channels of the three convolutions (per plane).
        hidden: widths of the fully connected layers before the output logit.
        planes: planes used for Ψ and ψ; ``None`` → all three for 6-DoF, ``("xy",)`` for 4-DoF.
        rotate_crop: turn the xy window with the hand's closing axis (module docstring).
        feature_dim: channels ``c`` of the occupancy planes.
        padding: the occupancy encoder's padding.
        workspace_size: side ``l`` (m) of the workspace cube.
    """

    dof: int = 6
    crop_size: float = 0.1
    crop_resolution: int = 8
    conv_channels: tuple[int, int, int] = (4, 8, 8)
    hidden: tuple[int, ...] = (128, 128)
    planes: tuple[str, ...] | None = None
    rotate_crop: bool = True
    feature_dim: int = 32
    padding: float = 0.1
    workspace_size: float = 0.3

    def __post_init__(self) -> None:
        if self.dof not in (4, 6) or isinstance(self.dof, bool):
            raise ValueError(f"RatioConfig.dof must be 4 or 6, got {self.dof!r}")
        if self.planes is None:
            object.__setattr__(self, "planes", ("xy", "xz", "yz") if self.dof == 6 else ("xy",))
        for name in ("conv_channels", "hidden", "planes"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        if not self.planes or any(p not in PLANE_AXES for p in self.planes) or len(
                set(self.planes)) != len(self.planes):
            raise ValueError(
                f"RatioConfig.planes must be distinct names among {list(PLANE_AXES)}, "
                f"got {self.planes!r}")
        if len(self.conv_channels) != 3 or not all(_pos_int(c) for c in self.conv_channels):
            raise ValueError(
                f"RatioConfig.conv_channels must be 3 positive ints, got {self.conv_channels!r}")
        if not all(_pos_int(c) for c in self.hidden):
            raise ValueError(f"RatioConfig.hidden must be positive ints, got {self.hidden!r}")
        for name in ("crop_resolution", "feature_dim"):
            if not _pos_int(getattr(self, name)):
                raise ValueError(f"RatioConfig.{name} must be a positive int, "
                                 f"got {getattr(self, name)!r}")
        for name in ("crop_size", "workspace_size"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RatioConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.padding < 1:
            raise ValueError(f"RatioConfig.padding must be in [0, 1), got {self.padding}")
        if not isinstance(self.rotate_crop, bool):
            raise TypeError(f"RatioConfig.rotate_crop must be a bool, got {self.rotate_crop!r}")

    @classmethod
    def for_occupancy(cls, occupancy: ConvONetConfig, **kwargs) -> RatioConfig:
        """A configuration reading the planes of an occupancy network built with ``occupancy``."""
        return cls(feature_dim=occupancy.c_dim, padding=occupancy.padding,
                   workspace_size=occupancy.workspace_size, **kwargs)

    @property
    def grasp_dim(self) -> int:
        """Last dimension of ``h``: 7 for 6-DoF, 5 for 4-DoF."""
        return 7 if self.dof == 6 else 5

    def check_occupancy(self, occupancy: ConvONetConfig) -> None:
        """Raise ``ValueError`` naming the fields that disagree with an occupancy configuration."""
        pairs = {"feature_dim": occupancy.c_dim, "padding": occupancy.padding,
                 "workspace_size": occupancy.workspace_size}
        bad = [f"{k}: ratio {getattr(self, k)!r} vs occupancy {v!r}" for k, v in pairs.items()
               if getattr(self, k) != v]
        if bad:
            raise ValueError("ratio and occupancy configurations disagree: " + "; ".join(bad))


def _pos_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 1


@dataclass(frozen=True)
class RatioEnsembleConfig:
    """An ensemble of ``n_members`` estimators sharing the configuration ``member``."""

    member: RatioConfig = RatioConfig()
    n_members: int = 5

    def __post_init__(self) -> None:
        if isinstance(self.member, dict):
            object.__setattr__(self, "member", RatioConfig(**self.member))
        if not isinstance(self.member, RatioConfig):
            raise TypeError(f"RatioEnsembleConfig.member must be a RatioConfig, "
                            f"got {type(self.member).__name__}")
        if not _pos_int(self.n_members):
            raise ValueError(f"RatioEnsembleConfig.n_members must be a positive int, "
                             f"got {self.n_members!r}")


def check_ratio_grasps(h: Tensor, dof: int, workspace_size: float,
                       margin: float = POINT_MARGIN, name: str = "grasps") -> None:
    """Raise ``ValueError`` unless ``h: (*, 7)`` (6-DoF) or ``(*, 5)`` (4-DoF) is finite, its
    positions within the workspace widened by ``margin`` and its orientations unit within 1e-3.
    ``TypeError`` unless a float tensor."""
    if not isinstance(h, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(h).__name__}")
    if not h.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {h.dtype}")
    d = 7 if dof == 6 else 5
    what = "(x, q) with q a scalar-last unit quaternion" if dof == 6 else "(x, cos θ, sin θ)"
    if h.ndim < 1 or h.shape[-1] != d:
        raise ValueError(f"{dof}-DoF {name} must have shape (*, {d}) = {what}; "
                         f"got {tuple(h.shape)}")
    h = h.detach()
    finite = torch.isfinite(h)
    if not bool(finite.all()):
        raise ValueError(f"{name} contain NaN or infinite values "
                         f"({int((~finite.all(-1)).sum())} grasps)")
    if h.numel() == 0:
        return
    x = h[..., :3]
    low, high = float(x.min()), float(x.max())
    if low < -margin or high > workspace_size + margin:
        raise ValueError(
            f"{name}: positions lie outside the workspace [0, {workspace_size}]^3 by more than "
            f"{margin} m (coordinates range over [{low:.4f}, {high:.4f}])")
    norms = h[..., 3:].norm(dim=-1)
    off = (norms - 1).abs() > _NORM_ATOL
    if bool(off.any()):
        worst = float(norms[off].flatten()[0])
        kind = "quaternion" if dof == 6 else "yaw vector u"
        raise ValueError(f"{name}: {int(off.sum())} {kind}s are not unit within {_NORM_ATOL} "
                         f"(e.g. norm {worst:.6f}); normalise them")


def check_outcomes(S: Tensor | float | bool, name: str = "S") -> Tensor:
    """Outcomes as a float tensor; ``ValueError`` unless every value is 0 or 1."""
    S = torch.as_tensor(S)
    if S.dtype == torch.bool:
        return S.float()
    if S.is_complex() or not bool(((S == 0) | (S == 1)).all()):
        raise ValueError(f"{name} must hold grasp outcomes 0/1 (or booleans)")
    return S.float()


class GraspInputs(NamedTuple):
    """Parameter-free inputs of the classifier for ``L`` grasps in ``Bp`` scenes (shared by the
    members of an ensemble).

    Attributes:
        grids: the windows' sampling grids of all used planes, plane-major:
            ``(n_planes * Bp, L * r, r, 2)`` (index ``p * Bp + b``: plane ``p``, scene ``b``).
        psi: ``(Bp * L, c)``, ψ(P, x).
        grasp: ``(Bp * L, 3 + 9)`` or ``(Bp * L, 3 + 2)``, the encoded grasp.
        shape: the leading shape of the requested output.
    """

    grids: Tensor
    psi: Tensor
    grasp: Tensor
    shape: tuple[int, ...]


def _stack_planes(planes: Planes, names: Sequence[str], dtype: torch.dtype) -> Tensor:
    """The planes ``names`` of ``Bp`` scenes, plane-major on the batch dimension:
    ``(n_planes * Bp, c, R, R)``, so one ``grid_sample`` call serves every plane."""
    return torch.cat([planes.get(n).to(dtype) for n in names], 0)


def _sample_windows(stacked: Tensor, grids: Tensor, n_planes: int, r: int) -> Tensor:
    """Windows of stacked planes ``(n_planes * Bp, C, R, R)`` on ``grids`` (``GraspInputs``).

    Returns ``(Bp * L, n_planes * C, r, r)``, channels in (plane, channel) order.
    """
    w = F.grid_sample(stacked, grids, mode="bilinear", padding_mode="border", align_corners=False)
    PB, C = w.shape[:2]
    w = w.reshape(n_planes, PB // n_planes, C, -1, r, r)  # (P, Bp, C, L, r, r)
    N = w.shape[1] * w.shape[3]
    return w.permute(1, 3, 0, 2, 4, 5).reshape(N, n_planes * C, r, r)


def _quat_form() -> Tensor:
    """``(16, 9)``: ``R(q).flatten() = (q ⊗ q).flatten() @ C / |q|²`` for scalar-last ``q``.

    Each entry of the rotation matrix of a unit quaternion is a quadratic form in ``q``; written
    homogeneously (``1 = x² + y² + z² + w²``) and divided by ``|q|²``, it holds for any ``q ≠ 0``
    and is exactly invariant to ``q → -q``.
    """
    x, y, z, w = range(4)
    terms = [  # entry → [(a, b, coefficient of q_a q_b)]
        [(x, x, 1), (y, y, -1), (z, z, -1), (w, w, 1)], [(x, y, 2), (w, z, -2)],
        [(x, z, 2), (w, y, 2)],
        [(x, y, 2), (w, z, 2)], [(x, x, -1), (y, y, 1), (z, z, -1), (w, w, 1)],
        [(y, z, 2), (w, x, -2)],
        [(x, z, 2), (w, y, -2)], [(y, z, 2), (w, x, 2)],
        [(x, x, -1), (y, y, -1), (z, z, 1), (w, w, 1)],
    ]
    C = torch.zeros(4, 4, 9)
    for k, entry in enumerate(terms):
        for a, b, c in entry:
            if a == b:
                C[a, a, k] += c
            else:  # split between q_a q_b and q_b q_a
                C[a, b, k] += c / 2
                C[b, a, k] += c / 2
    return C.reshape(16, 9)


_QUAT_FORM = _quat_form()
#: ``u = (cos θ, sin θ)`` → the xy part of the 4-DoF hand's closing axis ``(sin θ, -cos θ)``.
_YAW_CLOSING = torch.tensor([[0.0, -1.0], [1.0, 0.0]])


def _window_offsets(r: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``(r * r, 2)``: the window's sample positions in its own unit square, row-major, as
    ``F.affine_grid`` places them with ``align_corners=False`` (pixel centres)."""
    t = (torch.arange(r, dtype=dtype, device=device) * 2 + 1) / r - 1
    rows, cols = torch.meshgrid(t, t, indexing="ij")
    return torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)


class _Geometry(NamedTuple):
    """Where the windows of ``L`` grasps in ``Bp`` scenes lie (see :func:`_grasp_geometry`)."""

    orient: Tensor  # (Bp, L, 9) rotation matrices flattened, or (Bp, L, 2) unit yaw vectors
    centre: Tensor  # (n_planes, Bp, L, 2): window centres in grid units [-1, 1]
    grids: Tensor  # (n_planes * Bp, L, r * r, 2): the sample points of every window


def _grasp_geometry(cfg: RatioConfig, h3: Tensor) -> _Geometry:
    """Orientation encoding and window grids of grasps ``h3: (Bp, L, G)`` (differentiable)."""
    Bp, L, _ = h3.shape
    x, o = h3[..., :3], h3[..., 3:]
    n_planes, r = len(cfg.planes), cfg.crop_resolution
    if cfg.dof == 6:
        orient = (o.unsqueeze(-1) * o.unsqueeze(-2)).flatten(-2) @ _QUAT_FORM.to(o)
        orient = orient / (o * o).sum(-1, keepdim=True)  # R(q / |q|) flattened
        closing = orient[..., [1, 4]]  # (x, y) of the hand's y axis
    else:
        orient = o / o.norm(dim=-1, keepdim=True)
        closing = orient @ _YAW_CLOSING.to(o)
    uvw = normalize_coordinates(x, cfg.workspace_size, cfg.padding)
    centre = 2.0 * uvw[..., plane_columns(cfg.planes)] - 1.0  # (Bp, L, n_planes * 2)
    centre = centre.reshape(Bp, L, n_planes, 2).permute(2, 0, 1, 3)
    half = cfg.crop_size / (cfg.workspace_size * (1.0 + cfg.padding))  # in grid units
    offsets = _window_offsets(r, x.dtype, x.device) * half  # (r * r, 2)
    shifts = [offsets @ _xy_turn(closing).transpose(-1, -2)
              if name == "xy" and cfg.rotate_crop else offsets.expand(Bp, L, *offsets.shape)
              for name in cfg.planes]
    grids = (centre.unsqueeze(-2) + torch.stack(shifts)).flatten(0, 1)
    return _Geometry(orient, centre, grids)


def _xy_turn(closing: Tensor) -> Tensor:
    """``(*, 2, 2)`` rotation whose second column is ``closing`` (the closing axis projected onto
    xy) normalised; the identity where that projection is degenerate."""
    n = closing.norm(dim=-1, keepdim=True)
    d = closing / n.clamp_min(_DEGENERATE)
    turn = torch.stack([d[..., 1], d[..., 0], -d[..., 0], d[..., 1]], -1)
    eye = torch.eye(2, dtype=d.dtype, device=d.device).reshape(4)
    return torch.where(n > _DEGENERATE, turn, eye).unflatten(-1, (2, 2))


def _psi(raw: Tensor, centre: Tensor) -> Tensor:
    """ψ: the sum over planes of ``raw: (n_planes * Bp, c, R, R)`` sampled at the window
    centres ``(n_planes, Bp, L, 2)`` → ``(Bp * L, c)``."""
    P, Bp, L, _ = centre.shape
    point = F.grid_sample(raw, centre.reshape(P * Bp, L, 1, 2), mode="bilinear",
                          padding_mode="border", align_corners=False)
    return point.reshape(P, Bp, -1, L).sum(0).transpose(1, 2).reshape(Bp * L, -1)


def _local_dim(cfg: RatioConfig) -> int:
    """Width of the flattened local features: ``n_planes * k3 * r_out²`` (two stride-2 convs)."""
    r_out = math.ceil(math.ceil(cfg.crop_resolution / 2) / 2)
    return len(cfg.planes) * cfg.conv_channels[2] * r_out * r_out


def check_ratio_planes(cfg: RatioConfig, planes: Planes) -> None:
    """``TypeError`` unless ``planes`` are :class:`Planes`; ``ValueError`` unless the planes that
    ``cfg`` uses have shape ``(B, feature_dim, R, R)``."""
    if not isinstance(planes, Planes):
        raise TypeError(f"planes must be Planes (from ConvOccupancyNet.encode), "
                        f"got {type(planes).__name__}")
    c = cfg.feature_dim
    for name in cfg.planes:
        p = planes.get(name)
        if p.ndim != 4 or p.shape[1] != c or p.shape[0] != planes.batch_size:
            raise ValueError(f"plane {name} must have shape (B, {c}, R, R); "
                             f"got {tuple(p.shape)}")


def _check_occupancy_features(cfg: RatioConfig, psi: Tensor, lead: tuple[int, ...]) -> None:
    if tuple(psi.shape) != (*lead, cfg.feature_dim):
        raise ValueError(f"occupancy_features must have shape {(*lead, cfg.feature_dim)}"
                         f"; got {tuple(psi.shape)}")


def _grasp_inputs(cfg: RatioConfig, h3: Tensor, stacked: Tensor | None, psi: Tensor | None,
                  dtype: torch.dtype) -> GraspInputs:
    """:class:`GraspInputs` of grasps arranged per scene, ``h3: (Bp, L, G)``.

    ``stacked``: the used planes as :func:`_stack_planes` stacks them, read for ψ unless
    ``psi``, a precomputed ψ of the ``Bp * L`` grasps (any shape ending in ``c``), is given.
    """
    h3 = h3.to(dtype)
    geo = _grasp_geometry(cfg, h3)
    psi = _psi(stacked, geo.centre) if psi is None else psi.to(dtype).reshape(-1, cfg.feature_dim)
    pos = 2.0 * h3[..., :3] / cfg.workspace_size - 1.0
    grasp = torch.cat([pos, geo.orient], -1).flatten(0, 1)
    r = cfg.crop_resolution
    grids = geo.grids.reshape(len(cfg.planes) * h3.shape[0], h3.shape[1] * r, r, 2)
    return GraspInputs(grids, psi, grasp, tuple(h3.shape[:2]))


# The forward pass, written once. ``n`` members with one configuration run as one network:
# their weights are stacked (:func:`_stack_convs`, :func:`_stack_head`), the first convolution
# is applied to the planes (:func:`_project_planes`), and :meth:`_Fused.member_logits`
# evaluates every member on the same grasps (:func:`_local_features`, then :func:`_head`). A
# single estimator is the case ``n = 1``; an ensemble stacks its members' weights on every call
# (differentiable in them), :class:`BoundRatios` once (as constants).


class _ConvStack(NamedTuple):
    """The two 3x3 convolutions of ``n`` members as grouped ones, a group per (plane, member):
    ``[(weight, bias)]`` per layer, channels in (plane, member, channel) order."""

    layers: list[tuple[Tensor, Tensor]]
    groups: int


class _HeadStack(NamedTuple):
    """The fully connected layers of ``n`` members for batched matrix products.

    The first layer is split: its local-feature columns differ per member,
    ``w_local: (n, local_dim, h1)``; its columns for ``[ψ, grasp, s]`` read inputs shared by all
    members, ``w_shared: (shared_in, n * h1)``, one product for all. ``bias: (n, 1, h1)``;
    ``layers``: the later layers as ``(weight (n, in, out), bias (n, 1, out))``.
    """

    w_local: Tensor
    w_shared: Tensor
    bias: Tensor
    layers: list[tuple[Tensor, Tensor]]


def _stack_convs(members: Sequence[RatioEstimator]) -> _ConvStack:
    n_planes = len(members[0].config.planes)
    layers = []
    for convs in zip(*(m.conv_layers for m in members), strict=True):
        weight = torch.cat([c.weight.chunk(n_planes, 0)[j]
                            for j in range(n_planes) for c in convs], 0)
        bias = torch.cat([c.bias.chunk(n_planes, 0)[j] for j in range(n_planes) for c in convs], 0)
        layers.append((weight, bias))
    return _ConvStack(layers, n_planes * len(members))


def _stack_head(members: Sequence[RatioEstimator]) -> _HeadStack:
    n, d = len(members), _local_dim(members[0].config)
    linears = [m.linear_layers for m in members]
    w1 = torch.stack([lin[0].weight for lin in linears])  # (n, h1, local_dim + shared_in)
    return _HeadStack(
        w1[..., :d].transpose(1, 2).contiguous(),
        w1[..., d:].reshape(n * w1.shape[1], -1).t().contiguous(),
        torch.stack([lin[0].bias for lin in linears]).unsqueeze(1),
        [(torch.stack([lin[i].weight for lin in linears]).transpose(1, 2).contiguous(),
          torch.stack([lin[i].bias for lin in linears]).unsqueeze(1))
         for i in range(1, len(linears[0]))])


def _project_planes(members: Sequence[RatioEstimator], planes: Planes,
                    dtype: torch.dtype) -> Tensor:
    """Every member's first (1x1) convolution on each used plane: ``(n_planes * Bp, n * k1, R,
    R)``, planes stacked on the batch like :func:`_stack_planes`, members on the channels."""
    names = members[0].config.planes
    n_planes = len(names)
    stacked = torch.cat([planes.get(p).to(dtype) for p in names], 1)  # (Bp, n_planes * c, R, R)
    out = []
    for m in members:
        projected = F.conv2d(stacked, m.project.weight, m.project.bias, groups=n_planes)
        out.append(torch.cat(projected.chunk(n_planes, 1), 0))
    return torch.cat(out, 1)


def _local_features(convs: _ConvStack, projected: Tensor, grids: Tensor, n_planes: int,
                    r: int) -> Tensor:
    """Local features Ψ of ``n`` members: windows of the projected planes, ReLU, then the two
    3x3 convolutions with ReLUs, flattened → ``(n, N, local_dim)``."""
    n = convs.groups // n_planes
    # One resampling for all planes and members, one grouped convolution per layer. In-place
    # ReLUs: no backward of the resampling or of conv2d needs its output.
    x = _sample_windows(projected, grids, n_planes, r).relu_()
    for weight, bias in convs.layers:
        x = F.conv2d(x, weight, bias, stride=2, padding=1, groups=convs.groups).relu_()
    N = x.shape[0]
    return x.reshape(N, n_planes, n, -1).permute(2, 0, 1, 3).reshape(n, N, -1)


def _head(head: _HeadStack, local: Tensor, shared: Tensor) -> Tensor:
    """Logits ``(n, N)`` of local features ``(n, N, local_dim)`` and the members' common inputs
    ``shared = [ψ, grasp, 2 S - 1]: (N, shared_in)``."""
    n, N = local.shape[:2]
    z = torch.baddbmm(head.bias, local, head.w_local)
    z = z + (shared @ head.w_shared).reshape(N, n, -1).transpose(0, 1)
    for weight, bias in head.layers:
        z = torch.baddbmm(bias, z.relu_(), weight)  # in place: baddbmm keeps its inputs only
    return z.squeeze(-1)


def _outcome_column(S: Tensor, dtype: torch.dtype) -> Tensor:
    """Outcomes of ``N`` grasps as the network reads them, ``2 S - 1: (N, 1)``."""
    return 2.0 * S.reshape(-1, 1).to(dtype) - 1.0


class _Fused:
    """Members with one configuration bound to the planes of ``Bp`` scenes, run as one network.

    Holds the projected planes, the raw planes (for ψ) and the stacked weights; differentiable
    in the members' parameters unless built under ``torch.no_grad()``.
    """

    def __init__(self, members: Sequence[RatioEstimator], planes: Planes) -> None:
        self.config = cfg = members[0].config
        self.dtype = members[0].dtype
        self.n = len(members)
        self.projected = _project_planes(members, planes, self.dtype)
        self.raw = _stack_planes(planes, cfg.planes, self.dtype)
        self.convs = _stack_convs(members)
        self.head = _stack_head(members)

    def member_logits(self, h3: Tensor, S3: Tensor, psi3: Tensor | None = None) -> Tensor:
        """``log r_i`` of grasps ``h3: (Bp, l, G)`` with outcomes ``S3: (Bp, l)`` →
        ``(n, Bp, l)``; ``psi3``: optional precomputed ψ ``(Bp, l, c)``."""
        cfg = self.config
        inputs = _grasp_inputs(cfg, h3, self.raw, psi3, self.dtype)
        local = _local_features(self.convs, self.projected, inputs.grids, len(cfg.planes),
                                cfg.crop_resolution)
        shared = torch.cat([inputs.psi, inputs.grasp, _outcome_column(S3, local.dtype)], -1)
        return _head(self.head, local, shared).reshape(self.n, *inputs.shape)

    def chunked(self, h3: Tensor, S3: Tensor, psi3: Tensor | None, chunk_size: int) -> Tensor:
        """:meth:`member_logits` in passes of at most ``chunk_size`` grasps → ``(n, Bp, L)``."""
        Bp, L = h3.shape[:2]
        step = max(1, chunk_size // Bp)
        out = [self.member_logits(h3[:, i:i + step], S3[:, i:i + step],
                                  None if psi3 is None else psi3[:, i:i + step])
               for i in range(0, L, step)]
        return torch.cat(out, -1)


def _arrange(cfg: RatioConfig, planes: Planes, h: Tensor, S: Tensor | float | bool,
             occupancy_features: Tensor | None, validate: bool):
    """Check (when asked) and arrange a call's inputs per scene: ``(h3 (Bp, L, G),
    S3 (Bp, L), psi3 (Bp, L, c) or None, lead)``."""
    if validate:
        S = check_outcomes(S)
        check_ratio_planes(cfg, planes)
        check_ratio_grasps(h, cfg.dof, cfg.workspace_size)
    h3, lead = _to_scene_batch(h, planes.batch_size, "grasps")
    Bp, L = h3.shape[:2]
    S3 = torch.broadcast_to(torch.as_tensor(S).to(h.device), lead).reshape(Bp, L)
    psi3 = None
    if occupancy_features is not None:
        _check_occupancy_features(cfg, occupancy_features, lead)
        psi3 = occupancy_features.reshape(Bp, L, -1)
    return h3, S3, psi3, lead


class RatioEstimator(nn.Module):
    """Log-ratio ``log r(S | h, o, P)`` as the classifier's logit (eq. 9).

    The first of the three convolutions is 1x1 (a per-plane channel projection). Being affine
    per cell, it commutes exactly with bilinear resampling (whose weights sum to one), so it is
    applied to the planes once per scene and the windows are cut from the projected planes; the
    ReLU follows the resampling. Then two 3x3 convolutions with stride 2.

    The layers live in ``project``, ``local`` and ``head_mlp`` (in forward order, ReLUs
    included), which fixes the parameter names of checkpoints; the pass itself is the module's
    one forward over stacked members, with this estimator as the only member.

    Args:
        config: sizes; defaults when ``None``.
        seed: initialises the parameters under :func:`~sbi_grasp.nets.convonet.seeded_init`
            when given.
    """

    def __init__(self, config: RatioConfig | None = None, seed: int | None = None):
        super().__init__()
        self.config = RatioConfig() if config is None else config
        if not isinstance(self.config, RatioConfig):
            raise TypeError(f"config must be a RatioConfig, got {type(config).__name__}")
        cfg = self.config
        n, c = len(cfg.planes), cfg.feature_dim
        k1, k2, k3 = cfg.conv_channels
        with seeded_init(seed):
            self.project = nn.Conv2d(n * c, n * k1, 1, groups=n)
            self.local = nn.Sequential(
                nn.ReLU(),
                nn.Conv2d(n * k1, n * k2, 3, stride=2, padding=1, groups=n), nn.ReLU(),
                nn.Conv2d(n * k2, n * k3, 3, stride=2, padding=1, groups=n), nn.ReLU(),
                nn.Flatten(),
            )
            width = _local_dim(cfg) + c + 3 + (9 if cfg.dof == 6 else 2) + 1
            layers: list[nn.Module] = []
            for w in cfg.hidden:
                layers += [nn.Linear(width, w), nn.ReLU()]
                width = w
            layers.append(nn.Linear(width, 1))
            self.head_mlp = nn.Sequential(*layers)

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' dtype (inputs are cast to it)."""
        return self.head_mlp[-1].weight.dtype

    @property
    def conv_layers(self) -> list[nn.Conv2d]:
        """The two 3x3 convolutions, in order."""
        return [m for m in self.local if isinstance(m, nn.Conv2d)]

    @property
    def linear_layers(self) -> list[nn.Linear]:
        """The fully connected layers, in order (the last one gives the logit)."""
        return [m for m in self.head_mlp if isinstance(m, nn.Linear)]

    def prepare(self, planes: Planes, h: Tensor, occupancy_features: Tensor | None = None, *,
                validate: bool = True) -> GraspInputs:
        """Window grids, ψ and grasp encoding of ``h`` (no parameters involved).

        Args:
            planes: planes of ``B`` scenes (or 1).
            h: ``(G,)``, ``(M, G)`` (planes of batch 1) or ``(B, *, G)`` with ``G`` = 7 or 5.
            occupancy_features: optional precomputed ψ(P, x) of shape ``(*h.shape[:-1], c)``,
                the sum over ``config.planes`` of the planes' samples at ``x``.
            validate: check the planes and grasps (``ValueError`` naming the problem).
        """
        cfg = self.config
        if validate:
            check_ratio_planes(cfg, planes)
            check_ratio_grasps(h, cfg.dof, cfg.workspace_size)
        h3, lead = _to_scene_batch(h, planes.batch_size, "grasps")
        if occupancy_features is not None:
            _check_occupancy_features(cfg, occupancy_features, lead)
        stacked = (_stack_planes(planes, cfg.planes, self.dtype) if occupancy_features is None
                   else None)
        return _grasp_inputs(cfg, h3, stacked, occupancy_features, self.dtype)._replace(
            shape=lead)

    def windows(self, planes: Planes, inputs: GraspInputs) -> Tensor:
        """Projected windows of all used planes (before their ReLU) →
        ``(Bp * L, n_planes * k1, r, r)``."""
        cfg = self.config
        return _sample_windows(_project_planes([self], planes, self.dtype), inputs.grids,
                               len(cfg.planes), cfg.crop_resolution)

    def features(self, planes: Planes, h: Tensor, occupancy_features: Tensor | None = None, *,
                 validate: bool = True) -> tuple[Tensor, tuple[int, ...]]:
        """Outcome-free features of ``h`` and the output's leading shape (see :meth:`head`):
        ``(Bp * L, F)``, the local features Ψ, then ψ and the encoded grasp."""
        inputs = self.prepare(planes, h, occupancy_features, validate=validate)
        cfg = self.config
        local = _local_features(_stack_convs([self]), _project_planes([self], planes, self.dtype),
                                inputs.grids, len(cfg.planes), cfg.crop_resolution)
        return torch.cat([local[0], inputs.psi, inputs.grasp], -1), inputs.shape

    def head(self, features: Tensor, S: Tensor) -> Tensor:
        """Logit from ``features: (L, F)`` (:meth:`features`) and outcomes ``S`` in {0, 1}
        broadcastable to ``(L,)`` → ``(L,)``."""
        s = _outcome_column(S, features.dtype).expand(features.shape[0], 1)
        d = _local_dim(self.config)
        shared = torch.cat([features[:, d:], s], -1)
        return _head(_stack_head([self]), features[:, :d].unsqueeze(0), shared)[0]

    def forward(self, planes: Planes, h: Tensor, S: Tensor | float | bool = 1,
                occupancy_features: Tensor | None = None, *, validate: bool = True) -> Tensor:
        """``log r(S | h, o, P)``, the logit of ``d_φ(S, h, o, P)``.

        Args:
            planes: from ``ConvOccupancyNet.encode``, batch ``B`` (or 1).
            h: ``(G,)``, ``(M, G)`` (planes of batch 1) or ``(B, *, G)``; ``G`` = 7 or 5.
            S: outcomes in {0, 1}, broadcastable to ``h.shape[:-1]``.
            occupancy_features: optional precomputed ψ(P, x), ``(*h.shape[:-1], c)``.
            validate: check inputs (``ValueError`` naming the problem).

        Returns:
            ``(*h.shape[:-1])`` log-ratios.
        """
        h3, S3, psi3, lead = _arrange(self.config, planes, h, S, occupancy_features, validate)
        return _Fused([self], planes).member_logits(h3, S3, psi3).reshape(lead)


class RatioEnsemble(nn.Module):
    """Ensemble ``log r̂ = logsumexp_i(log r_i) - log n`` (eq. 11) of estimators with one config.

    Evaluation shares the parameter-free work across members (window grids, ψ, the resampling
    of the members' projected planes) and runs the members as one network (grouped
    convolutions, batched heads). Grasps are processed in chunks of at most ``chunk_size`` per
    pass, which keeps the windows in cache.

    Args:
        members: the trained estimators (same :class:`RatioConfig`).
        chunk_size: grasps per internal pass.
    """

    def __init__(self, members: Sequence[RatioEstimator], chunk_size: int = 512):
        super().__init__()
        members = list(members)
        if not members:
            raise ValueError("RatioEnsemble needs at least one member")
        if not all(isinstance(m, RatioEstimator) for m in members):
            raise TypeError("RatioEnsemble members must be RatioEstimator instances")
        if not _pos_int(chunk_size):
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        first = members[0].config
        for i, m in enumerate(members[1:], 1):
            if m.config != first:
                diff = [f.name for f in fields(first)
                        if getattr(first, f.name) != getattr(m.config, f.name)]
                raise ValueError(f"RatioEnsemble member {i} has a different configuration "
                                 f"(fields {diff})")
        self.members = nn.ModuleList(members)
        self.chunk_size = chunk_size

    @classmethod
    def from_config(cls, config: RatioEnsembleConfig, seed: int | None = None) -> RatioEnsemble:
        """Fresh members; member ``i`` is initialised from ``seed + i`` when ``seed`` is given."""
        return cls([RatioEstimator(config.member, None if seed is None else seed + i)
                    for i in range(config.n_members)])

    @property
    def config(self) -> RatioEnsembleConfig:
        return RatioEnsembleConfig(self.members[0].config, len(self.members))

    def member_log_ratios(self, planes: Planes, h: Tensor, S: Tensor | float | bool = 1,
                          occupancy_features: Tensor | None = None, *,
                          validate: bool = True) -> Tensor:
        """Every member's ``log r_i``: ``(n, *h.shape[:-1])``; same arguments as ``forward``."""
        cfg = self.members[0].config
        h3, S3, psi3, lead = _arrange(cfg, planes, h, S, occupancy_features, validate)
        out = _Fused(list(self.members), planes).chunked(h3, S3, psi3, self.chunk_size)
        return out.reshape(len(self.members), *lead)

    def forward(self, planes: Planes, h: Tensor, S: Tensor | float | bool = 1,
                occupancy_features: Tensor | None = None, *, validate: bool = True) -> Tensor:
        """``log r̂(S | h, o, P)``: ``(*h.shape[:-1])``; arguments as ``RatioEstimator.forward``."""
        logs = self.member_log_ratios(planes, h, S, occupancy_features, validate=validate)
        return torch.logsumexp(logs, 0) - math.log(len(self.members))


class BoundRatios:
    """``Σ_k log r̂_k(S | h, o, P)`` of frozen ensembles (one per round) bound to one scene.

    Numerically the sum of ``ensemble(planes, h, S)`` over ``ensembles`` (up to float rounding),
    differentiable in ``h``; the ensembles' weights and the planes are treated as constants
    (inference only: train with :class:`RatioEnsemble`). The members of all rounds run as one
    network, and everything that depends on the scene and the weights alone (projected planes,
    stacked weights) is computed here, once.

    Args:
        ensembles: :class:`RatioEnsemble` s whose members share one :class:`RatioConfig`.
        planes: the encoded scene(s) (``Planes`` of batch ``B``).
        chunk_size: grasps per internal pass; smaller than :class:`RatioEnsemble`'s default
            because the windows of all rounds' members go through each pass (``BENCHMARKS.md``).
    """

    def __init__(self, ensembles: Sequence[RatioEnsemble], planes: Planes,
                 chunk_size: int = 64) -> None:
        ensembles = list(ensembles)
        if not ensembles or not all(isinstance(e, RatioEnsemble) for e in ensembles):
            raise TypeError("BoundRatios needs one or more RatioEnsemble instances")
        if not _pos_int(chunk_size):
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        members = [m for e in ensembles for m in e.members]
        for k, e in enumerate(ensembles[1:], 1):
            if e.members[0].config != members[0].config:
                raise ValueError(f"ensemble {k} has a different member configuration from "
                                 "ensemble 0; bind them separately")
        self.config = cfg = members[0].config
        check_ratio_planes(cfg, planes)
        self.planes = planes
        self.chunk_size = chunk_size
        self.sizes = [len(e.members) for e in ensembles]
        with torch.no_grad():
            self._fused = _Fused(members, planes)

    def member_log_ratios(self, h: Tensor, S: Tensor | float | bool = 1, *,
                          validate: bool = True) -> Tensor:
        """Every member's ``log r_i`` of every ensemble, concatenated: ``(n_total, *lead)``."""
        h3, S3, _, lead = _arrange(self.config, self.planes, h, S, None, validate)
        out = self._fused.chunked(h3, S3, None, self.chunk_size)
        return out.reshape(self._fused.n, *lead)

    def __call__(self, h: Tensor, S: Tensor | float | bool = 1, *,
                 validate: bool = True) -> Tensor:
        """``Σ_k log r̂_k(S | h, o, P)``: ``(*h.shape[:-1])``."""
        logs = self.member_log_ratios(h, S, validate=validate)
        total = 0
        for part, size in zip(logs.split(self.sizes, 0), self.sizes, strict=True):
            total = total + torch.logsumexp(part, 0) - math.log(size)
        return total
