r"""Training the convolutional occupancy network p(o | x, P) (paper section III-A, eq. 4).

The network is fitted by binary cross-entropy on logits,

    L = - (1 / K) Σ_k [ o_k log σ(ℓ(x_k, P)) + (1 - o_k) log σ(-ℓ(x_k, P)) ],

over query points ``x_k`` with occupancy labels ``o_k`` in simulated scenes. The held-out scenes
(a split by scene, never by query) give the validation loss, used for early stopping, and the
intersection over union of the predicted occupied set ``{x : σ(ℓ) > threshold}`` with the true one,

    IoU = |pred ∩ true| / |pred ∪ true|,

averaged over scenes (ConvONet's and GIGA's metric).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

from inference.early_stopping import EarlyStopping
from sbi_grasp.nets.convonet import ConvOccupancyNet, check_points, check_queries

__all__ = ["train_occupancy", "occupancy_iou", "split_scenes"]


def split_scenes(n_scenes: int, val_fraction: float, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Random split of scene indices into (train, validation); at least one of each when
    ``val_fraction > 0``."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = rng.permutation(n_scenes)
    n_val = 0 if val_fraction == 0 else max(1, round(val_fraction * n_scenes))
    if n_val >= n_scenes:
        raise ValueError(f"{n_scenes} scenes are too few for a validation split "
                         f"(val_fraction {val_fraction}); need at least 2")
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _check_data(net: ConvOccupancyNet, points: Tensor, query_points: Tensor,
                labels: Tensor) -> None:
    if not isinstance(net, ConvOccupancyNet):
        raise TypeError(f"net must be a ConvOccupancyNet, got {type(net).__name__}")
    size = net.config.workspace_size
    check_points(points, size)
    if points.ndim != 3:
        raise ValueError(f"points must have shape (S, N, 3); got {tuple(points.shape)}")
    check_queries(query_points, size)
    if query_points.ndim != 3 or query_points.shape[0] != points.shape[0]:
        raise ValueError(f"query_points must have shape (S={points.shape[0]}, K, 3); "
                         f"got {tuple(query_points.shape)}")
    if not isinstance(labels, Tensor) or tuple(labels.shape) != tuple(query_points.shape[:2]):
        raise ValueError(f"labels must be a tensor of shape {tuple(query_points.shape[:2])}")
    if labels.dtype != torch.bool and not bool(((labels == 0) | (labels == 1)).all()):
        raise ValueError("labels must be booleans (or 0/1)")


@torch.no_grad()
def _evaluate(net: ConvOccupancyNet, points: Tensor, query_points: Tensor, labels: Tensor,
              batch_size: int, threshold: float) -> tuple[float, np.ndarray]:
    """Mean BCE over all queries and the IoU of every scene."""
    net.eval()
    logit_threshold = math.log(threshold / (1 - threshold))
    dev = next(net.parameters()).device
    total, count, ious = 0.0, 0, []
    for start in range(0, points.shape[0], batch_size):
        sl = slice(start, start + batch_size)
        y = labels[sl].to(dev).float()
        logits = net(points[sl].to(dev), query_points[sl].to(dev), validate=False)
        total += float(F.binary_cross_entropy_with_logits(logits, y, reduction="sum"))
        count += y.numel()
        pred, true = logits > logit_threshold, labels[sl].to(dev).bool()
        inter = (pred & true).sum(-1).double()
        union = (pred | true).sum(-1).double()
        ious.append(torch.where(union > 0, inter / union.clamp_min(1), 1.0).cpu().numpy())
    return total / max(count, 1), np.concatenate(ious)


def occupancy_iou(net: ConvOccupancyNet, points: Tensor, query_points: Tensor, labels: Tensor,
                  *, threshold: float = 0.5, batch_size: int = 16,
                  reduction: str = "mean") -> float | np.ndarray:
    """IoU of the predicted occupancy ``σ(ℓ) > threshold`` with the labels, per scene.

    Args:
        net: the occupancy network.
        points: ``(S, N, 3)`` point clouds.
        query_points: ``(S, K, 3)``.
        labels: ``(S, K)`` bool, true where the query is inside an object.
        threshold: probability above which a query counts as occupied.
        batch_size: scenes per forward pass.
        reduction: ``"mean"`` (a float) or ``"none"`` (``(S,)`` array). A scene with neither
            predicted nor true occupied queries scores 1.
    """
    _check_data(net, points, query_points, labels)
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    _, ious = _evaluate(net, points, query_points, labels, batch_size, threshold)
    return float(ious.mean()) if reduction == "mean" else ious


def train_occupancy(net: ConvOccupancyNet, points: Tensor, query_points: Tensor, labels: Tensor,
                    *, epochs: int = 50, batch_size: int = 8, queries_per_scene: int | None = None,
                    lr: float = 1e-4, val_fraction: float = 0.1, patience: int = 10,
                    threshold: float = 0.5, seed: int = 0, progress: bool = True,
                    device: str | torch.device | None = None) -> dict[str, Any]:
    """Fit ``net`` by BCE on occupancy labels with Adam and early stopping (in place).

    Args:
        net: the network to train; on return it holds the parameters of the best validation
            epoch and is in eval mode.
        points: ``(S, N, 3)`` point clouds in F_S.
        query_points: ``(S, K, 3)`` query points.
        labels: ``(S, K)`` bool occupancy of the queries.
        epochs: maximum number of passes over the training scenes.
        batch_size: scenes per step.
        queries_per_scene: when given, a random subset of that many queries per scene per step.
        lr: Adam's learning rate.
        val_fraction: fraction of scenes held out (split by scene); 0 disables validation and
            early stopping.
        patience: epochs without a lower validation loss before stopping.
        threshold: occupancy probability threshold of the IoU.
        seed: seeds the split, the scene order and the query subsets.
        progress: show a tqdm bar (steps, rate, ETA, current losses).
        device: where to train (``"cpu"``, ``"cuda"``); the network is moved there (and stays)
            and the data copied there. ``None``: the network's device.

    Returns:
        History dict: ``train_loss``, ``val_loss``, ``val_iou`` (per epoch lists), ``best_epoch``,
        ``epochs_run``, ``stopped_early``, ``train_scenes``, ``val_scenes`` (index lists) and
        ``seconds``.
    """
    _check_data(net, points, query_points, labels)
    for name, v in (("epochs", epochs), ("batch_size", batch_size), ("patience", patience)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    rng = np.random.default_rng(seed)
    train_idx, val_idx = split_scenes(points.shape[0], val_fraction, rng)
    dtype = next(net.parameters()).dtype
    dev = next(net.parameters()).device if device is None else torch.device(device)
    net.to(dev)
    points, query_points = points.to(dev, dtype), query_points.to(dev, dtype)
    labels = labels.to(dev).bool()
    K = query_points.shape[1]
    k = K if queries_per_scene is None else min(K, queries_per_scene)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps = math.ceil(len(train_idx) / batch_size)
    history: dict[str, Any] = {"train_loss": [], "val_loss": [], "val_iou": [],
                               "train_scenes": train_idx.tolist(), "val_scenes": val_idx.tolist()}
    stopper = EarlyStopping([net], patience)
    t0 = time.perf_counter()
    bar = tqdm(total=epochs * steps, desc="occupancy", unit="step", disable=not progress)
    try:
        for epoch in range(epochs):
            net.train()
            order = rng.permutation(train_idx)
            total, n = 0.0, 0
            for start in range(0, len(order), batch_size):
                sid = torch.from_numpy(order[start:start + batch_size]).to(dev)
                if k < K:
                    pick = torch.from_numpy(np.argsort(rng.random((len(sid), K)), 1)[:, :k]
                                            ).to(dev)
                    x = query_points[sid[:, None], pick]
                    y = labels[sid[:, None], pick]
                else:
                    x, y = query_points[sid], labels[sid]
                logits = net(points[sid], x, validate=False)
                loss = F.binary_cross_entropy_with_logits(logits, y.to(dtype))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.detach().item() * len(sid)
                n += len(sid)
                bar.update()
            history["train_loss"].append(total / n)
            if len(val_idx):
                vl, ious = _evaluate(net, points[val_idx], query_points[val_idx],
                                     labels[val_idx], batch_size, threshold)
                history["val_loss"].append(vl)
                history["val_iou"].append(float(ious.mean()))
                bar.set_postfix(epoch=epoch + 1, train=f"{total / n:.4f}", val=f"{vl:.4f}",
                                iou=f"{ious.mean():.3f}")
                if stopper.update(epoch, vl):
                    break
            else:
                bar.set_postfix(epoch=epoch + 1, train=f"{total / n:.4f}")
    finally:
        bar.close()
    restored = stopper.restore()
    history["best_epoch"] = stopper.best_epoch if restored else len(history["train_loss"]) - 1
    net.eval()
    history.update(epochs_run=len(history["train_loss"]), stopped_early=stopper.stopped,
                   seconds=time.perf_counter() - t0)
    return history
