r"""Neural ratio estimation of r(S | h, o, P) (paper section III-B, eqs. 5-11).

Hermans et al. (2020): a classifier ``d = σ(ℓ)`` separates joint tuples ``(S, h, P) ~ p(S, h | P)``
(label 1) from tuples of the product of marginals ``p(S | P) p(h | P)`` (label 0). The NRE loss is
the balanced binary cross-entropy

    L_NRE = 1/2 E_joint[-log σ(ℓ)] + 1/2 E_marginal[-log σ(-ℓ)],

whose minimiser satisfies ``ℓ* = log r`` (eq. 8-9). Balanced NRE (Delaunoy et al. 2022) adds

    λ (E_joint[σ(ℓ)] + E_marginal[σ(ℓ)] - 1)^2,

which pushes the classifier towards conservative (not overconfident) ratios; ``λ = 100``.

Data. ``S`` scenes with ``M`` simulated grasps each: ``points (S, N, 3)``, ``grasps (S, M, G)``
and ``success (S, M)``. Joint tuples are ``(S_ij, h_ij, P_i)``. Marginal tuples pair ``h_ij`` with
the outcome ``S_ik`` of another grasp of the same scene: every epoch a random permutation ``π``
of each scene's grasps pairs ``h_{i π(t)}`` with ``S_{i π(t+1 mod M)}``, so ``k ≠ j`` always and
``S_ik`` is a draw from ``p(S | P_i)`` independent of ``h_ij``. The validation split is by scene.

Encoder. The occupancy network's planes are shared and frozen (``encoder="frozen"``, the
default): they are computed once per scene, before training, and every member of an ensemble
reads the same planes, so at inference one encoding serves all members. ``encoder="finetune"``
trains the encoder jointly with the classifier (each member then needs its own encoder); it
exists to measure that choice (``benchmarks/bench_frozen_encoder.py``, paired over seeds).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from inference.early_stopping import EarlyStopping
from inference.occupancy import split_scenes
from sbi_grasp.nets.convonet import ConvOccupancyNet, Planes, check_points
from sbi_grasp.nets.ratio import (
    RatioConfig,
    RatioEnsemble,
    RatioEstimator,
    check_outcomes,
    check_ratio_grasps,
)

__all__ = [
    "NRELoss",
    "BNRELoss",
    "encode_scenes",
    "marginal_pairing",
    "train_ratio",
    "train_ensemble",
]


class NRELoss(nn.Module):
    """Binary cross-entropy of NRE on ``(logit_joint (*,), logit_marginal (*,))`` → scalar."""

    def forward(self, logit_joint: Tensor, logit_marginal: Tensor) -> Tensor:
        return 0.5 * (F.softplus(-logit_joint).mean() + F.softplus(logit_marginal).mean())


class BNRELoss(NRELoss):
    """Balanced NRE: the NRE loss plus ``lam (E_j[σ(ℓ)] + E_m[σ(ℓ)] - 1)^2``.

    Args:
        lam: weight ``λ`` of the balancing penalty.
    """

    def __init__(self, lam: float = 100.0):
        super().__init__()
        if not lam >= 0:
            raise ValueError(f"lam must be non-negative, got {lam}")
        self.lam = float(lam)

    def forward(self, logit_joint: Tensor, logit_marginal: Tensor) -> Tensor:
        balance = torch.sigmoid(logit_joint).mean() + torch.sigmoid(logit_marginal).mean() - 1
        return super().forward(logit_joint, logit_marginal) + self.lam * balance.square()


@torch.no_grad()
def encode_scenes(occupancy_net: ConvOccupancyNet, points: Tensor, *,
                  batch_size: int = 8) -> Planes:
    """Planes of every scene, ``(S, c, R, R)`` each, without gradients (about 0.6 MB per scene
    at the default sizes).

    Args:
        occupancy_net: the (frozen) encoder.
        points: ``(S, N, 3)``.
        batch_size: scenes per encoder pass.
    """
    was_training = occupancy_net.training
    occupancy_net.eval()
    try:
        parts = [occupancy_net.encode(points[i:i + batch_size], validate=False)
                 for i in range(0, points.shape[0], batch_size)]
    finally:
        occupancy_net.train(was_training)
    return Planes(*(torch.cat(p, 0) for p in zip(*parts, strict=True)))


def marginal_pairing(n_scenes: int, n_grasps: int, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
    """A random order of each scene's grasps and, for each, another grasp of the same scene.

    Returns:
        ``(order, partner)``, both ``(n_scenes, n_grasps)`` grasp indices: ``order[i]`` is a
        permutation of the grasps of scene ``i`` and ``partner[i, t] = order[i, (t + 1) % M]``
        (never equal to ``order[i, t]`` when ``M >= 2``).
    """
    order = np.argsort(rng.random((n_scenes, n_grasps)), axis=1)
    return order, np.roll(order, -1, axis=1)


def _check_data(estimator: RatioEstimator, occupancy_net: ConvOccupancyNet, points: Tensor,
                grasps: Tensor, success: Tensor) -> Tensor:
    if not isinstance(estimator, RatioEstimator):
        raise TypeError(f"estimator must be a RatioEstimator, got {type(estimator).__name__}")
    if not isinstance(occupancy_net, ConvOccupancyNet):
        raise TypeError(f"occupancy_net must be a ConvOccupancyNet, "
                        f"got {type(occupancy_net).__name__}")
    cfg = estimator.config
    cfg.check_occupancy(occupancy_net.config)
    check_points(points, cfg.workspace_size)
    if points.ndim != 3:
        raise ValueError(f"points must have shape (S, N, 3); got {tuple(points.shape)}")
    check_ratio_grasps(grasps, cfg.dof, cfg.workspace_size)
    if grasps.ndim != 3 or grasps.shape[0] != points.shape[0]:
        raise ValueError(f"grasps must have shape (S={points.shape[0]}, M, {cfg.grasp_dim}); "
                         f"got {tuple(grasps.shape)}")
    if grasps.shape[1] < 2:
        raise ValueError("each scene needs at least 2 grasps to form marginal pairs")
    if not isinstance(success, Tensor) or tuple(success.shape) != tuple(grasps.shape[:2]):
        raise ValueError(f"success must be a tensor of shape {tuple(grasps.shape[:2])}")
    return check_outcomes(success, "success")


def _chunks(order: np.ndarray, m: int) -> np.ndarray:
    """Cut each row of ``order (S, M)`` into chunks of ``m`` (the last padded by wrapping round)
    → ``(S, n_chunks, m)``."""
    M = order.shape[1]
    n = math.ceil(M / m)
    return order[:, np.arange(n * m) % M].reshape(order.shape[0], n, m)


def train_ratio(estimator: RatioEstimator, occupancy_net: ConvOccupancyNet, points: Tensor,
                grasps: Tensor, success: Tensor, *, epochs: int = 80, batch_size: int = 1024,
                lr: float = 1e-3, val_fraction: float = 0.1, patience: int = 10,
                loss: str = "nre", lam: float = 100.0, seed: int = 0,
                split_seed: int | None = None, planes: Planes | None = None,
                encoder: str = "frozen", progress: bool = True,
                device: str | torch.device | None = None) -> dict[str, Any]:
    """Train ``estimator`` (in place) to classify joint against marginal tuples, with Adam.

    Args:
        estimator: the classifier; on return it holds the parameters of the best validation
            epoch and is in eval mode.
        occupancy_net: the occupancy network whose planes the classifier reads.
        points: ``(S, N, 3)`` point clouds in F_S.
        grasps: ``(S, M, 7)`` (6-DoF) or ``(S, M, 5)`` (4-DoF) simulated grasps.
        success: ``(S, M)`` outcomes (bool or 0/1).
        epochs: maximum number of epochs.
        batch_size: grasps per step (each gives one joint and one marginal example); a step holds
            ``max(1, batch_size // M)`` scenes when ``M <= batch_size``.
        lr: Adam's learning rate.
        val_fraction: fraction of scenes held out; 0 disables validation and early stopping.
        patience: epochs without a lower validation loss before stopping.
        loss: ``"nre"`` or ``"bnre"``.
        lam: the BNRE penalty weight.
        seed: seeds the data order and the marginal pairings.
        split_seed: seeds the scene split (``seed`` when ``None``); an ensemble shares it.
        planes: precomputed ``encode_scenes(occupancy_net, points)`` (frozen encoder only).
        encoder: ``"frozen"`` (shared planes, computed once) or ``"finetune"`` (the occupancy
            network is trained jointly, in place).
        progress: show a tqdm bar (steps, rate, ETA, losses).
        device: where to train (``"cpu"``, ``"cuda"``); the estimator and the occupancy
            network are moved there (and stay), the data is copied there. ``None``: the
            estimator's device.

    Returns:
        History dict: per-epoch ``train_loss``, ``val_loss``, ``val_accuracy``; ``best_epoch``,
        ``best_val_loss``, ``epochs_run``, ``stopped_early``, ``pairs_per_second`` (grasps per
        second of training, each a joint and a marginal example), ``seconds`` and the scene
        split ``train_scenes``, ``val_scenes``.
    """
    success = _check_data(estimator, occupancy_net, points, grasps, success)
    if loss not in ("nre", "bnre"):
        raise ValueError(f"loss must be 'nre' or 'bnre', got {loss!r}")
    if encoder not in ("frozen", "finetune"):
        raise ValueError(f"encoder must be 'frozen' or 'finetune', got {encoder!r}")
    if encoder == "finetune" and planes is not None:
        raise ValueError("precomputed planes cannot be used with encoder='finetune'")
    for name, v in (("epochs", epochs), ("batch_size", batch_size), ("patience", patience)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    criterion = NRELoss() if loss == "nre" else BNRELoss(lam)
    dtype = estimator.dtype
    dev = _device_of(estimator) if device is None else torch.device(device)
    estimator.to(dev)
    occupancy_net.to(dev)
    points, grasps = points.to(dev, dtype), grasps.to(dev, dtype)
    success = success.to(dev)
    if planes is not None:
        planes = planes.to(dev)
    n_scenes, M = grasps.shape[:2]
    train_idx, val_idx = split_scenes(
        n_scenes, val_fraction, np.random.default_rng(seed if split_seed is None else split_seed))
    rng = np.random.default_rng(seed)
    finetune = encoder == "finetune"
    if not finetune and planes is None:
        planes = encode_scenes(occupancy_net, points)
    if planes is not None and planes.batch_size != n_scenes:
        raise ValueError(f"planes hold {planes.batch_size} scenes, the data {n_scenes}")
    params = list(estimator.parameters()) + (list(occupancy_net.parameters()) if finetune else [])
    opt = torch.optim.Adam(params, lr=lr)

    m = min(M, batch_size)
    scenes_per_step = max(1, batch_size // m)
    n_chunks = math.ceil(M / m)
    steps = math.ceil(len(train_idx) * n_chunks / scenes_per_step)
    val_order, val_partner = marginal_pairing(len(val_idx), M, rng)

    def scene_planes(sid: np.ndarray) -> Planes:
        if finetune:
            return occupancy_net.encode(points[torch.from_numpy(sid)], validate=False)
        return planes.select(torch.from_numpy(sid))

    def logits(sid: np.ndarray, gidx: np.ndarray, pidx: np.ndarray) -> tuple[Tensor, Tensor]:
        s, g, p = torch.from_numpy(sid)[:, None], torch.from_numpy(gidx), torch.from_numpy(pidx)
        feats, _ = estimator.features(scene_planes(sid), grasps[s, g], validate=False)
        return (estimator.head(feats, success[s, g].reshape(-1)),
                estimator.head(feats, success[s, p].reshape(-1)))

    @torch.no_grad()
    def validate() -> tuple[float, float]:
        estimator.eval()
        occupancy_net.eval()
        total, correct, count = 0.0, 0.0, 0
        per = max(1, (4 * batch_size) // M)
        for start in range(0, len(val_idx), per):
            sid = val_idx[start:start + per]
            lj, lm = logits(sid, val_order[start:start + per], val_partner[start:start + per])
            total += float(criterion(lj, lm)) * lj.numel()
            correct += float((lj > 0).float().sum() + (lm < 0).float().sum()) / 2
            count += lj.numel()
        return total / count, correct / count

    history: dict[str, Any] = {"train_loss": [], "val_loss": [], "val_accuracy": [],
                               "train_scenes": train_idx.tolist(), "val_scenes": val_idx.tolist()}
    stopper = EarlyStopping([estimator, occupancy_net] if finetune else [estimator], patience)
    pairs, train_seconds = 0, 0.0
    t0 = time.perf_counter()
    bar = tqdm(total=epochs * steps, desc="ratio", unit="step", disable=not progress)
    try:
        for epoch in range(epochs):
            estimator.train()
            occupancy_net.train(finetune)
            order, partner = marginal_pairing(len(train_idx), M, rng)
            order_c, partner_c = _chunks(order, m), _chunks(partner, m)
            jobs = np.stack(np.meshgrid(np.arange(len(train_idx)), np.arange(n_chunks),
                                        indexing="ij"), -1).reshape(-1, 2)
            jobs = jobs[rng.permutation(len(jobs))]
            total, n = 0.0, 0
            t_epoch = time.perf_counter()
            for start in range(0, len(jobs), scenes_per_step):
                rows, cols = jobs[start:start + scenes_per_step].T
                lj, lm = logits(train_idx[rows], order_c[rows, cols], partner_c[rows, cols])
                value = criterion(lj, lm)
                opt.zero_grad(set_to_none=True)
                value.backward()
                opt.step()
                total += value.detach().item() * lj.numel()
                n += lj.numel()
                bar.update()
            train_seconds += time.perf_counter() - t_epoch
            pairs += n
            history["train_loss"].append(total / n)
            if len(val_idx):
                vl, acc = validate()
                history["val_loss"].append(vl)
                history["val_accuracy"].append(acc)
                bar.set_postfix(epoch=epoch + 1, train=f"{total / n:.4f}", val=f"{vl:.4f}",
                                acc=f"{acc:.3f}")
                if stopper.update(epoch, vl):
                    break
            else:
                bar.set_postfix(epoch=epoch + 1, train=f"{total / n:.4f}")
    finally:
        bar.close()
    restored = stopper.restore()
    history["best_epoch"] = stopper.best_epoch if restored else len(history["train_loss"]) - 1
    estimator.eval()
    occupancy_net.eval()
    history.update(best_val_loss=stopper.best if restored else None,
                   epochs_run=len(history["train_loss"]), stopped_early=stopper.stopped,
                   pairs_per_second=pairs / max(train_seconds, 1e-9),
                   seconds=time.perf_counter() - t0)
    return history


def train_ensemble(config: RatioConfig, occupancy_net: ConvOccupancyNet, points: Tensor,
                   grasps: Tensor, success: Tensor, *, n_members: int = 5, seed: int = 0,
                   progress: bool = True, device: str | torch.device | None = None,
                   **train_kwargs: Any) -> RatioEnsemble:
    """Train ``n_members`` estimators (eq. 11) on one data set with a shared frozen encoder.

    Members differ by their initialisation and data order (seeds spawned from ``seed`` with
    ``np.random.SeedSequence``) and share the scene split and the planes (encoded once).

    Args:
        config: every member's configuration.
        occupancy_net: the frozen occupancy network.
        points, grasps, success: as in :func:`train_ratio`.
        n_members: ensemble size (5 in the paper).
        seed: root seed.
        progress: show tqdm bars.
        device: where to train (``None``: the occupancy network's device); the members and
            the occupancy network end there.
        **train_kwargs: passed to :func:`train_ratio` (``epochs``, ``batch_size``, ``lr``,
            ``val_fraction``, ``patience``, ``loss``, ``lam``).

    Returns:
        The :class:`RatioEnsemble` in eval mode; its ``training_histories`` attribute lists the
        members' histories.
    """
    if not isinstance(n_members, int) or n_members < 1:
        raise ValueError(f"n_members must be a positive int, got {n_members!r}")
    for key in ("planes", "split_seed", "encoder", "seed"):
        if key in train_kwargs:
            raise TypeError(f"train_ensemble sets {key!r} itself")
    check_points(points, config.workspace_size)
    dev = _device_of(occupancy_net) if device is None else torch.device(device)
    occupancy_net.to(dev)
    planes = encode_scenes(occupancy_net, points.to(dev))
    members, histories = [], []
    for child in np.random.SeedSequence(seed).spawn(n_members):
        member_seed = int(child.generate_state(1)[0])
        est = RatioEstimator(config, seed=member_seed)
        histories.append(train_ratio(est, occupancy_net, points, grasps, success,
                                     seed=member_seed, split_seed=seed, planes=planes,
                                     progress=progress, device=dev, **train_kwargs))
        members.append(est)
    ensemble = RatioEnsemble(members).eval()
    ensemble.training_histories = histories
    return ensemble


def _device_of(module: torch.nn.Module) -> torch.device:
    p = next(iter(module.parameters()), None)
    return p.device if p is not None else torch.device("cpu")
