"""Side by side: another version of ``sbi_grasp/nets/ratio.py`` against the working tree's.

Run ``git show REV:sbi_grasp/nets/ratio.py > /tmp/ratio_old.py`` and then
``python benchmarks/bench_ratio_ab.py --old /tmp/ratio_old.py --threads 1``. Both versions run in
one process with the same weights (the old module loads the new one's state dicts), alternating
old and new ``--rounds`` times, so that a busy machine slows both alike. Prints the median time
of each version and their ratio for: an ensemble of 5 on 1800 grasps (forward, and forward +
d/dh), ``BoundRatios`` of two rounds x 5 members (a MAP step: 20 grasps with d/dh; ranking 1800
grasps without), and a training step of one estimator (features, the head for S = 1 and 0,
backward; 1024 grasps). Default sizes, 6-DoF and 4-DoF, one scene of 2048 random points.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sbi_grasp.nets.ratio as new  # noqa: E402
from sbi_grasp.geometry import random_grasps  # noqa: E402
from sbi_grasp.nets.convonet import ConvOccupancyNet  # noqa: E402


def load_old(path: str):
    spec = importlib.util.spec_from_file_location("ratio_old", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["ratio_old"] = module
    spec.loader.exec_module(module)
    return module


def ensembles(mod, dof: int, seed: int, state=None):
    ens = mod.RatioEnsemble.from_config(
        mod.RatioEnsembleConfig(mod.RatioConfig(dof=dof), 5), seed=seed).eval()
    if state is not None:
        ens.load_state_dict(state)
    return ens.requires_grad_(False)


def cases(mod, dof, planes, h, h20, hb, state0, state1):
    e0, e1 = ensembles(mod, dof, 0, state0), ensembles(mod, dof, 10, state1)
    bound = mod.BoundRatios([e0, e1], planes)
    est = ensembles(mod, dof, 0, state0).members[0].requires_grad_(True)

    def forward():
        with torch.no_grad():
            e0(planes, h, validate=False)

    def forward_grad():
        hh = h.clone().requires_grad_()
        torch.autograd.grad(e0(planes, hh, validate=False).sum(), hh)

    def map_step():
        hh = h20.clone().requires_grad_()
        torch.autograd.grad(bound(hh, validate=False).sum(), hh)

    def rank():
        with torch.no_grad():
            bound(h, validate=False)

    def train_step():
        feats, _ = est.features(planes, hb, validate=False)
        ones, zeros = torch.ones(len(hb)), torch.zeros(len(hb))
        (est.head(feats, ones).sum() + est.head(feats, zeros).sum()).backward()

    return {"ensemble of 5, 1800 grasps, forward": (forward, 5),
            "ensemble of 5, 1800 grasps, forward + d/dh": (forward_grad, 5),
            "BoundRatios 2 x 5, 20 grasps, forward + d/dh (MAP step)": (map_step, 60),
            "BoundRatios 2 x 5, 1800 grasps, forward (ranking)": (rank, 5),
            "one estimator, 1024 grasps, training step": (train_step, 5)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="path of the other ratio.py")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=8, help="alternations of old and new")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    old = load_old(args.old)
    rng = np.random.default_rng(0)
    occ = ConvOccupancyNet(seed=0).eval()
    cloud = torch.tensor(rng.uniform(0.05, 0.25, (1, 2048, 3)), dtype=torch.float32)
    with torch.no_grad():
        planes = occ.encode(cloud)
    print("| measurement | old | new | new / old |")
    print("| --- | --- | --- | --- |")
    for dof in (6, 4):
        h = torch.tensor(random_grasps(1800, rng, dof, 0.02, 0.28), dtype=torch.float32)
        hb = torch.tensor(random_grasps(1024, rng, dof, 0.02, 0.28), dtype=torch.float32)
        state0 = ensembles(new, dof, 0).state_dict()
        state1 = ensembles(new, dof, 10).state_dict()
        versions = [cases(m, dof, planes, h, h[:20], hb, state0, state1) for m in (old, new)]
        for name in versions[0]:
            times: list[list[float]] = [[], []]
            for v in versions:
                v[name][0]()  # warm-up
            for _ in range(args.rounds):
                for i, v in enumerate(versions):
                    fn, reps = v[name]
                    for _ in range(reps):
                        t = time.perf_counter()
                        fn()
                        times[i].append(time.perf_counter() - t)
            a, b = (statistics.median(t) for t in times)
            print(f"| {dof}-DoF {name} | {1e3 * a:.2f} ms | {1e3 * b:.2f} ms | {b / a:.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
