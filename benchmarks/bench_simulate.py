"""Where the time of one training scene goes, stage by stage (median and share over scenes).

    python benchmarks/bench_simulate.py --objects <VGN pile/train> [--scenario packed|pile] \
        [--scenes 12] [--grasps 200] [--proposal uniform|topdown|p0|p1] [--model packed_6dof]

Stages, in the order :meth:`sbi_grasp.data.generate.SceneSimulator.simulate_scene` runs them
(split ``train``, the default preset's 2048 + 2048 occupancy queries and 200 grasps per scene):
scene sampling and settling (``build_scene``), viewpoint and rendering, depth noise, the point
cloud, occupancy labels, the proposal's draw of the grasps, and the grasp trials. ``p0`` and
``p1`` are the run proposals of the shipped ``--model`` (a run directory is assembled from its
networks; the default preset's chains), what rounds 0 and 1 of ``train`` draw from.

The grasps are executed as the generator does, in one ``GraspSimulator.execute`` call; the
simulator's per-grasp trial (its ``_grasp`` method, wrapped by a timer on this one instance) is
timed so that trial time can be attributed to how each grasp ends (``REASONS``); the rest of the
call (the state restores between trials, the candidate tests) is reported as overhead. For
comparison, ``--single`` also executes each grasp in a call of its own. The first
``--warmup`` scenes fill the mesh caches and are not counted.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

warnings.simplefilter("ignore")


def make_proposal(name: str, model: str, tmp: Path):
    """A built-in proposal, or ``p<t>``: the run proposal of the shipped ``model``'s rounds."""
    from sbi_grasp.data.proposals import proposal_from_name

    if name in ("uniform", "topdown"):
        return proposal_from_name(name)
    from inference.models_store import model_networks_to_run, shipped_model_dir
    from inference.snre import PRESETS, RunProposal, SNREConfig

    t = int(name[1:])
    model_networks_to_run(shipped_model_dir(model), tmp, t)
    return RunProposal(tmp, t, SNREConfig(**{**PRESETS["default"], "model": model}))


def _time_trials(gripper) -> list[tuple[int, float]]:
    """Wrap this gripper's per-grasp trial with a timer: a list of ``(reason, seconds)``."""
    trial = gripper._grasp
    record: list[tuple[int, float]] = []

    def timed(*a, **k):
        s = time.perf_counter()
        out = trial(*a, **k)
        record.append((int(out[0]), time.perf_counter() - s))
        return out

    gripper._grasp = timed
    return record


def main() -> None:
    from sbi_grasp.data.generate import SceneSimulator, SimulationConfig, scene_rng
    from sbi_grasp.perception import EmptyCloudError, occupancy_samples, point_cloud
    from sbi_grasp.sim.camera import render_depth, sample_viewpoint
    from sbi_grasp.sim.gripper import REASONS, GraspSimulator
    from sbi_grasp.sim.scene import build_scene

    parser = argparse.ArgumentParser()
    parser.add_argument("--objects", default=os.environ.get("SBI_GRASP_OBJECTS"))
    parser.add_argument("--scenario", default="packed", choices=["packed", "pile"])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--grasps", type=int, default=200)
    parser.add_argument("--proposal", default="uniform", choices=["uniform", "topdown", "p0",
                                                                   "p1", "p2"])
    parser.add_argument("--model", default="packed_6dof")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2,
                        help="first scenes, not counted (they fill the mesh caches)")
    parser.add_argument("--single", action="store_true",
                        help="also time one execute call per grasp")
    args = parser.parse_args()

    config = SimulationConfig(objects=args.objects, split="train", scenario=args.scenario,
                              grasps_per_scene=args.grasps, seed=args.seed)
    stages = ("build + settle", "viewpoint + render", "depth noise", "point cloud",
              "occupancy labels", "proposal", "grasps")
    rows, per_reason, single, overhead = [], {r: [] for r in REASONS}, [], []
    counts = np.zeros(len(REASONS), int)
    with tempfile.TemporaryDirectory() as tmp:
        proposal = make_proposal(args.proposal, args.model, Path(tmp) / "run")
        sim = SceneSimulator(config, proposal)
        world = sim.world
        try:
            for i in range(args.scenes + args.warmup):
                for attempt in range(20):
                    rng = scene_rng(config.seed, i, attempt)
                    t0 = time.perf_counter()
                    world.reset()
                    scene = build_scene(world, sim.objects, rng, scenario=config.scenario,
                                        friction_prior=config.friction_prior)
                    t1 = time.perf_counter()
                    T = sample_viewpoint(rng)
                    depth = render_depth(world, sim.intrinsics, T)
                    t2 = time.perf_counter()
                    depth = sim.noise.apply(depth, np.random.default_rng(scene.latent.noise_seed))
                    t3 = time.perf_counter()
                    try:
                        points = point_cloud(depth, sim.intrinsics.K, T, rng=rng)
                    except EmptyCloudError:
                        continue
                    t4 = time.perf_counter()
                    break
                occupancy_samples(scene.posed_meshes(), rng, num_uniform=2048,
                                  num_surface=2048)
                t5 = time.perf_counter()
                grasps = np.asarray(proposal.sample(points, args.grasps, rng), np.float64)
                t6 = time.perf_counter()
                gripper = GraspSimulator(world)
                dyn = scene.grasp_dynamics()
                trials = _time_trials(gripper)
                gripper.execute(grasps, scene.object_ids, **dyn)
                t7 = time.perf_counter()
                trials = list(trials)
                if args.single:
                    for h in grasps:
                        gripper.execute(h[None], scene.object_ids, **dyn)
                t8 = time.perf_counter()
                if i < args.warmup:
                    continue
                rows.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t7 - t6))
                single.append(t8 - t7)
                overhead.append((t7 - t6) - sum(dt for _, dt in trials))
                for r, dt in trials:
                    per_reason[REASONS[r]].append(dt)
                    counts[r] += 1
        finally:
            sim.close()

    rows = np.array(rows)
    total = rows.sum(1)
    print(f"objects {sim.objects.name} ({len(sim.objects.objects)}), scenario {args.scenario}, "
          f"proposal {args.proposal}, {args.grasps} grasps per scene, {len(rows)} scenes")
    print("| stage | median per scene | share of the total |")
    print("|---|---|---|")
    for k, name in enumerate(stages):
        print(f"| {name} | {1e3 * np.median(rows[:, k]):.0f} ms | "
              f"{100 * rows[:, k].sum() / total.sum():.1f} % |")
    print(f"| total | {1e3 * np.median(total):.0f} ms | 100 % |")
    print(f"| (of the grasps: restores and candidate tests between trials) | "
          f"{1e3 * np.median(overhead):.0f} ms | {100 * sum(overhead) / total.sum():.1f} % |")
    if args.single:
        print(f"| (grasps, one execute call per grasp) | {1e3 * np.median(single):.0f} ms | |")
    n = counts.sum()
    print("| outcome | grasps | median per grasp | mean per grasp | share of grasp time |")
    print("|---|---|---|---|---|")
    grasp_time = rows[:, 6].sum()
    for r in REASONS:
        v = per_reason[r]
        if v:
            print(f"| {r} | {len(v)} ({100 * len(v) / n:.1f} %) | {1e3 * np.median(v):.1f} ms | "
                  f"{1e3 * np.mean(v):.1f} ms | {100 * sum(v) / grasp_time:.1f} % |")
    fixed = rows[:, :6].sum(1)
    per_grasp = rows[:, 6] / args.grasps
    print(f"per scene: fixed cost {1e3 * np.median(fixed):.0f} ms, per grasp "
          f"{1e3 * np.median(per_grasp):.2f} ms; a scene's fixed cost equals "
          f"{np.median(fixed / per_grasp):.0f} grasps")


if __name__ == "__main__":
    main()
