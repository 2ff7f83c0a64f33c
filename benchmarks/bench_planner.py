"""Planning time per grasp with the shipped models: MAP (1800 candidates, top 20, 100 steps).

Point clouds come from packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS, test split,
or the embedded set). Prints the median over scenes for 1 and 2 torch threads.

With ``--compare`` (one thread), every plan is made twice, alternating, for a side-by-side
ratio: once with ``BoundRatios`` differentiated by autograd through its grouped-convolution
forward (the path before its hand-written gradient), once as shipped (windows resampled at the
convolution taps, matrix-product convolutions, hand-written gradient). ``--model-dir`` adds a
trained model (an SNRE run directory or a model folder) as one more row, e.g. an earlier
architecture.

    python benchmarks/bench_planner.py [--scenes 5] [--compare] [--model-dir DIR]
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


def _grouped_autograd(self, h3, S3):
    """``BoundRatios._chunk`` as it was: the grouped-convolution forward under autograd."""
    return self._evaluate(h3, S3)


def compare(pcs, model_dir: str | None) -> None:
    from inference.models_store import load_trained
    from sbi_grasp.nets.ratio import BoundRatios

    torch.set_num_threads(1)
    models = {name: load_trained(None, model=name)
              for name in ("packed_6dof", "packed_6dof_topdown", "topdown_4dof")}
    if model_dir is not None:
        models[model_dir] = load_trained(model_dir)
    shipped = BoundRatios._chunk
    print(f"{'model':<28} {'autograd s':>11} {'shipped s':>10} {'median ratio':>13}")
    for name, trained in models.items():
        trained.posterior(pcs[0]).map(seed=0)  # warm-up
        times = {"autograd": [], "shipped": []}
        for i, P in enumerate(pcs):
            for mode in times:
                BoundRatios._chunk = _grouped_autograd if mode == "autograd" else shipped
                try:
                    post = trained.posterior(P)
                    t0 = time.perf_counter()
                    post.map(seed=i)
                    times[mode].append(time.perf_counter() - t0)
                finally:
                    BoundRatios._chunk = shipped
        a, b = np.array(times["autograd"]), np.array(times["shipped"])
        print(f"{name:<28} {np.median(a):11.3f} {np.median(b):10.3f} {np.median(a / b):13.2f}")


def main() -> None:
    from inference.models_store import load_trained

    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--compare", action="store_true")
    parser.add_argument("--model-dir", default=None)
    args = parser.parse_args()
    pcs = clouds(args.scenes)
    if args.compare:
        compare(pcs, args.model_dir)
        return
    print(f"{'model':<28} {'threads':>7} {'MAP median s':>13} {'min':>6} {'max':>6}")
    models = {name: load_trained(None, model=name)
              for name in ("packed_6dof", "packed_6dof_topdown", "topdown_4dof")}
    if args.model_dir is not None:
        models[args.model_dir] = load_trained(args.model_dir)
    for name, trained in models.items():
        for threads in (1, 2):
            torch.set_num_threads(threads)
            times = []
            for i, P in enumerate(pcs):
                t0 = time.perf_counter()
                trained.posterior(P).map(seed=i)
                times.append(time.perf_counter() - t0)
            print(f"{name:<28} {threads:>7} {np.median(times):13.3f} {min(times):6.3f} "
                  f"{max(times):6.3f}")


if __name__ == "__main__":
    main()
