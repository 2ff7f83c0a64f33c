"""Speed of the observation pipeline: depth rendering, noise, point cloud, occupancy labels.

Run: ``.venv/bin/python benchmarks/bench_perception.py [--repeats 5]``. Prints the median and
the spread of each stage over the repeats (single thread).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import pybullet
import torch
import trimesh

from sbi_grasp.perception import occupancy_labels, occupancy_samples, point_cloud
from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
from sbi_grasp.sim.world import World


def _box(p, half, pos, yaw=0.0) -> int:
    col = p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
    vis = p.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half))
    return p.createMultiBody(0.0, col, vis, basePosition=list(pos),
                             baseOrientation=pybullet.getQuaternionFromEuler((0, 0, yaw)))


def _meshes() -> list[trimesh.Trimesh]:
    """Five watertight object-sized meshes in the workspace (1280 to 2560 faces)."""
    out = []
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.035)
    sphere.apply_translation([0.08, 0.08, 0.085])
    out.append(sphere)
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=640)
    cyl.apply_translation([0.22, 0.08, 0.11])
    out.append(cyl)
    capsule = trimesh.creation.capsule(height=0.08, radius=0.025, count=[32, 32])
    capsule.apply_translation([0.15, 0.15, 0.1])
    out.append(capsule)
    for centre in ([0.08, 0.22, 0.1], [0.22, 0.22, 0.09]):
        blob = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
        blob.apply_scale([1.3, 0.8, 1.5])
        blob.apply_translation(centre)
        out.append(blob)
    return out


def _time(fn: Callable[[], object], repeats: int) -> tuple[float, float, float]:
    fn()  # warm-up
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return statistics.median(runs), min(runs), max(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    intr = CameraIntrinsics()
    rows = []
    with World() as world:
        _box(world.p, (0.5, 0.5, 0.025), (0.15, 0.15, 0.025))
        for i, (x, y) in enumerate([(0.08, 0.1), (0.2, 0.1), (0.15, 0.2), (0.1, 0.22),
                                    (0.22, 0.2)]):
            _box(world.p, (0.02 + 0.005 * i, 0.03, 0.04), (x, y, 0.09), yaw=0.4 * i)
        T = sample_viewpoint(rng)
        rows.append(("render_depth 640x480 (TinyRenderer)",
                     _time(lambda: render_depth(world, intr, T), args.repeats)))
        rows.append(("render_depth + segmentation",
                     _time(lambda: render_depth(world, intr, T, return_segmentation=True),
                           args.repeats)))
        depth = render_depth(world, intr, T)
    noise = DexNoise(gp_prob=1.0)
    rows.append(("DexNoise.apply (field applied)",
                 _time(lambda: noise.apply(depth, rng), args.repeats)))
    rows.append(("point_cloud (back-project, segment, 2048)",
                 _time(lambda: point_cloud(depth, intr.K, T, rng), args.repeats)))
    meshes = _meshes()
    pts = rng.uniform(0.0, 0.3, (100_000, 3))
    rows.append(("occupancy_labels 100k pts x 5 meshes",
                 _time(lambda: occupancy_labels(meshes, pts), args.repeats)))
    rows.append(("occupancy_samples 50k + 50k",
                 _time(lambda: occupancy_samples(meshes, rng, num_uniform=50_000,
                                                 num_surface=50_000), args.repeats)))
    soup = [trimesh.Trimesh(m.triangles.reshape(-1, 3), np.arange(3 * len(m.faces)).reshape(-1, 3),
                            process=False) for m in meshes]
    few = pts[:10_000]
    rows.append(("occupancy_labels 10k pts x 5 non-watertight (winding)",
                 _time(lambda: occupancy_labels(soup, few), max(1, args.repeats // 2))))
    width = max(len(name) for name, _ in rows)
    print(f"{'stage':<{width}}  median ms   min ms   max ms   (n = {args.repeats})")
    for name, (med, lo, hi) in rows:
        print(f"{name:<{width}}  {1e3 * med:9.1f} {1e3 * lo:8.1f} {1e3 * hi:8.1f}")


if __name__ == "__main__":
    main()
