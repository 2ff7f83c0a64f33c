"""Speed and size of the learned parts; the frozen-versus-finetuned encoder comparison.

Run ``python benchmarks/bench_nets.py`` (``--threads 1`` on a shared machine). Prints:

* scene encoding time (default ConvONet, one cloud of 2048 points);
* log-ratio evaluations per second for 1800 grasps on one encoded scene with an ensemble of 5
  (forward, and forward + gradient with respect to h: the inner loop of MAP and HMC), 6-DoF and
  4-DoF, and the occupancy prior's log p(o = 1 | x, P) with its gradient;
* training throughput of ``train_ratio`` and ``train_occupancy``;
* parameter counts and checkpoint sizes;
* (unless ``--skip-compare``) validation BCE / accuracy / speed of a ratio trained on shared
  frozen planes against one trained end to end with its encoder, on a small synthetic problem
  whose success depends on the scene.

Timings are medians over ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.nre import encode_scenes, train_ratio  # noqa: E402
from inference.occupancy import train_occupancy  # noqa: E402
from sbi_grasp.geometry import TABLE_HEIGHT, quat_to_matrix, random_quat  # noqa: E402
from sbi_grasp.geometry import random_grasps as uniform_grasps  # noqa: E402
from sbi_grasp.nets.checkpoint import save_checkpoint  # noqa: E402
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig  # noqa: E402
from sbi_grasp.nets.ratio import (  # noqa: E402
    BoundRatios,
    RatioConfig,
    RatioEnsemble,
    RatioEnsembleConfig,
    RatioEstimator,
)

L = 0.3


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def random_grasps(n: int, rng: np.random.Generator, dof: int = 6) -> torch.Tensor:
    return torch.tensor(uniform_grasps(n, rng, dof, 0.02, 0.28), dtype=torch.float32)


def box_scenes(n_scenes: int, n_points: int, rng: np.random.Generator):
    """Scenes of 2-3 upright boxes on the table: surface points (1 mm noise) and an analytic
    occupancy test."""
    clouds, boxes = [], []
    for _ in range(n_scenes):
        scene = []
        for _ in range(rng.integers(2, 4)):
            ext = rng.uniform(0.03, 0.08, 3)
            c = np.array([*rng.uniform(0.08, 0.22, 2), TABLE_HEIGHT + ext[2] / 2])
            scene.append((c, ext))
        pts = []
        per = n_points // len(scene) + 1
        for c, ext in scene:
            face = rng.integers(0, 5, per)  # top and four sides, never the bottom
            p = rng.uniform(-0.5, 0.5, (per, 3))
            axis = np.where(face == 0, 2, (face - 1) // 2)
            sign = np.where(face == 0, 1.0, np.where((face - 1) % 2 == 0, 1.0, -1.0))
            p[np.arange(per), axis] = 0.5 * sign
            pts.append(c + p * ext)
        pts = np.concatenate(pts)[rng.permutation(per * len(scene))[:n_points]]
        clouds.append(pts + rng.normal(0, 0.001, pts.shape))
        boxes.append(scene)
    return torch.tensor(np.stack(clouds), dtype=torch.float32), boxes


def occupied(boxes, x: np.ndarray) -> np.ndarray:
    inside = np.zeros(x.shape[:-1], bool)
    for c, ext in boxes:
        inside |= np.all(np.abs(x - c) < ext / 2, -1)
    return inside


def section_speed(args, rows: list[tuple[str, str]]) -> None:
    rng = np.random.default_rng(0)
    occ = ConvOccupancyNet(seed=0).eval()
    P = torch.tensor(rng.uniform(0.05, 0.25, (1, 2048, 3)), dtype=torch.float32)
    with torch.no_grad():
        t = median_time(lambda: occ.encode(P), args.repeats)
        planes = occ.encode(P)
    rows.append(("encode one scene (2048 points, default ConvONet)", f"{1e3 * t:.1f} ms"))
    for p in occ.parameters():
        p.requires_grad_(False)

    for dof in (6, 4):
        cfg = RatioConfig(dof=dof)
        ens = RatioEnsemble.from_config(RatioEnsembleConfig(cfg, 5), seed=0).eval()
        for p in ens.parameters():
            p.requires_grad_(False)
        h = random_grasps(1800, rng, dof)
        with torch.no_grad():
            t = median_time(lambda: ens(planes, h, validate=False), args.repeats)  # noqa: B023
        rows.append((f"{dof}-DoF ensemble of 5, 1800 grasps, forward",
                     f"{1e3 * t:.0f} ms = {1800 / t:,.0f} grasps/s"))

        def grad_step(h=h, ens=ens):
            hh = h.clone().requires_grad_()
            (g,) = torch.autograd.grad(ens(planes, hh, validate=False).sum(), hh)
            return g

        t = median_time(grad_step, args.repeats)
        rows.append((f"{dof}-DoF ensemble of 5, 1800 grasps, forward + d/dh",
                     f"{1e3 * t:.0f} ms = {1800 / t:,.0f} grasps/s"))
        # Two rounds' ensembles as a planner evaluates them: 20 candidates per MAP step.
        ens2 = RatioEnsemble.from_config(RatioEnsembleConfig(cfg, 5), seed=10).eval()
        ens2.requires_grad_(False)
        bound = BoundRatios([ens, ens2], planes)
        h20 = h[:20]

        def separate(h=h20, ens=ens, ens2=ens2):
            hh = h.clone().requires_grad_()
            out = ens(planes, hh, validate=False) + ens2(planes, hh, validate=False)
            return torch.autograd.grad(out.sum(), hh)

        def bound_step(h=h20, bound=bound):
            hh = h.clone().requires_grad_()
            return torch.autograd.grad(bound(hh, validate=False).sum(), hh)

        t_sep = median_time(separate, 10 * args.repeats)
        t_bound = median_time(bound_step, 10 * args.repeats)
        rows.append((f"{dof}-DoF 2 rounds x 5 members, 20 grasps, forward + d/dh (a MAP step)",
                     f"ensembles {1e3 * t_sep:.1f} ms, BoundRatios {1e3 * t_bound:.1f} ms "
                     f"({t_sep / t_bound:.1f}x)"))
    x = torch.tensor(rng.uniform(0.02, 0.28, (1800, 3)), dtype=torch.float32)

    def prior_step():
        xx = x.clone().requires_grad_()
        (g,) = torch.autograd.grad(occ.log_prob_occupied(planes, xx, validate=False).sum(), xx)
        return g

    t = median_time(prior_step, args.repeats)
    rows.append(("occupancy log p(o=1|x,P), 1800 queries, forward + d/dx",
                 f"{1e3 * t:.0f} ms = {1800 / t:,.0f} queries/s"))


def section_training(args, rows: list[tuple[str, str]]) -> None:
    rng = np.random.default_rng(1)
    n_scenes, M = 8, 512
    P = torch.tensor(rng.uniform(0.05, 0.25, (n_scenes, 2048, 3)), dtype=torch.float32)
    h = random_grasps(n_scenes * M, rng).reshape(n_scenes, M, 7)
    S = torch.tensor(rng.random((n_scenes, M)) < 0.3)
    occ = ConvOccupancyNet(seed=0)
    t = time.perf_counter()
    planes = encode_scenes(occ, P)
    rows.append(("encode_scenes before training (per scene)",
                 f"{1e3 * (time.perf_counter() - t) / n_scenes:.0f} ms"))
    est = RatioEstimator(RatioConfig(), seed=0)
    hist = train_ratio(est, occ, P, h, S, epochs=2, batch_size=1024, val_fraction=0.125,
                       planes=planes, seed=0, progress=False)
    rows.append(("train_ratio, default sizes, batch 1024 (frozen planes)",
                 f"{hist['pairs_per_second']:,.0f} grasps/s "
                 f"(= {2 * hist['pairs_per_second']:,.0f} examples/s, joint + marginal)"))
    K = 2048
    X = torch.tensor(rng.uniform(0, L, (n_scenes, K, 3)), dtype=torch.float32)
    Y = torch.tensor(rng.random((n_scenes, K)) < 0.2)
    hist = train_occupancy(ConvOccupancyNet(seed=0), P, X, Y, epochs=2, batch_size=4,
                           val_fraction=0.125, seed=0, progress=False)
    steps = 2 * math.ceil(7 / 4)
    rows.append(("train_occupancy, default sizes, 4 scenes x 2048 queries per step",
                 f"{hist['seconds'] / steps:.2f} s/step (incl. validation)"))


def section_sizes(rows: list[tuple[str, str]]) -> None:
    occ = ConvOccupancyNet(seed=0)
    modules = [("ConvOccupancyNet (default)", occ, occ.config)]
    for dof in (6, 4):
        est = RatioEstimator(RatioConfig(dof=dof), seed=0)
        modules.append((f"RatioEstimator {dof}-DoF (default)", est, est.config))
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(RatioConfig(), 5), seed=0)
    modules.append(("RatioEnsemble 6-DoF x 5", ens, ens.config))
    with tempfile.TemporaryDirectory() as d:
        for name, m, cfg in modules:
            path = save_checkpoint(Path(d) / "m.pt", m, cfg)
            n = sum(p.numel() for p in m.parameters())
            rows.append((f"{name}: parameters / checkpoint",
                         f"{n:,} / {path.stat().st_size / 1024:,.0f} KiB"))


#: The occupancy network of the frozen-versus-finetuned comparison.
OCC_CONFIG = ConvONetConfig(c_dim=16, hidden_dim=32, plane_resolution=24, unet_depth=3,
                            unet_start_filters=16)


def make_problem(n_scenes: int, n_grasps: int, n_queries: int, seed: int):
    """Clouds, occupancy queries and labels, grasps, outcomes and the true success logits."""
    rng = np.random.default_rng(seed)
    P, boxes = box_scenes(n_scenes, 2048, rng)
    half = n_queries // 2
    X = np.concatenate([rng.uniform(0, L, (n_scenes, half, 3)),
                        P[:, :half].numpy() + rng.normal(0, 0.01, (n_scenes, half, 3))], 1)
    X = np.clip(X, 0, L)
    Y = torch.tensor(np.stack([occupied(b, x) for b, x in zip(boxes, X, strict=True)]))
    M = n_grasps
    x = np.concatenate([P[:, : M // 2].numpy() + rng.normal(0, 0.01, (n_scenes, M // 2, 3)),
                        rng.uniform(0.02, 0.28, (n_scenes, M - M // 2, 3))], 1).clip(0, L)
    q = random_quat(n_scenes * M, rng).reshape(n_scenes, M, 4)
    h = torch.tensor(np.concatenate([x, q], -1), dtype=torch.float32)
    inside = np.stack([occupied(b, xi) for b, xi in zip(boxes, x, strict=True)])
    a = -quat_to_matrix(h[..., 3:])[..., 2, 2].numpy()
    f = 3 * (2 * inside - 1) + 2 * a - 1
    S = torch.tensor(rng.random((n_scenes, M)) < 1 / (1 + np.exp(-f)))
    return P, torch.tensor(X, dtype=torch.float32), Y, h, S, f


def section_compare(args, rows: list[tuple[str, str]]) -> None:
    """Frozen shared planes versus end-to-end training, on a scene-dependent problem
    (:func:`make_problem`; ``benchmarks/bench_frozen_encoder.py`` repeats it over seeds).

    S ~ Bernoulli(σ(f)), f = 3 (2 occupied(x) - 1) + 2 a - 1, with a = -R(q)[2, 2]: grasps
    inside a box and from above succeed more often, so the classifier must read the scene.
    """
    n_scenes, M = args.compare_scenes, 400
    P, X, Y, h, S, f = make_problem(n_scenes, M, 2048, seed=2)
    occ = ConvOccupancyNet(OCC_CONFIG, seed=0)
    t = time.perf_counter()
    occ_hist = train_occupancy(occ, P, X, Y, epochs=args.occ_epochs, batch_size=4, lr=2e-3,
                               val_fraction=0.2, patience=5, seed=0, progress=args.progress)
    rows.append(("compare: occupancy pretraining",
                 f"val IoU {max(occ_hist['val_iou']):.3f} in {time.perf_counter() - t:.0f} s"))
    cfg = RatioConfig.for_occupancy(OCC_CONFIG)
    results = {}
    for mode in ("frozen", "finetune"):
        enc = copy.deepcopy(occ)
        est = RatioEstimator(cfg, seed=0)
        hist = train_ratio(est, enc, P, h, S, epochs=args.ratio_epochs, batch_size=512,
                           val_fraction=0.2, patience=5, seed=0, encoder=mode,
                           progress=args.progress)
        b = hist["best_epoch"]
        results[mode] = hist
        rows.append((f"compare: ratio with {mode} encoder",
                     f"best val BCE {hist['val_loss'][b]:.4f}, acc {hist['val_accuracy'][b]:.3f}"
                     f" (epoch {b + 1}/{hist['epochs_run']}), "
                     f"{hist['pairs_per_second']:,.0f} grasps/s"))
    val = results["frozen"]["val_scenes"]
    rows.append(("compare: Bayes-optimal val BCE (true ratio)",
                 f"{optimal_nre_loss(f[val]):.4f}"))
    rows.append(("compare: scenes x grasps, S rate",
                 f"{n_scenes} x {M}, {float(S.float().mean()):.3f}"))


def optimal_nre_loss(f: np.ndarray) -> float:
    """Expected NRE loss of the true log-ratio for success logits ``f: (S, M)``.

    With ``p = σ(f)`` and the scene marginal ``π = mean_j p_j``, ``log r(1|h) = log p - log π``
    and ``log r(0|h) = log(1-p) - log(1-π)``; the joint term averages ``-log σ(log r(S|h))`` over
    ``S ~ p``, the marginal term ``-log σ(-log r(S'|h))`` over ``S' ~ π``.
    """
    p = 1 / (1 + np.exp(-f))
    pi = p.mean(1, keepdims=True)
    lr1, lr0 = np.log(p) - np.log(pi), np.log1p(-p) - np.log1p(-pi)

    def softplus(z):
        return np.logaddexp(0, z)

    joint = p * softplus(-lr1) + (1 - p) * softplus(-lr0)
    marginal = pi * softplus(lr1) + (1 - pi) * softplus(lr0)
    return float(0.5 * (joint.mean() + marginal.mean()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads (1 on a shared box)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-compare", action="store_true")
    ap.add_argument("--compare-scenes", type=int, default=40)
    ap.add_argument("--occ-epochs", type=int, default=15)
    ap.add_argument("--ratio-epochs", type=int, default=15)
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows: list[tuple[str, str]] = [("torch threads", str(torch.get_num_threads()))]
    section_speed(args, rows)
    section_training(args, rows)
    section_sizes(rows)
    if not args.skip_compare:
        section_compare(args, rows)
    width = max(len(k) for k, _ in rows)
    print(f"| {'measurement'.ljust(width)} | value |")
    print(f"| {'-' * width} | --- |")
    for k, v in rows:
        print(f"| {k.ljust(width)} | {v} |")


if __name__ == "__main__":
    main()
