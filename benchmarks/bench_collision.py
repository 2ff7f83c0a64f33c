"""How well the planning-time collision check predicts the simulator's outcome.

Packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS test split, else the embedded set),
a Dex-noise view, and grasps near the observed cloud (a cloud point + N(0, 1 cm), uniform
orientation) — a hard mix for the check. Every grasp is also executed by the simulator; the
table counts outcomes by prediction, and the time per 20 candidates is the planners' cost.

    python benchmarks/bench_collision.py [--scenes 20] [--grasps 300]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

warnings.simplefilter("ignore")


def main() -> None:
    from sbi_grasp.collision import cloud_collisions, hand_boxes
    from sbi_grasp.geometry import random_quat
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.gripper import REASONS, GraspSimulator
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--grasps", type=int, default=300)
    args = ap.parse_args()
    objects = object_set(None, "test")
    intr = CameraIntrinsics()
    boxes = hand_boxes()
    table = np.zeros((2, len(REASONS)), dtype=int)
    times = []
    with World() as world:
        for i in range(args.scenes):
            rng = np.random.default_rng(10_000 + i)
            world.reset()
            scene = build_scene(world, objects, rng, n_objects=5)
            sim = GraspSimulator(world)
            T = sample_viewpoint(rng)
            P = point_cloud(DexNoise().apply(render_depth(world, intr, T), rng), intr.K, T, rng)
            x = P[rng.integers(0, len(P), args.grasps)] + rng.normal(0, 0.01, (args.grasps, 3))
            h = np.concatenate([np.clip(x, 0.001, 0.299), random_quat(args.grasps, rng)], 1)
            hits = cloud_collisions(P, h, boxes)
            t0 = time.perf_counter()
            cloud_collisions(P, h[:20], boxes)
            times.append(time.perf_counter() - t0)
            reasons = np.asarray(sim.execute(h, scene.object_ids, **scene.grasp_dynamics()).reason)
            for k in range(len(REASONS)):
                table[0, k] += int(((reasons == k) & ~hits).sum())
                table[1, k] += int(((reasons == k) & hits).sum())
    print(f"{args.scenes} scenes x {args.grasps} grasps; check of 20 candidates: "
          f"{1e3 * np.median(times):.1f} ms median")
    print(f"{'simulated outcome':<20} {'predicted free':>15} {'predicted collision':>20}")
    for k, name in enumerate(REASONS):
        print(f"{name:<20} {table[0, k]:>15} {table[1, k]:>20}")
    coll = [REASONS.index("collision_pregrasp"), REASONS.index("collision_approach")]
    caught = table[1, coll].sum() / max(1, table[:, coll].sum())
    lost = table[1, REASONS.index("success")] / max(1, table[:, REASONS.index("success")].sum())
    print(f"collisions caught {100 * caught:.1f} %, successes flagged {100 * lost:.1f} %")


if __name__ == "__main__":
    main()
