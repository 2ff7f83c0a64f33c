"""Grasps per pass of the ratio networks: the chunk sizes of ``BoundRatios`` and ``RatioEnsemble``.

Run ``python benchmarks/bench_chunks.py --threads 1``. With the shipped two-round 6-DoF model
(``packed_6dof``) on one encoded cloud, prints the median time to rank 1800 candidates
(``BoundRatios``, no gradient; the MAP's ranking) and to evaluate one ensemble on them
(``RatioEnsemble``), for several values of ``chunk_size``. Timings are medians over
``--repeats`` runs, the chunk sizes interleaved.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.models_store import load_trained  # noqa: E402
from sbi_grasp.geometry import random_grasps  # noqa: E402
from sbi_grasp.nets.ratio import BoundRatios  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--candidates", type=int, default=1800)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    trained = load_trained(None, model="packed_6dof")
    cloud = torch.tensor(rng.uniform([0.1, 0.1, 0.05], [0.2, 0.2, 0.12], (2048, 3)),
                         dtype=torch.float32)
    with torch.no_grad():
        planes = trained.occupancy.eval().encode(cloud)
    ensembles = [e.eval().requires_grad_(False) for e in trained.ratios]
    h = torch.tensor(random_grasps(args.candidates, rng, 6, 0.02, 0.28), dtype=torch.float32)
    bound_sizes, ens_sizes = (16, 32, 64, 128, 512, args.candidates), (128, 512, args.candidates)
    bounds = {c: BoundRatios(ensembles, planes, chunk_size=c) for c in bound_sizes}
    times: dict[str, list[float]] = {}
    with torch.no_grad():
        for _ in range(args.repeats + 1):  # the first round warms up and is dropped
            for c in bound_sizes:
                t = time.perf_counter()
                bounds[c](h, validate=False)
                times.setdefault(f"BoundRatios, 2 rounds x 5 members, chunk {c}", []).append(
                    time.perf_counter() - t)
            for c in ens_sizes:
                ensembles[0].chunk_size = c
                t = time.perf_counter()
                ensembles[0](planes, h, validate=False)
                times.setdefault(f"RatioEnsemble, 5 members, chunk {c}", []).append(
                    time.perf_counter() - t)
    print(f"| {args.candidates} candidates, {torch.get_num_threads()} thread(s) | median |")
    print("| --- | --- |")
    for name, ts in times.items():
        print(f"| {name} | {1e3 * statistics.median(ts[1:]):.1f} ms |")


if __name__ == "__main__":
    main()
