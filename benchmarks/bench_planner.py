"""Planning time per grasp with the shipped models: MAP (1800 candidates, top 20, 100 steps).

Point clouds come from packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS, test split,
or the embedded set). Prints the median over scenes (encoding included) for 1 and 2 torch
threads. With ``--compare DIR`` (one thread), every scene is planned with the shipped 6-DoF
model and with the trained model in ``DIR`` (an SNRE run directory or a model folder, e.g. an
earlier architecture), alternating, for a side-by-side ratio.

    python benchmarks/bench_planner.py [--scenes 5] [--compare DIR]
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


def compare(pcs, baseline_dir: str) -> None:
    from inference.models_store import load_trained

    torch.set_num_threads(1)
    models = {"shipped packed_6dof": load_trained(None, model="packed_6dof"),
              baseline_dir: load_trained(baseline_dir)}
    for trained in models.values():
        trained.posterior(pcs[0]).map(seed=0)  # warm-up
    times = {name: [] for name in models}
    for i, P in enumerate(pcs):
        for name, trained in models.items():
            t0 = time.perf_counter()
            trained.posterior(P).map(seed=i)
            times[name].append(time.perf_counter() - t0)
    base = np.array(times[baseline_dir])
    print(f"{'model':<28} {'MAP median s':>13} {'min':>6} {'max':>6} {'baseline / this':>16}")
    for name, t in times.items():
        t = np.array(t)
        print(f"{name:<28} {np.median(t):13.3f} {t.min():6.3f} {t.max():6.3f} "
              f"{np.median(base / t):16.2f}")


def main() -> None:
    from inference.models_store import load_trained

    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--compare", metavar="DIR", default=None,
                        help="plan side by side with the trained model in DIR")
    args = parser.parse_args()
    pcs = clouds(args.scenes)
    if args.compare is not None:
        compare(pcs, args.compare)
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
