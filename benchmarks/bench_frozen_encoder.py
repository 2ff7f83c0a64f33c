"""A ratio trained on shared frozen planes against one trained end to end with its encoder.

The members of a ratio ensemble read the planes of one occupancy network, computed once per
scene and frozen (``train_ratio(encoder="frozen")``, the default); the alternative trains the
encoder jointly with the classifier (``encoder="finetune"``), which gives every member its own
encoder. This script measures what the shared encoder costs in validation loss and what it saves
in training time, with the project's networks (``ConvOccupancyNet``, ``RatioEstimator``) and
training functions (``train_occupancy``, ``train_ratio``), on a synthetic problem whose true
ratio is known:

* scenes of 2-3 upright boxes on the table (surface points with 1 mm noise; occupancy labels
  from the boxes), the data of ``benchmarks/bench_nets.py``;
* an occupancy network of reduced size (c_dim 16, 24² planes) pretrained on them;
* grasps with half the positions near the surfaces and half uniform, q uniform on S³, and
  ``S ~ Bernoulli(σ(f))`` with ``f = 3 (2 inside(x) − 1) + 2 a − 1``, ``a = −R(q)[2, 2]``:
  grasps inside a box and from above succeed more often, so the classifier must read the
  scene. The expected NRE loss of the true log-ratio on the validation scenes is the floor
  both encoders are measured against.

Each of ``--seeds`` repeats trains both variants from the same initialisation, data order and
marginal pairings (paired), starting from copies of the same pretrained encoder; the table gives
every repeat and the mean paired difference of the best validation BCE.

    python benchmarks/bench_frozen_encoder.py [--scenes 40] [--grasps 400] [--seeds 1]
        [--occ-epochs 15] [--ratio-epochs 15] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_nets import OCC_CONFIG, make_problem, optimal_nre_loss  # noqa: E402

from inference.nre import train_ratio  # noqa: E402
from inference.occupancy import train_occupancy  # noqa: E402
from sbi_grasp.nets.convonet import ConvOccupancyNet  # noqa: E402
from sbi_grasp.nets.ratio import RatioConfig, RatioEstimator  # noqa: E402

MODES = ("frozen", "finetune")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--grasps", type=int, default=400, help="grasps per scene")
    ap.add_argument("--seeds", type=int, default=1, help="paired repeats of the two trainings")
    ap.add_argument("--occ-epochs", type=int, default=15)
    ap.add_argument("--ratio-epochs", type=int, default=15)
    ap.add_argument("--data-seed", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    P, X, Y, h, S, f = make_problem(args.scenes, args.grasps, 2048, args.data_seed)
    occ = ConvOccupancyNet(OCC_CONFIG, seed=0)
    t0 = time.perf_counter()
    occ_hist = train_occupancy(occ, P, X, Y, epochs=args.occ_epochs, batch_size=4, lr=2e-3,
                               val_fraction=0.2, patience=5, seed=0, progress=args.progress)
    occ_s = time.perf_counter() - t0
    cfg = RatioConfig.for_occupancy(OCC_CONFIG)
    rows = []
    for seed in range(args.seeds):
        for mode in MODES:
            est = RatioEstimator(cfg, seed=seed)
            hist = train_ratio(est, copy.deepcopy(occ), P, h, S, epochs=args.ratio_epochs,
                               batch_size=512, val_fraction=0.2, patience=5, seed=seed,
                               split_seed=0, encoder=mode, progress=args.progress)
            b = hist["best_epoch"]
            rows.append(dict(seed=seed, mode=mode, bce=hist["val_loss"][b],
                             acc=hist["val_accuracy"][b], epoch=b + 1, run=hist["epochs_run"],
                             rate=hist["pairs_per_second"], seconds=hist["seconds"]))
            print(f"seed {seed} {mode}: best val BCE {rows[-1]['bce']:.4f}", flush=True)
    val = np.array(hist["val_scenes"])
    floor = optimal_nre_loss(f[val])

    print(f"\n{args.scenes} box scenes x {args.grasps} grasps (success rate "
          f"{float(S.float().mean()):.3f}), {len(val)} validation scenes; torch threads "
          f"{torch.get_num_threads()}")
    print(f"occupancy pretraining: best val IoU {max(occ_hist['val_iou']):.3f} "
          f"({occ_hist['epochs_run']} epochs, {occ_s:.0f} s)")
    print(f"true ratio's expected val BCE: {floor:.4f}\n")
    print("| seed | encoder | best val BCE | − true | accuracy | best epoch / run | "
          "grasps/s | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['seed']} | {r['mode']} | {r['bce']:.4f} | {r['bce'] - floor:+.4f} | "
              f"{r['acc']:.3f} | {r['epoch']} / {r['run']} | {r['rate']:,.0f} | "
              f"{r['seconds']:.0f} |")
    by = {m: [r for r in rows if r["mode"] == m] for m in MODES}
    diff = [a["bce"] - b["bce"] for a, b in zip(by["frozen"], by["finetune"], strict=True)]
    speed = [a["rate"] / b["rate"] for a, b in zip(by["frozen"], by["finetune"], strict=True)]
    spread = f", sd {statistics.stdev(diff):.4f}" if len(diff) > 1 else ""
    print(f"\nfrozen − finetune, best val BCE: mean {statistics.mean(diff):+.4f}{spread} "
          f"over {len(diff)} paired seed(s); training speed frozen / finetune: "
          f"{statistics.median(speed):.2f}x (median)")


if __name__ == "__main__":
    main()
