"""Validation BCE of the ratio network at several widths, on one SNRE round's data.

Trains one member per (convolution channels, hidden sizes) and seed on the grasps of a run's
round (e.g. the ``default`` preset's round-1 data of the 6-DoF run: 48,000 grasps) with the
run's occupancy network frozen, and prints the best validation BCE of each. This is the table
"Ratio width, measured before choosing it" in BENCHMARKS.md.

    OMP_NUM_THREADS=1 python benchmarks/bench_ratio_width.py RUN_DIR [--round 1] [--seeds 0,1]
        [--epochs 15] [--widths 8-16-16,8-8-8,4-8-8,8-8-8/64-64]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch


def main() -> None:
    from inference.nre import train_ensemble
    from inference.posterior import grasps_to_sites, load_model_module
    from sbi_grasp.data.generate import load_dataset
    from sbi_grasp.nets.checkpoint import load_checkpoint
    from sbi_grasp.nets.ratio import RatioConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--round", type=int, default=1)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--batch-size", type=int, default=512)
    ap.add_argument("--widths", default="8-16-16,8-8-8,4-8-8,8-8-8/64-64",
                    help="conv channels, optionally /hidden sizes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    config = json.loads((args.run_dir / "config.json").read_text())
    dof = load_model_module(config["model"]).DOF
    occ, occ_config, _ = load_checkpoint(args.run_dir / "occupancy" / "net.pt",
                                         kind="ConvOccupancyNet")
    data = load_dataset(args.run_dir / f"round-{args.round}" / "data")
    points = torch.as_tensor(data["points"], dtype=torch.float32)
    grasps = grasps_to_sites(data["grasps"], dof)
    success = torch.as_tensor(data["success"])
    print(f"{args.run_dir} round {args.round}: {success.numel()} grasps, "
          f"{float(success.float().mean()):.1%} positive")
    base = RatioConfig.for_occupancy(occ_config, dof=dof)
    print(f"{'conv':>10s} {'hidden':>10s} {'seed':>4s} {'best val BCE':>12s} {'s':>6s}")
    for width in args.widths.split(","):
        conv, _, hidden = width.partition("/")
        cfg = dataclasses.replace(base, conv_channels=tuple(int(c) for c in conv.split("-")))
        if hidden:
            cfg = dataclasses.replace(cfg, hidden=tuple(int(h) for h in hidden.split("-")))
        for seed in (int(s) for s in args.seeds.split(",")):
            t0 = time.perf_counter()
            ens = train_ensemble(cfg, occ, points, grasps, success, n_members=1, seed=seed,
                                 progress=False, epochs=args.epochs, batch_size=args.batch_size)
            best = ens.training_histories[0]["best_val_loss"]
            print(f"{conv:>10s} {hidden or '-'.join(map(str, cfg.hidden)):>10s} {seed:4d} "
                  f"{best:12.4f} {time.perf_counter() - t0:6.0f}", flush=True)


if __name__ == "__main__":
    main()
