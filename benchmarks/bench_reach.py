"""Reachability of random grasps on a packed scene: IK and path-planning time, share reachable.

Run: ``.venv/bin/python benchmarks/bench_reach.py [--grasps 50] [--seed 0]``. Builds one packed
scene (VGN's packed/test set, 5 objects requested), renders one noisy depth view, makes the
point cloud P, loads the default Panda into its own collision world with P, and for random
top-down grasps (x a random point of P, exact top-down approach, uniform yaw) and random 6-DoF
grasps (x a random point of P, q uniform on S³) runs IK (8 restarts, both hand twins), the
Cartesian approach from the 5 cm pregrasp and the home → pregrasp RRT-Connect (2 s limit).
Prints medians over the grasps that reached each stage (single thread).
"""

from __future__ import annotations

import argparse
import collections
import math

import numpy as np
import torch

from sbi_grasp.geometry import random_quat, yaw_to_quat
from sbi_grasp.perception import point_cloud
from sbi_grasp.reach.arm import ArmWorld, panda_arm
from sbi_grasp.reach.planner import grasp_motion
from sbi_grasp.sim.assets import object_set
from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
from sbi_grasp.sim.scene import build_scene
from sbi_grasp.sim.world import World


def _grasps(points: np.ndarray, n: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    x = points[rng.integers(len(points), size=n)].astype(float)
    if kind == "top-down":
        theta = rng.uniform(0, 2 * math.pi, n)
        q = yaw_to_quat(np.stack([np.cos(theta), np.sin(theta)], -1))
    else:
        q = random_quat(n, rng)
    return np.concatenate([x, q], -1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--grasps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--path-timeout", type=float, default=2.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    with World() as world:
        scene = build_scene(world, object_set(None, split="test"), rng, n_objects=5)
        intr = CameraIntrinsics()
        T_world_cam = sample_viewpoint(rng)
        depth = DexNoise().apply(render_depth(world, intr, T_world_cam), rng)
        points = point_cloud(depth, intr.K, T_world_cam, rng)
    print(f"scene: {scene.latent.n_objects} objects placed; cloud {len(points)} points")
    rows = []
    with ArmWorld(panda_arm()) as aw:
        aw.set_points(points)
        print(f"arm world: {len(aw.cloud_centres)} cloud spheres (1 cm voxels)")
        for kind in ("top-down", "6-DoF"):
            ik_t, path_t, ik_ok, reach = [], [], 0, 0
            reasons: collections.Counter[str] = collections.Counter()
            for h in _grasps(points, args.grasps, kind, rng):
                m = grasp_motion(aw, h, seed=rng, path_timeout=args.path_timeout)
                ik_t.append(m.ik_seconds)
                if m.q_grasp is not None:
                    ik_ok += 1
                    path_t.append(m.path_seconds)
                reach += m.reachable
                reasons[m.reason] += 1
            rows.append((kind, args.grasps, ik_ok / args.grasps, reach / args.grasps,
                         1e3 * float(np.median(ik_t)),
                         1e3 * float(np.median(path_t)) if path_t else float("nan"),
                         1e3 * float(np.max(path_t)) if path_t else float("nan"),
                         dict(reasons.most_common())))
    print()
    print("| grasps | n | IK verified | reachable (IK + approach + path) | IK ms (median) "
          "| approach + path ms (median / max) | outcomes |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for kind, n, ik, reach, ik_ms, path_ms, path_max, reasons in rows:
        print(f"| {kind} | {n} | {ik:.0%} | {reach:.0%} | {ik_ms:.1f} | {path_ms:.1f} / "
              f"{path_max:.0f} | {reasons} |")


if __name__ == "__main__":
    main()
