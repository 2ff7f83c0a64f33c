"""Planning time per grasp with the shipped models: MAP (1800 candidates, top 20, 100 steps).

Point clouds come from packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS, test split,
or the embedded set). Prints the median over scenes for 1 and 2 torch threads. With
``--compare``, one thread only, and every plan is also made with each round's ensemble evaluated
on its own (the path before ``BoundRatios``), alternating, for a side-by-side ratio.

    python benchmarks/bench_planner.py [--scenes 5] [--compare]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

warnings.simplefilter("ignore")


def clouds(n: int) -> list[np.ndarray]:
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    out = []
    objects = object_set(None, "test")
    intr = CameraIntrinsics()
    with World() as world:
        for i in range(n):
            rng = np.random.default_rng(1000 + i)
            build_scene(world, objects, rng, n_objects=5)
            T = sample_viewpoint(rng)
            depth = DexNoise().apply(render_depth(world, intr, T), rng)
            out.append(point_cloud(depth, intr.K, T, rng))
    return out


def separate_ensembles(post) -> None:
    """Make ``post`` evaluate each round's ensemble on its own (no ``BoundRatios``)."""
    def one(ensemble):
        def log_ratio(h, s):
            flat = h.reshape(-1, h.shape[-1])
            out = ensemble(post.planes, flat, s.reshape(-1).expand(len(flat)), validate=False)
            return out.reshape(h.shape[:-1])
        return log_ratio
    post._ratio_fns = lambda: [one(e) for e in post.ratios]


def compare(pcs) -> None:
    from inference.models_store import load_trained

    torch.set_num_threads(1)
    print(f"{'model':<22} {'separate s':>11} {'bound s':>8} {'median ratio':>13}")
    for name in ("packed_6dof", "packed_6dof_topdown", "topdown_4dof"):
        trained = load_trained(None, model=name)
        trained.posterior(pcs[0]).map(seed=0)  # warm-up
        times = {"separate": [], "bound": []}
        for i, P in enumerate(pcs):
            for mode in times:
                post = trained.posterior(P)
                if mode == "separate":
                    separate_ensembles(post)
                t0 = time.perf_counter()
                post.map(seed=i)
                times[mode].append(time.perf_counter() - t0)
        a, b = np.array(times["separate"]), np.array(times["bound"])
        print(f"{name:<22} {np.median(a):11.3f} {np.median(b):8.3f} {np.median(a / b):13.2f}")


def main() -> None:
    from inference.models_store import load_trained

    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--compare", action="store_true")
    args = parser.parse_args()
    pcs = clouds(args.scenes)
    if args.compare:
        compare(pcs)
        return
    print(f"{'model':<22} {'threads':>7} {'MAP median s':>13} {'min':>6} {'max':>6}")
    for name in ("packed_6dof", "packed_6dof_topdown", "topdown_4dof"):
        trained = load_trained(None, model=name)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            times = []
            for i, P in enumerate(pcs):
                t0 = time.perf_counter()
                trained.posterior(P).map(seed=i)
                times.append(time.perf_counter() - t0)
            print(f"{name:<22} {threads:>7} {np.median(times):13.3f} {min(times):6.3f} "
                  f"{max(times):6.3f}")


if __name__ == "__main__":
    main()
