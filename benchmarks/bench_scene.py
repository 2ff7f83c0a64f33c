"""Cost of a new observed scene: build + settle, render, noise, point cloud (median of N).

    python benchmarks/bench_scene.py [--scenes 20]     ($SBI_GRASP_OBJECTS picks the set)
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

warnings.simplefilter("ignore")


def main() -> None:
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=20)
    args = parser.parse_args()
    objects = object_set(None, "train")
    intr = CameraIntrinsics()
    rows = []
    with World() as world:
        for i in range(args.scenes + 5):
            rng = np.random.default_rng(i)
            t0 = time.perf_counter()
            build_scene(world, objects, rng, n_objects=5)
            t1 = time.perf_counter()
            T = sample_viewpoint(rng)
            depth = render_depth(world, intr, T)
            t2 = time.perf_counter()
            depth = DexNoise().apply(depth, rng)
            t3 = time.perf_counter()
            point_cloud(depth, intr.K, T, rng)
            t4 = time.perf_counter()
            if i >= 5:  # the first scenes fill the mesh cache
                rows.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0))
    med = np.median(np.array(rows), axis=0) * 1e3
    print(f"objects: {objects.name}; median of {args.scenes} scenes, ms")
    for name, v in zip(("build + settle", "render", "noise", "point cloud", "total"), med,
                       strict=True):
        print(f"{name:<16} {v:8.1f}")


if __name__ == "__main__":
    main()
