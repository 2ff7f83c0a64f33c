r"""Tri-plane convolutional occupancy network: the occupancy likelihood p(o | x, P).

Paper section III-A (eq. 4) and Fig. 3; architecture of Peng et al., *Convolutional Occupancy
Networks* (ECCV 2020), sized as in GIGA for table-top scenes.

Coordinates. A point ``x`` of the workspace cube ``[0, l]^3`` (F_S) is normalised to
``p = x / l - 1/2`` in ``[-1/2, 1/2]^3`` and then to plane coordinates

    u = p / (1 + pad) + 1/2  ∈ [pad / (2 (1 + pad)), 1 - pad / (2 (1 + pad))]^3,

so the padded cube ``[-pad/2, l (1 + pad/2)]^3`` maps onto ``[0, 1]^3``. A plane ``ab`` (one of
``xy, xz, yz``) is an image of ``R x R`` cells; the point falls into cell
``(floor(R u_b), floor(R u_a))`` (row, column); sampling uses ``grid_sample`` with
``align_corners=False`` and grid coordinate ``2 u - 1``, under which the centre of cell ``i`` is
exactly ``u = (i + 1/2) / R``: the scatter and the bilinear sampling agree on where a cell lives.
Points beyond the padded cube are clamped onto its border cells (``padding_mode="border"``).

Encoder. A PointNet with local pooling: ``f_0 = W p`` then five ResNet-FC blocks; before every
block after the first, the point features are max-pooled over each plane cell, gathered back to
the points, summed over the three planes and concatenated to the point features. The final point
features ``c_i = W_c f_i`` are scatter-averaged onto the cells of each plane, and one shared 2-D
U-Net refines the three planes: ``c_xy(P), c_xz(P), c_yz(P)`` of shape ``(B, c, R, R)``.

Features and decoder. ``ψ(P, x) = c_xy(P)(x) + c_xz(P)(x) + c_yz(P)(x)`` (bilinear samples),
and the logit of ``p(o = 1 | x, P)`` is a ResNet-FC decoder on ``p`` whose every block adds a
linear projection of ``ψ``:  ``n_0 = W_p p``,  ``n_{k+1} = block_k(n_k + W_k ψ)``,
``logit = w · relu(n_K)``. Eq. 4's position prior is then
``log p(x | o = 1, P) = log σ(logit(x)) + log U(x) + const``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "PLANE_AXES",
    "POINT_MARGIN",
    "ConvONetConfig",
    "Planes",
    "ResnetBlockFC",
    "UNet2d",
    "LocalPoolPointNet",
    "OccupancyDecoder",
    "ConvOccupancyNet",
    "normalize_coordinates",
    "plane_coordinates",
    "sample_plane_features",
    "plane_columns",
    "BoundOccupancy",
    "check_points",
    "check_queries",
    "seeded_init",
]

#: Which coordinates (of x, y, z) span each feature plane, as (column axis, row axis).
PLANE_AXES: dict[str, tuple[int, int]] = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
#: How far (m) points and queries may lie outside the workspace cube before they are refused.
POINT_MARGIN = 0.05


@dataclass(frozen=True)
class ConvONetConfig:
    """Sizes of the convolutional occupancy network (defaults close to GIGA's).

    Attributes:
        c_dim: feature dimension ``c`` of the planes and of ψ.
        hidden_dim: width of the PointNet and decoder ResNet-FC blocks.
        plane_resolution: ``R``, cells per side of each plane.
        unet_depth: number of U-Net levels (``R`` must be divisible by ``2**(depth-1)``).
        unet_start_filters: channels of the first U-Net level (doubling per level).
        encoder_blocks: ResNet-FC blocks of the PointNet.
        decoder_blocks: ResNet-FC blocks of the decoder.
        padding: relative padding of the normalised cube (see the module docstring).
        workspace_size: side ``l`` (m) of the workspace cube in F_S.
    """

    c_dim: int = 32
    hidden_dim: int = 32
    plane_resolution: int = 40
    unet_depth: int = 3
    unet_start_filters: int = 32
    encoder_blocks: int = 5
    decoder_blocks: int = 5
    padding: float = 0.1
    workspace_size: float = 0.3

    @classmethod
    def tiny(cls, **overrides) -> ConvONetConfig:
        """A network small enough to train in seconds that still has every kind of layer
        (two U-Net levels, two ResNet-FC blocks each side): for tests and quick experiments.
        ``overrides`` replace single fields."""
        sizes = dict(c_dim=8, hidden_dim=16, plane_resolution=16, unet_depth=2,
                     unet_start_filters=8, encoder_blocks=2, decoder_blocks=2)
        return cls(**{**sizes, **overrides})

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise TypeError(f"ConvONetConfig.{f.name} must be an int, got {value!r}")
                if value < 1:
                    raise ValueError(f"ConvONetConfig.{f.name} must be >= 1, got {value}")
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"ConvONetConfig.{f.name} must be a number, got {value!r}")
        if self.encoder_blocks < 1 or self.decoder_blocks < 1:
            raise ValueError("ConvONetConfig needs at least one encoder and one decoder block")
        step = 2 ** (self.unet_depth - 1)
        if self.plane_resolution % step:
            raise ValueError(
                f"ConvONetConfig.plane_resolution {self.plane_resolution} must be divisible by "
                f"2**(unet_depth-1) = {step}")
        if not 0 <= self.padding < 1:
            raise ValueError(f"ConvONetConfig.padding must be in [0, 1), got {self.padding}")
        if not self.workspace_size > 0:
            raise ValueError(
                f"ConvONetConfig.workspace_size must be positive, got {self.workspace_size}")


class Planes(NamedTuple):
    """The three feature planes of a batch of scenes, each ``(B, c, R, R)``."""

    xy: Tensor
    xz: Tensor
    yz: Tensor

    @property
    def batch_size(self) -> int:
        return self.xy.shape[0]

    @property
    def channels(self) -> int:
        return self.xy.shape[1]

    def select(self, index: Tensor | slice | int) -> Planes:
        """Planes of a subset of scenes (``index`` into the batch dimension)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return Planes(*(p[index] for p in self))

    def detach(self) -> Planes:
        return Planes(*(p.detach() for p in self))

    def to(self, *args, **kwargs) -> Planes:
        return Planes(*(p.to(*args, **kwargs) for p in self))

    def get(self, name: str) -> Tensor:
        """The plane called ``name`` (``"xy"``, ``"xz"`` or ``"yz"``)."""
        if name not in PLANE_AXES:
            raise ValueError(f"unknown plane {name!r}; expected one of {list(PLANE_AXES)}")
        return getattr(self, name)


def check_points(points: Tensor, workspace_size: float, margin: float = POINT_MARGIN,
                 name: str = "points") -> None:
    """Raise ``ValueError`` unless ``points: (N, 3)`` or ``(B, N, 3)`` are finite and inside the
    workspace cube ``[0, l]^3`` widened by ``margin``; ``TypeError`` unless a float tensor."""
    if not isinstance(points, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {points.dtype}")
    if points.ndim not in (2, 3) or points.shape[-1] != 3 or points.shape[-2] < 1:
        raise ValueError(f"{name} must have shape (N, 3) or (B, N, 3); got {tuple(points.shape)}")
    _check_finite_inside(points, workspace_size, margin, name)


def check_queries(x: Tensor, workspace_size: float, margin: float = POINT_MARGIN,
                  name: str = "query points") -> None:
    """Raise ``ValueError`` unless query points ``x: (*, 3)`` are finite and inside the widened
    workspace; ``TypeError`` unless a float tensor."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (*, 3); got {tuple(x.shape)}")
    _check_finite_inside(x, workspace_size, margin, name)


def _check_finite_inside(x: Tensor, size: float, margin: float, name: str) -> None:
    x = x.detach()
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        n_bad = int((~finite.all(-1)).sum())
        raise ValueError(f"{name} contain NaN or infinite values ({n_bad} rows)")
    if x.numel() == 0:
        return
    low, high = float(x.min()), float(x.max())
    if low < -margin or high > size + margin:
        raise ValueError(
            f"{name} lie outside the workspace [0, {size}]^3 by more than {margin} m "
            f"(coordinates range over [{low:.4f}, {high:.4f}])")


def normalize_coordinates(x: Tensor, workspace_size: float, padding: float) -> Tensor:
    """Workspace coordinates ``x: (*, 3)`` → plane coordinates ``u: (*, 3)``, ``[0, 1]`` on the
    padded cube (not clamped)."""
    return (x / workspace_size - 0.5) / (1.0 + padding) + 0.5


def plane_coordinates(u: Tensor, plane: str) -> Tensor:
    """The two plane coordinates (column, row) of ``u: (*, 3)`` on ``plane`` → ``(*, 2)``."""
    a, b = PLANE_AXES[plane]
    return u[..., [a, b]]


def plane_columns(planes: Sequence[str]) -> list[int]:
    """The columns of ``u: (*, 3)`` that :func:`plane_coordinates` reads for each of ``planes``,
    concatenated: ``u[..., plane_columns(names)]`` holds every plane's coordinates at once."""
    return [axis for name in planes for axis in PLANE_AXES[name]]


def _cell_index(u: Tensor, plane: str, resolution: int) -> Tensor:
    """Flat cell index ``row * R + column`` of ``u: (B, N, 3)`` on ``plane`` → ``(B, N)``."""
    uv = plane_coordinates(u, plane)
    ij = (uv * resolution).floor().clamp(0, resolution - 1).long()
    return ij[..., 0] + resolution * ij[..., 1]


def _sample_plane(plane: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of ``plane: (B, c, R, R)`` at ``uv: (B, L, 2)`` in [0, 1].

    Returns ``(B, L, c)``.
    """
    grid = (2.0 * uv - 1.0).unsqueeze(2)  # (B, L, 1, 2)
    out = F.grid_sample(plane, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.squeeze(-1).transpose(1, 2)


def _to_scene_batch(x: Tensor, n_scenes: int, name: str) -> tuple[Tensor, tuple[int, ...]]:
    """Arrange per-scene inputs ``x: (D,), (M, D)`` or ``(B, *, D)`` as ``(n_scenes, L, D)``.

    ``(D,)`` and ``(M, D)`` belong to a single scene (``n_scenes`` must be 1). ``(B, *, D)`` pairs
    row ``b`` with scene ``b`` when ``B == n_scenes``; with one scene it is broadcast to all rows.
    Returns the arranged tensor and the leading shape ``x.shape[:-1]`` of the result.
    """
    lead = tuple(x.shape[:-1])
    if x.ndim <= 2:
        if n_scenes != 1:
            raise ValueError(
                f"{name} of shape {tuple(x.shape)} describe one scene but the planes hold "
                f"{n_scenes}; pass ({n_scenes}, M, {x.shape[-1]}) for a batch of scenes")
        return x.reshape(1, -1, x.shape[-1]), lead
    if x.shape[0] == n_scenes:
        return x.reshape(n_scenes, -1, x.shape[-1]), lead
    if n_scenes == 1:
        return x.reshape(1, -1, x.shape[-1]), lead
    raise ValueError(
        f"{name} of shape {tuple(x.shape)} have batch {x.shape[0]} but the planes hold "
        f"{n_scenes} scenes (need equal batches, or planes of batch 1)")


def sample_plane_features(planes: Planes, x: Tensor, *, workspace_size: float, padding: float,
                          which: tuple[str, ...] = ("xy", "xz", "yz")) -> Tensor:
    """ψ(P, x): the sum over the planes ``which`` of their bilinear samples at ``x``.

    Args:
        planes: planes of batch ``B`` (or 1).
        x: ``(M, 3)`` (planes of batch 1) or ``(B, *, 3)``, in F_S.
        workspace_size: side ``l`` of the workspace cube.
        padding: the encoder's padding.
        which: names of the planes to sum.

    Returns:
        ``(*x.shape[:-1], c)``.
    """
    x3, lead = _to_scene_batch(x, planes.batch_size, "query points")
    u = normalize_coordinates(x3, workspace_size, padding)
    out = 0
    for name in which:
        out = out + _sample_plane(planes.get(name), plane_coordinates(u, name))
    return out.reshape(*lead, planes.channels)


@contextmanager
def seeded_init(seed: int | None) -> Iterator[None]:
    """Parameters created inside are drawn from ``torch.manual_seed(seed)`` within
    ``torch.random.fork_rng``, so the caller's global RNG state is left untouched; with
    ``seed=None`` they are drawn from the global RNG as usual."""
    with torch.random.fork_rng(devices=[], enabled=seed is not None):
        if seed is not None:
            torch.manual_seed(seed)
        yield


class ResnetBlockFC(nn.Module):
    """Fully connected residual block ``x → s(x) + W_1 relu(W_0 relu(x))`` on ``(*, size_in)``."""

    def __init__(self, size_in: int, size_out: int | None = None, size_h: int | None = None):
        super().__init__()
        size_out = size_in if size_out is None else size_out
        size_h = min(size_in, size_out) if size_h is None else size_h
        self.fc_0 = nn.Linear(size_in, size_h)
        self.fc_1 = nn.Linear(size_h, size_out)
        nn.init.zeros_(self.fc_1.weight)
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
        return (x if self.shortcut is None else self.shortcut(x)) + dx


def _double_conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU())


class UNet2d(nn.Module):
    """2-D U-Net (concatenating skips, max-pool down, transposed-conv up) on ``(B, C, R, R)``."""

    def __init__(self, channels: int, depth: int, start_filters: int):
        super().__init__()
        self.down = nn.ModuleList()
        widths = [start_filters * 2**i for i in range(depth)]
        c_in = channels
        for w in widths:
            self.down.append(_double_conv(c_in, w))
            c_in = w
        self.up_sample = nn.ModuleList()
        self.up = nn.ModuleList()
        for w in reversed(widths[:-1]):
            self.up_sample.append(nn.ConvTranspose2d(c_in, w, 2, stride=2))
            self.up.append(_double_conv(2 * w, w))
            c_in = w
        self.out = nn.Conv2d(c_in, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < len(self.down) - 1:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for up, block, skip in zip(self.up_sample, self.up, reversed(skips), strict=True):
            x = block(torch.cat([up(x), skip], 1))
        return self.out(x)


class LocalPoolPointNet(nn.Module):
    """Point encoder with plane-local max pooling, then tri-plane scatter-mean and the U-Net."""

    def __init__(self, config: ConvONetConfig):
        super().__init__()
        h = config.hidden_dim
        self.config = config
        self.fc_pos = nn.Linear(3, 2 * h)
        self.blocks = nn.ModuleList(
            [ResnetBlockFC(2 * h, h) for _ in range(config.encoder_blocks)])
        self.fc_c = nn.Linear(h, config.c_dim)
        self.unet = UNet2d(config.c_dim, config.unet_depth, config.unet_start_filters)

    def _pool_local(self, index: dict[str, Tensor], feat: Tensor) -> Tensor:
        """Max over each plane cell, gathered back and summed over planes: ``(B, N, C)``."""
        cells = self.config.plane_resolution**2
        src = feat.transpose(1, 2)  # (B, C, N)
        out = 0
        for idx in index.values():
            idx_c = idx.unsqueeze(1).expand_as(src)
            pooled = src.new_zeros(src.shape[0], src.shape[1], cells).scatter_reduce(
                2, idx_c, src, reduce="amax", include_self=False)
            out = out + pooled.gather(2, idx_c)
        return out.transpose(1, 2)

    def forward(self, points: Tensor) -> Planes:
        cfg = self.config
        u = normalize_coordinates(points, cfg.workspace_size, cfg.padding)
        index = {name: _cell_index(u, name, cfg.plane_resolution) for name in PLANE_AXES}
        net = self.blocks[0](self.fc_pos(u - 0.5))
        for block in self.blocks[1:]:
            net = block(torch.cat([net, self._pool_local(index, net)], -1))
        c = self.fc_c(net).transpose(1, 2)  # (B, c, N)
        B, R = c.shape[0], cfg.plane_resolution
        planes = []
        for name in PLANE_AXES:
            idx = index[name].unsqueeze(1).expand_as(c)
            plane = c.new_zeros(B, c.shape[1], R * R).scatter_reduce(
                2, idx, c, reduce="mean", include_self=False)
            planes.append(plane.reshape(B, -1, R, R))
        refined = self.unet(torch.cat(planes, 0))  # one U-Net pass over all three planes
        return Planes(*refined.split(B, 0))


class OccupancyDecoder(nn.Module):
    """ResNet-FC decoder conditioned on ψ: ``(p: (*, 3), ψ: (*, c)) → logit (*,)``."""

    def __init__(self, config: ConvONetConfig):
        super().__init__()
        h = config.hidden_dim
        self.fc_p = nn.Linear(3, h)
        self.fc_c = nn.ModuleList([nn.Linear(config.c_dim, h)
                                   for _ in range(config.decoder_blocks)])
        self.blocks = nn.ModuleList([ResnetBlockFC(h) for _ in range(config.decoder_blocks)])
        self.fc_out = nn.Linear(h, 1)

    def forward(self, p: Tensor, psi: Tensor) -> Tensor:
        net = self.fc_p(p)
        for fc_c, block in zip(self.fc_c, self.blocks, strict=True):
            net = block(net + fc_c(psi))
        return self.fc_out(F.relu(net)).squeeze(-1)


class ConvOccupancyNet(nn.Module):
    """Convolutional occupancy network ``p(o = 1 | x, P) = σ(logit(x, P))``.

    Encode a scene once with :meth:`encode` and query the cached planes with :meth:`logits`,
    :meth:`log_prob_occupied` or :meth:`features`. All inputs are in F_S metres; float64 inputs
    are cast to the parameters' dtype.

    Args:
        config: network sizes; the defaults when ``None``.
        seed: initialises the parameters under :func:`seeded_init` when given.
    """

    def __init__(self, config: ConvONetConfig | None = None, seed: int | None = None):
        super().__init__()
        self.config = ConvONetConfig() if config is None else config
        if not isinstance(self.config, ConvONetConfig):
            raise TypeError(f"config must be a ConvONetConfig, got {type(config).__name__}")
        with seeded_init(seed):
            self.encoder = LocalPoolPointNet(self.config)
            self.decoder = OccupancyDecoder(self.config)

    @property
    def _dtype(self) -> torch.dtype:
        return self.decoder.fc_out.weight.dtype

    def encode(self, points: Tensor, *, validate: bool = True) -> Planes:
        """Feature planes of point clouds.

        Args:
            points: ``(B, N, 3)`` or ``(N, 3)`` (one scene) in F_S.
            validate: check shape, finiteness and range (``ValueError`` naming the problem).

        Returns:
            :class:`Planes`, each ``(B, c, R, R)`` (``B = 1`` for a single cloud).
        """
        if validate:
            check_points(points, self.config.workspace_size)
        if points.ndim == 2:
            points = points.unsqueeze(0)
        return self.encoder(points.to(self._dtype))

    def _check_planes(self, planes: Planes) -> None:
        if not isinstance(planes, Planes):
            raise TypeError(f"planes must be Planes (from encode), got {type(planes).__name__}")
        R, c = self.config.plane_resolution, self.config.c_dim
        for name, p in zip(PLANE_AXES, planes, strict=True):
            if p.ndim != 4 or tuple(p.shape[1:]) != (c, R, R):
                raise ValueError(
                    f"plane {name} must have shape (B, {c}, {R}, {R}); got {tuple(p.shape)}")

    def features(self, planes: Planes, x: Tensor, *, validate: bool = True) -> Tensor:
        """ψ(P, x), the sum of the three planes' bilinear samples.

        Args:
            planes: from :meth:`encode`, batch ``B`` or 1.
            x: ``(M, 3)`` with planes of batch 1, or ``(B, *, 3)``.
            validate: check the queries.

        Returns:
            ``(*x.shape[:-1], c)``.
        """
        if validate:
            self._check_planes(planes)
            check_queries(x, self.config.workspace_size)
        return sample_plane_features(planes, x.to(self._dtype),
                                     workspace_size=self.config.workspace_size,
                                     padding=self.config.padding)

    def logits(self, planes: Planes, x: Tensor, *, validate: bool = True) -> Tensor:
        """Occupancy logits at ``x`` (same batching as :meth:`features`) → ``x.shape[:-1]``."""
        psi = self.features(planes, x, validate=validate)
        p = x.to(self._dtype) / self.config.workspace_size - 0.5
        return self.decoder(p, psi)

    def log_prob_occupied(self, planes: Planes, x: Tensor, *, validate: bool = True) -> Tensor:
        """``log p(o = 1 | x, P) = log σ(logit)``, the learned factor of eq. 4.

        Returns ``x.shape[:-1]``.
        """
        return F.logsigmoid(self.logits(planes, x, validate=validate))

    def forward(self, points: Tensor, x: Tensor, *, validate: bool = True) -> Tensor:
        """Occupancy logits of queries ``x: (B, *, 3)`` in clouds ``points: (B, N, 3)``."""
        return self.logits(self.encode(points, validate=validate), x, validate=validate)


class BoundOccupancy:
    """Occupancy logits on one encoded scene, the network's weights arranged once.

    Numerically :meth:`ConvOccupancyNet.logits` (up to float rounding) and differentiable in
    ``x``; the network and the planes are constants. The three planes are sampled in one call,
    the decoder's per-block projections of ψ are one matrix product, and the layers are plain
    ``addmm`` calls: about a third of the operations, which is what counts when a planner
    queries 20 points per step.

    Args:
        net: the occupancy network (frozen).
        planes: the encoded scene (batch 1).
    """

    def __init__(self, net: ConvOccupancyNet, planes: Planes) -> None:
        if planes.batch_size != 1:
            raise ValueError(f"BoundOccupancy binds one scene, got planes of batch "
                             f"{planes.batch_size}")
        net._check_planes(planes)
        cfg = net.config
        self.workspace_size, self.padding = cfg.workspace_size, cfg.padding
        dtype = net._dtype
        dec = net.decoder
        with torch.no_grad():
            self._planes = torch.cat([planes.get(n).to(dtype) for n in PLANE_AXES], 0)
            self._columns = plane_columns(PLANE_AXES)
            self._fc_p = (dec.fc_p.bias.clone(), dec.fc_p.weight.t().contiguous())
            self._fc_c = (torch.cat([fc.bias for fc in dec.fc_c]),
                          torch.cat([fc.weight for fc in dec.fc_c]).t().contiguous())
            self._blocks = [(block.fc_0.bias.clone(), block.fc_0.weight.t().contiguous(),
                             block.fc_1.bias.clone(), block.fc_1.weight.t().contiguous(),
                             None if block.shortcut is None
                             else block.shortcut.weight.t().contiguous())
                            for block in dec.blocks]
            self._fc_out = (dec.fc_out.bias.clone(), dec.fc_out.weight.t().contiguous())
        self._dtype = dtype

    def __call__(self, x: Tensor) -> Tensor:
        """Logits at ``x: (N, 3)`` (F_S metres, unchecked) → ``(N,)``."""
        x = x.to(self._dtype)
        N = x.shape[0]
        u = normalize_coordinates(x, self.workspace_size, self.padding)
        # A contiguous grid: grid_sample is much slower on the transposed view (BENCHMARKS.md).
        grid = (2.0 * u[:, self._columns] - 1.0).reshape(N, 3, 1, 2).transpose(0, 1).contiguous()
        psi = F.grid_sample(self._planes, grid, mode="bilinear", padding_mode="border",
                            align_corners=False).sum(0).reshape(-1, N).t().contiguous()
        net = torch.addmm(self._fc_p[0], x / self.workspace_size - 0.5, self._fc_p[1])
        cond = torch.addmm(self._fc_c[0], psi, self._fc_c[1]).chunk(len(self._blocks), -1)
        for (b0, w0, b1, w1, shortcut), c in zip(self._blocks, cond, strict=True):
            net = net + c
            dx = torch.addmm(b1, torch.addmm(b0, net.relu(), w0).relu_(), w1)
            net = (net if shortcut is None else net @ shortcut) + dx
        return torch.addmm(self._fc_out[0], net.relu(), self._fc_out[1]).squeeze(-1)
