"""The calibrate sampler control alone, repeated over seeds, against exact samples.

On the point clouds of a calibration's p_0 dataset (``OUT/data/p0`` of ``sbi-grasp
calibrate``), per scene: ``--truths`` exact p_0 draws as truths and ``--samples`` samples of
p_0, either by GeodesicHMC (``--chains`` chains, ``--warmup`` warm-up steps of
``--leapfrog-steps``, chains started at exact draws: what ``calibrate`` runs) or exact draws
(``--exact``: the yardstick, what an exact sampler's curve does). Prints, per seed, the signed
area and the levels where the diagonal leaves the pointwise and the simultaneous 95 % bands
(bootstrap over scenes), then how often each band was left. These are the control figures of
"sbi-grasp calibrate" in BENCHMARKS.md.

    OMP_NUM_THREADS=1 python benchmarks/bench_calibrate_control.py DATA_DIR [--seeds 5,6,7]
        [--warmup 50] [--leapfrog-steps 6] [--chains 32] [--samples 32] [--truths 16] [--exact]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main() -> None:
    from diagnostics.calibrate import _curve, _load, _log_probs
    from inference.posterior import GraspPosterior
    from sbi_grasp.data.generate import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("--model", default="packed_6dof")
    ap.add_argument("--seeds", default="5,6,7")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--leapfrog-steps", type=int, default=6)
    ap.add_argument("--chains", type=int, default=32)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--truths", type=int, default=16)
    ap.add_argument("--exact", action="store_true", help="exact p_0 samples instead of HMC")
    args = ap.parse_args()
    trained = _load(None, args.model)
    data = load_dataset(args.data_dir)
    posts = [GraspPosterior(p, trained.occupancy, [], model=trained.model)
             for p in data["points"]]
    settings = {"num_chains": args.chains, "warmup_steps": args.warmup,
                "num_steps": args.leapfrog_steps}
    levels = np.linspace(0, 1, 51)
    seeds = [int(s) for s in args.seeds.split(",")]
    areas, left_pw, left_sim = [], 0, 0
    for seed in seeds:
        start = time.perf_counter()
        records = []
        for i, post in enumerate(posts):
            # independent streams for every (seed, scene) and role
            s, s_truth, s_exact = (int(v) for v in np.random.SeedSequence(
                seed, spawn_key=(i,)).generate_state(3))
            truths = post.sample_prior(args.truths, seed=s_truth)
            if args.exact:
                samples = post.sample_prior(args.samples, seed=s_exact)
                with torch.no_grad():
                    lt = post.log_prob(truths["x"], truths["q"]).double().tolist()
                    ls = post.log_prob(samples["x"], samples["q"]).double().tolist()
            else:
                lt, ls = _log_probs(post, truths, args.samples, settings, s)
            records.append({"scene": i, "control": {"log_prob_truth": lt,
                                                    "log_prob_samples": ls}})
        c = _curve(records, "control", None, levels, 1000, seed)
        sim = c["simultaneous_band"]["diagonal_outside"]
        areas.append(c["signed_area"])
        left_pw += bool(c["diagonal_outside_band"])
        left_sim += bool(sim)
        print(f"seed {seed}: {c['truths']} truths in {c['scenes']} scenes, signed area "
              f"{c['signed_area']:+.3f}; outside pointwise at {len(c['diagonal_outside_band'])} "
              f"levels, simultaneous at {[round(x, 2) for x in sim]} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
    sd = np.std(areas, ddof=1) if len(areas) > 1 else float("nan")
    name = "exact" if args.exact else "GeodesicHMC"
    print(f"{name}: area mean {np.mean(areas):+.3f}, sd {sd:.3f}; pointwise band left in "
          f"{left_pw} of {len(seeds)}, simultaneous in {left_sim}")


if __name__ == "__main__":
    main()
