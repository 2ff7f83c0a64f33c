"""The calibrate sampler control alone, repeated over seeds, against exact samples.

On the point clouds of a dataset (``OUT/data/p0`` of ``sbi-grasp calibrate``, or any dataset
of held-out scenes: only the point clouds are read), per scene: ``--truths`` exact p_0 draws as
truths and ``--samples`` samples of p_0, either by GeodesicHMC (``--chains`` chains,
``--warmup`` warm-up steps of ``--leapfrog-steps``, chains started at exact draws: what
``calibrate`` runs) or exact draws (``--exact``: the yardstick, what an exact sampler's curve
does). Prints, per seed, the signed area with its 95 % interval (bootstrap over scenes), the
levels where the diagonal leaves the pointwise and the simultaneous 95 % bands (bootstrap over
scenes) and the pointwise Clopper–Pearson band of as many independent truths (the ruler that
ignores that truths of a scene share its samples), the verdict of
:func:`diagnostics.calibrate.verdict`, then how often each band was left. ``--table`` adds the
coverage at every tenth level with both pointwise bands; ``--pool`` adds the curve of all seeds
together (scenes shared by the seeds are one group of the bootstrap). ``--out`` keeps each
seed's per-scene records (``<out>/<sampler>-seed<k>.json``), so a rerun resumes and reanalyses.
These are the control figures of "sbi-grasp calibrate" in BENCHMARKS.md.

    OMP_NUM_THREADS=1 python benchmarks/bench_calibrate_control.py DATA_DIR [--seeds 5,6,7]
        [--scenes N] [--warmup 50] [--leapfrog-steps 6] [--chains 32] [--samples 32]
        [--truths 16] [--exact] [--table] [--pool] [--out DIR]

Scenes for it (only the point clouds are used, so one grasp a scene suffices), e.g. 200 fresh
packed/test scenes::

    python -c "from sbi_grasp.data.generate import SimulationConfig as C, simulate; \\
        simulate(C(scenes=200, grasps_per_scene=1, seed=4242, split='test', \\
        objects='/work/shared/assets/vgn/packed', scenes_per_shard=8), 'runs/control200')"
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def _records(posts, seed: int, args, settings) -> list[dict]:
    from diagnostics.calibrate import _log_probs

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
        records.append({"scene": i, "control": {"log_prob_truth": lt, "log_prob_samples": ls}})
    return records


def _report(name: str, c: dict, levels: np.ndarray, table: bool) -> dict:
    from diagnostics.coverage import coverage_band

    cov = np.asarray(c["coverage"])
    inner = (levels > 0) & (levels < 1)
    cp_lo, cp_hi = coverage_band(cov, c["truths"])
    cp_out = levels[inner & ((levels < cp_lo) | (levels > cp_hi))]
    lo, hi = c["signed_area_interval"]
    v = c["verdict"]
    sim = c["simultaneous_band"]["diagonal_outside"]
    print(f"{name}: {c['truths']} truths in {c['scenes']} scenes, signed area "
          f"{c['signed_area']:+.4f} [{lo:+.4f}, {hi:+.4f}]; diagonal outside: bootstrap "
          f"pointwise at {len(c['diagonal_outside_band'])} levels, simultaneous at "
          f"{[round(x, 2) for x in sim]} (q = {c['simultaneous_band']['q']:.2f}), "
          f"Clopper-Pearson at {len(cp_out)}; calibrated {v['calibrated']}, "
          f"not overconfident {v['not_overconfident']}", flush=True)
    if table:
        bl, bh = np.asarray(c["band_low"]), np.asarray(c["band_high"])
        print("  level  coverage  bootstrap band     Clopper-Pearson    bootstrap/CP width")
        for k in np.flatnonzero(np.isclose((levels * 10) % 1, 0) & inner):
            ratio = (bh[k] - bl[k]) / (cp_hi[k] - cp_lo[k])
            print(f"  {levels[k]:.1f}    {cov[k]:.4f}    [{bl[k]:.4f}, {bh[k]:.4f}]   "
                  f"[{cp_lo[k]:.4f}, {cp_hi[k]:.4f}]   {ratio:.2f}")
    return {"pointwise": bool(c["diagonal_outside_band"]), "simultaneous": bool(sim),
            "clopper_pearson": bool(len(cp_out))}


def main() -> None:
    from diagnostics.calibrate import _curve, _load
    from inference.posterior import GraspPosterior
    from sbi_grasp.data.generate import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("--model", default="packed_6dof")
    ap.add_argument("--seeds", default="5,6,7")
    ap.add_argument("--scenes", type=int, default=None, help="the first N scenes (default all)")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--leapfrog-steps", type=int, default=6)
    ap.add_argument("--chains", type=int, default=32)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--truths", type=int, default=16)
    ap.add_argument("--exact", action="store_true", help="exact p_0 samples instead of HMC")
    ap.add_argument("--table", action="store_true", help="coverage at every tenth level")
    ap.add_argument("--pool", action="store_true", help="also the curve of all seeds together")
    ap.add_argument("--out", default=None, help="folder for per-seed records (resumable)")
    args = ap.parse_args()
    trained = _load(None, args.model)
    data = load_dataset(args.data_dir)
    points = data["points"][:args.scenes]
    posts = [GraspPosterior(p, trained.occupancy, [], model=trained.model) for p in points]
    settings = {"num_chains": args.chains, "warmup_steps": args.warmup,
                "num_steps": args.leapfrog_steps}
    levels = np.linspace(0, 1, 51)
    seeds = [int(s) for s in args.seeds.split(",")]
    name = "exact" if args.exact else "GeodesicHMC"
    tag = "exact" if args.exact else (f"hmc-c{args.chains}-w{args.warmup}-l{args.leapfrog_steps}")
    tag += f"-s{len(posts)}-t{args.truths}-m{args.samples}"
    out = None if args.out is None else Path(args.out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    areas, left, pooled = [], {"pointwise": 0, "simultaneous": 0, "clopper_pearson": 0}, []
    for seed in seeds:
        start = time.perf_counter()
        path = None if out is None else out / f"{tag}-seed{seed}.json"
        if path is not None and path.exists():
            records = json.loads(path.read_text())
        else:
            records = _records(posts, seed, args, settings)
            if path is not None:
                path.write_text(json.dumps(records))
        pooled += records
        c = _curve(records, "control", None, levels, 1000, seed)
        areas.append(c["signed_area"])
        for k, v in _report(f"seed {seed} ({time.perf_counter() - start:.0f} s)", c, levels,
                            args.table).items():
            left[k] += v
    sd = np.std(areas, ddof=1) if len(areas) > 1 else float("nan")
    print(f"{name}: area mean {np.mean(areas):+.4f}, sd {sd:.4f} over {len(seeds)} seeds; "
          f"diagonal outside the bootstrap pointwise band in {left['pointwise']} of "
          f"{len(seeds)}, the simultaneous band in {left['simultaneous']}, the Clopper-Pearson "
          f"band in {left['clopper_pearson']}")
    if args.pool and len(seeds) > 1:
        c = _curve(pooled, "control", None, levels, 1000, 0)
        _report(f"{name}, {len(seeds)} seeds pooled (scene = bootstrap group)", c, levels,
                args.table)


if __name__ == "__main__":
    main()
