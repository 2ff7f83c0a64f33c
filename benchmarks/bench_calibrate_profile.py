"""Where a calibrate scene's sampling time goes: one GeodesicHMC run per kind of variant.

On one scene of a calibration's p_0 dataset (``OUT/data/p0``), times the encoding and one run
of ``--chains`` chains × (``--warmup`` + 1) transitions × ``--leapfrog-steps`` for p_0 (the
control), a round-0 member, the round-0 ensemble, a round-1 member and the round-1 ensemble
of the shipped model (each variant's p̂_t as ``calibrate`` samples it). The simulation's time
per scene is the ``simulate`` progress bar of ``sbi-grasp calibrate``.

    OMP_NUM_THREADS=1 python benchmarks/bench_calibrate_profile.py DATA_DIR [--scene 3]
        [--chains 32,64,320] [--warmup 50] [--leapfrog-steps 6] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    from diagnostics.calibrate import _load
    from inference.posterior import GraspPosterior
    from sbi_grasp.data.generate import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("--model", default="packed_6dof")
    ap.add_argument("--scene", type=int, default=3)
    ap.add_argument("--chains", default="32")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--leapfrog-steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tr = _load(None, args.model)
    points = load_dataset(args.data_dir)["points"][args.scene]
    start = time.perf_counter()
    GraspPosterior(points, tr.occupancy, [], model=tr.model)
    print(f"encode one scene: {time.perf_counter() - start:.2f} s")
    variants = {"p0 (control)": [], "round-0 member": [tr.ratios[0].members[0]],
                "round-0 ensemble": [tr.ratios[0]]}
    if len(tr.ratios) > 1:
        variants["round-1 member"] = [tr.ratios[0], tr.ratios[1].members[0]]
        variants["round-1 ensemble"] = [tr.ratios[0], tr.ratios[1]]
    for chains in (int(c) for c in args.chains.split(",")):
        for name, ratios in variants.items():
            post = GraspPosterior(points, tr.occupancy, ratios, model=tr.model)
            start = time.perf_counter()
            post.sample(1, num_chains=chains, warmup_steps=args.warmup,
                        num_steps=args.leapfrog_steps, seed=1)
            print(f"{name}, {chains} chains x {args.warmup + 1} x {args.leapfrog_steps}: "
                  f"{time.perf_counter() - start:.2f} s", flush=True)


if __name__ == "__main__":
    main()
