"""How well the planning-time collision checks predict the simulator's outcome.

Packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS test split, else the embedded set),
a Dex-noise view, and two families of grasps: ``near-cloud`` (a cloud point + N(0, 1 cm),
uniform orientation; a hard mix, mostly collisions) and ``map`` (the 20 ranked candidates of the
6-DoF MAP planner, what the check sees in use; mostly successes). Every grasp is also executed
by the simulator; the tables count outcomes by prediction of each check: the observed cloud
alone, the occupancy network's completed shapes alone (the shipped 6-DoF model's network, or
``--model-dir``), and both; the times are those of checking 20 candidates, a planner's list.

    python benchmarks/bench_collision.py [--scenes 20] [--grasps 300] [--scenario packed]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

warnings.simplefilter("ignore")

#: Settings of the occupancy term compared: (threshold, inset in m, min_points).
VARIANTS = ((0.5, 0.0, 2), (0.7, 0.0, 2), (0.9, 0.0, 2), (0.5, 0.005, 2), (0.7, 0.005, 2),
            (0.9, 0.005, 2), (0.5, 0.005, 4), (0.5, 0.01, 2))


def _label(threshold: float, inset: float, min_points: int) -> str:
    return f"p >= {threshold}, inset {1000 * inset:.0f} mm, {min_points} points"


class _Memo:
    """The occupancy query of one scene, answering repeated queries from its last result."""

    def __init__(self, query) -> None:
        self.query, self.key, self.value = query, None, None

    def __call__(self, cloud: np.ndarray, queries: np.ndarray) -> np.ndarray:
        key = (queries.shape, hash(queries.tobytes()))
        if key != self.key:
            self.key, self.value = key, self.query(cloud, queries)
        return self.value


def main() -> None:
    from inference.pipeline import View, load_planner
    from sbi_grasp.collision import (
        OCCUPANCY_INSET,
        OCCUPANCY_POINTS,
        OCCUPANCY_THRESHOLD,
        cloud_collisions,
        hand_boxes,
        occupancy_collisions,
    )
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
    ap.add_argument("--scenario", choices=["packed", "pile"], default="packed")
    ap.add_argument("--model-dir", default=None, help="run or model folder of the network")
    args = ap.parse_args()
    import torch
    from bench_grasps import wilson_text as _wilson

    torch.set_num_threads(1)
    objects = object_set(None, "test")
    network = load_planner(args.model_dir or "packed_6dof", "map")
    intr = CameraIntrinsics()
    boxes = hand_boxes()
    default = (OCCUPANCY_THRESHOLD, OCCUPANCY_INSET, OCCUPANCY_POINTS)
    variants = (default, *(v for v in VARIANTS if v != default))
    checks = ["cloud"] + [f"occupancy ({_label(*v)})" for v in variants[:1]] + [
        f"cloud + occupancy ({_label(*v)})" for v in variants]
    families = ("near-cloud", "map")
    table = {(f, c): np.zeros((2, len(REASONS)), dtype=int) for f in families for c in checks}
    times = {"cloud": [], "occupancy": []}
    with World() as world:
        for i in range(args.scenes):
            rng = np.random.default_rng(10_000 + i)
            world.reset()
            scene = build_scene(world, objects, rng, n_objects=5, scenario=args.scenario)
            sim = GraspSimulator(world)
            T = sample_viewpoint(rng)
            P = point_cloud(DexNoise().apply(render_depth(world, intr, T), rng), intr.K, T, rng)
            x = P[rng.integers(0, len(P), args.grasps)] + rng.normal(0, 0.01, (args.grasps, 3))
            near = np.concatenate([np.clip(x, 0.001, 0.299), random_quat(args.grasps, rng)], 1)
            view = View(P, network.model)
            for family, h in (("near-cloud", near),
                              ("map", network.plan_cloud(P, rng).candidates)):
                flags = {"cloud": cloud_collisions(P, h, boxes)}
                query = _Memo(view.occupancy_probability)
                for v in sorted(variants, key=lambda v: v[1]):  # one query per inset
                    t, inset, n = v
                    occ = occupancy_collisions(query, P, h, boxes, threshold=t, inset=inset,
                                               min_points=n)
                    if v == variants[0]:
                        flags[f"occupancy ({_label(*v)})"] = occ
                    flags[f"cloud + occupancy ({_label(*v)})"] = occ | flags["cloud"]
                reasons = np.asarray(
                    sim.execute(h, scene.object_ids, **scene.grasp_dynamics()).reason)
                for name, hits in flags.items():
                    for k in range(len(REASONS)):
                        table[family, name][0, k] += int(((reasons == k) & ~hits).sum())
                        table[family, name][1, k] += int(((reasons == k) & hits).sum())
            t0 = time.perf_counter()
            cloud_collisions(P, near[:20], boxes)
            times["cloud"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            occupancy_collisions(view.occupancy_probability, P, near[:20], boxes)
            times["occupancy"].append(time.perf_counter() - t0)
            print(f"scene {i + 1}/{args.scenes} done", flush=True)
    print(f"{args.scenes} {args.scenario} scenes x {args.grasps} grasps; check of 20 candidates: "
          f"cloud {1e3 * np.median(times['cloud']):.1f} ms, occupancy "
          f"{1e3 * np.median(times['occupancy']):.0f} ms median (one thread)")
    coll = [REASONS.index("collision_pregrasp"), REASONS.index("collision_approach")]
    ok = REASONS.index("success")
    for family in families:
        t = table[family, "cloud"]
        n_coll, n_ok = t[:, coll].sum(), t[:, ok].sum()
        print(f"\n{family} grasps: {t.sum()}, simulated {n_coll} collisions, {n_ok} successes")
        print("| check | collisions caught | successes flagged | grasps flagged |")
        print("| --- | --- | --- | --- |")
        for name in checks:
            t = table[family, name]
            caught = t[1, coll].sum() / max(1, n_coll)
            lost = t[1, ok] / max(1, n_ok)
            print(f"| {name} | {100 * caught:.1f} % ({_wilson(t[1, coll].sum(), n_coll)}) "
                  f"| {100 * lost:.1f} % ({_wilson(t[1, ok], n_ok)}) "
                  f"| {100 * t[1].sum() / max(1, t.sum()):.1f} % |")
        cloud = table[family, "cloud"]
        both = table[family, f"cloud + occupancy ({_label(*default)})"]
        print(f"outcomes of the grasps each check lets through (cloud / cloud + occupancy "
              f"({_label(*default)})):")
        for k, name in enumerate(REASONS):
            print(f"  {name:<20} {cloud[0, k]:>6} {both[0, k]:>6}")


if __name__ == "__main__":
    main()
