"""Grasp-execution speed: full trials against raw physics steps, and the uniform proposal's mix.

Run: ``.venv/bin/python benchmarks/bench_grasps.py [--grasps 2000] [--seed 0] [--outcomes N]``.

Two measurements per hand (the shipped box hand, and VGN's Panda hand when
``/work/shared/assets/vgn/panda/hand.urdf`` exists):

* full trials: top-down grasps centred on each object's top, which reach the lift. The wall time
  of :meth:`GraspSimulator.execute` is compared with the time spent inside its own
  ``stepSimulation`` calls (target: ratio <= 1.2).
* uniform mix: x uniform in the workspace, q uniform on S³, on a settled scene of a few boxes
  and cylinders (target: >= 40 grasps/s on one core).

``--outcomes`` instead compares what the hand does to grasp outcomes, paired: the same packed
scenes (``build_scene``, 5 objects of ``$SBI_GRASP_OBJECTS``'s test split, else the embedded
set; a Dex-noise view) and the same grasps — the 20 ranked candidates of the shipped 6-DoF MAP
planner and the top-down heuristic's candidates — executed by each hand (``--hand NAME=URDF``,
repeatable; the first is the reference of the paired differences). Reports each hand's success
rate with a 95 % Wilson interval, the outcome mix, and, against the reference, the grasps whose
outcome changed (success gained / lost) and the share of identical outcomes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE, random_quat
from sbi_grasp.sim.gripper import GraspSimulator, panda_hand
from sbi_grasp.sim.world import World

VGN_HAND = Path("/work/shared/assets/vgn/panda/hand.urdf")
VGN_OBJECTS = Path("/work/shared/assets/vgn/packed/train")
PHYSICS = dict(finger_force=20.0, lateral_friction=1.5, spinning_friction=0.003)


def build_scene(world: World, rng: np.random.Generator, n_objects: int = 5,
                meshes: list[Path] | None = None) -> list[int]:
    """A table (top at z = 0.05) and ``n_objects`` objects at random spots, settled.

    The objects are boxes/cylinders, or, with ``meshes``, URDFs drawn from that list.
    """
    p = world.p
    table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.025])
    p.createMultiBody(0.0, table, basePosition=[0.15, 0.15, TABLE_HEIGHT - 0.025])
    objects, centres = [], []
    for _ in range(1000):
        if len(objects) == n_objects:
            break
        xy = rng.uniform(0.05, WORKSPACE_SIZE - 0.05, 2)
        if any(np.linalg.norm(xy - c) < 0.075 for c in centres):
            continue
        height = rng.uniform(0.04, 0.12)
        if meshes:
            urdf = meshes[rng.integers(len(meshes))]
            yaw = rng.uniform(0, 2 * np.pi)
            body = world.load_urdf(urdf, [*xy, TABLE_HEIGHT + 0.06],
                                   [0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
            world.step(60)
            objects.append(body)
            centres.append(xy)
            continue
        if rng.random() < 0.5:
            half = [rng.uniform(0.015, 0.035), rng.uniform(0.015, 0.035), height / 2]
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        else:
            shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=rng.uniform(0.015, 0.035),
                                           height=height)
        yaw = rng.uniform(0, 2 * np.pi)
        body = p.createMultiBody(0.1, shape, basePosition=[*xy, TABLE_HEIGHT + height / 2 + 1e-3],
                                 baseOrientation=[0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
        p.changeDynamics(body, -1, lateralFriction=1.0, spinningFriction=0.0)
        objects.append(body)
        centres.append(xy)
    world.step(240)
    return objects


def top_down_grasps(world: World, objects: list[int], hand_depth: float) -> np.ndarray:
    """One top-down grasp per object, TCP ``hand_depth`` below the object's top."""
    rows = []
    for b in objects:
        lo, hi = (np.asarray(v) for v in world.p.getAABB(b))
        centre = (lo + hi) / 2
        rows.append([centre[0], centre[1], hi[2] - hand_depth, 1.0, 0.0, 0.0, 0.0])
    return np.array(rows)


def bench_hand(name: str, hand_path: Path | None, n_uniform: int, seed: int,
               meshes: list[Path] | None) -> list[str]:
    rng = np.random.default_rng(seed)
    lines = []
    with World() as world:
        objects = build_scene(world, rng, meshes=meshes)
        sim = GraspSimulator(world, panda_hand(hand_path))

        # Full trials: top-down grasps on each object; time again only those reaching the lift.
        h = top_down_grasps(world, objects, 0.02)
        first = sim.execute(h, objects, **PHYSICS)
        full_steps = round(sim.protocol.close_time / world.dt) + round(
            sim.protocol.lift_time / world.dt)
        h = np.repeat(h[first.steps == full_steps], 8, axis=0)
        if len(h) == 0:
            raise RuntimeError("no top-down grasp reached the lift on this scene")
        sim.physics_steps, sim.physics_seconds = 0, 0.0
        t0 = time.perf_counter()
        out = sim.execute(h, objects, **PHYSICS)
        wall = time.perf_counter() - t0
        lines.append(
            f"| {name} | full trials (top-down, reach the lift) | {len(h)} "
            f"({int(out.success.sum())} succeed) "
            f"| {wall / len(h) * 1e3:.1f} ms/trial | {full_steps} steps/trial, "
            f"{sim.physics_seconds / sim.physics_steps * 1e3:.3f} ms/step | "
            f"ratio wall/steps = {wall / sim.physics_seconds:.3f} |")

        # Uniform proposal.
        x = rng.uniform(0, WORKSPACE_SIZE, (n_uniform, 3))
        q = random_quat(n_uniform, rng)
        sim.physics_steps, sim.physics_seconds = 0, 0.0
        t0 = time.perf_counter()
        out = sim.execute(np.concatenate([x, q], 1), objects, **PHYSICS)
        wall = time.perf_counter() - t0
        mix = ", ".join(f"{r} {c / n_uniform:.1%}" for r, c in out.counts().items())
        ran = (out.steps > 0).mean()
        kin = out.steps == 0
        kin_ms = "n/a"
        if kin.any():
            # Time of the kinematically decided grasps alone.
            t1 = time.perf_counter()
            sim.execute(np.concatenate([x, q], 1)[kin], objects, **PHYSICS)
            kin_ms = f"{(time.perf_counter() - t1) / kin.sum() * 1e3:.2f} ms"
        lines.append(
            f"| {name} | uniform x × uniform S³ | {n_uniform} | {n_uniform / wall:.0f} grasps/s "
            f"| physics in {ran:.1%} of grasps, kinematic-only grasp {kin_ms} | {mix} |")
    return lines


def wilson_text(k: int, n: int, z: float = 1.96) -> str:
    """95 % Wilson interval of k successes in n, in percent."""
    if n == 0:
        return "n/a"
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return f"{100 * (centre - half):.1f}–{100 * (centre + half):.1f} %"


def outcomes(hands: list[tuple[str, Path | None]], scenes: int, seed: int) -> None:
    """Paired outcomes of the same grasps on the same scenes with each hand (module notes)."""
    from inference.pipeline import load_planner
    from sbi_grasp.heuristic import top_down_candidates
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.gripper import REASONS
    from sbi_grasp.sim.scene import Scene, build_scene

    objects = object_set(None, "test")
    planner = load_planner("packed_6dof", "map")
    intr = CameraIntrinsics()
    reasons = {name: [] for name, _ in hands}
    families = []
    with World() as world:
        for i in range(scenes):
            rng = np.random.default_rng([seed, i])
            scene = build_scene(world, objects, rng, n_objects=5)
            T = sample_viewpoint(rng)
            P = point_cloud(DexNoise().apply(render_depth(world, intr, T), rng), intr.K, T, rng)
            grasps = {"map": planner.plan_cloud(P, rng).candidates,
                      "heuristic": top_down_candidates(P)}
            for name, path in hands:
                scene = Scene.from_latent(world, scene.latent)
                sim = GraspSimulator(world, panda_hand(path))
                for h in grasps.values():
                    if len(h):
                        reasons[name].append(np.asarray(sim.execute(
                            h, scene.object_ids, **scene.grasp_dynamics()).reason))
            families += [f for f, h in grasps.items() for _ in range(len(h))]
            print(f"scene {i + 1}/{scenes}: {sum(len(h) for h in grasps.values())} grasps",
                  flush=True)
    families = np.asarray(families)
    codes = {name: np.concatenate(r) for name, r in reasons.items()}
    ref_name = hands[0][0]
    ok = REASONS.index("success")
    for family in ("map", "heuristic", "all"):
        mask = families == family if family != "all" else np.ones(len(families), bool)
        n = int(mask.sum())
        print(f"\n{family} grasps: {n} on {scenes} scenes")
        print("| hand | success | outcome mix | vs " + ref_name + ": gained / lost | same |")
        print("| --- | --- | --- | --- | --- |")
        ref = codes[ref_name][mask]
        for name, _ in hands:
            c = codes[name][mask]
            k = int((c == ok).sum())
            mix = ", ".join(f"{r} {int((c == j).sum())}" for j, r in enumerate(REASONS)
                            if (c == j).any())
            gained = int(((c == ok) & (ref != ok)).sum())
            lost = int(((c != ok) & (ref == ok)).sum())
            print(f"| {name} | {100 * k / n:.1f} % ({wilson_text(k, n)}) | {mix} "
                  f"| {gained} / {lost} | {100 * (c == ref).mean():.1f} % |")
        names = [name for name, _ in hands]
        print("identical outcomes, every pair: " + "; ".join(
            f"{a} / {b} {100 * (codes[a][mask] == codes[b][mask]).mean():.1f} %"
            for i, a in enumerate(names) for b in names[i + 1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grasps", type=int, default=2000, help="uniform-proposal grasps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--vgn-objects", action="store_true",
                        help=f"scene of VGN packed/train meshes from {VGN_OBJECTS}")
    parser.add_argument("--hand", action="append", default=[], metavar="NAME=URDF",
                        help="use this hand instead of the default ones (repeatable)")
    parser.add_argument("--outcomes", type=int, default=0, metavar="SCENES",
                        help="compare the hands' grasp outcomes on this many packed scenes")
    args = parser.parse_args()
    meshes = None
    if args.vgn_objects:
        meshes = sorted(VGN_OBJECTS.glob("*.urdf"))
        if not meshes:
            raise SystemExit(f"no URDFs under {VGN_OBJECTS}")
    torch.set_num_threads(1)
    hands = [("shipped box hand", None)]
    if VGN_HAND.is_file():
        hands.append(("VGN Panda hand", VGN_HAND))
    if args.hand:
        hands = [(spec.split("=", 1)[0], Path(spec.split("=", 1)[1])) for spec in args.hand]
    if args.outcomes:
        outcomes(hands, args.outcomes, args.seed)
        return
    print("| hand | grasps | n | speed | cost | detail |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, path in hands:
        for line in bench_hand(name, path, args.grasps, args.seed, meshes):
            print(line)
    scene = "VGN packed/train meshes" if meshes else "boxes and cylinders"
    print(f"(scene: table + 5 {scene}, seed {args.seed}; one process, one core; "
          "timings on a shared machine)")


if __name__ == "__main__":
    main()
