"""Share of positive grasps against the finger–object friction μ, paired over the same grasps.

    python benchmarks/bench_friction.py --objects <VGN pile/train> --scenes 40 --grasps 200 \
        [--proposal uniform] [--out runs/friction.json]

Each scene is drawn and observed as the data generator does (split ``train``, i.e. without the
held-out objects); the proposal's grasps are executed first with μ = max(--mu) and then, from
the same settled state, again for every other μ of the grid. A grasp that ends at the highest μ
in a collision (before or during the approach) or closes on nothing ends the same way at every μ
(these outcomes are decided before a finger touches an object), so only the grasps that lift or
slip at the highest μ are executed again. Fingers get the prior's dynamics (pads 1 and 1, the
scene's finger force); the objects μ and γ = ημ with the scene's η.

Prints, for every μ, the success rate with a 95 % Wilson interval, and the expected share of
positives under each friction prior ``μ ~ U(a, b)`` (the per-μ rate linearly interpolated and
averaged over [a, b]), with a scene bootstrap interval of the paired ratio to the paper's prior.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

warnings.simplefilter("ignore")

PRIORS = {"paper U(1, 2)": (1.0, 2.0), "robust U(0.5, 2)": (0.5, 2.0),
          "U(0.7, 2)": (0.7, 2.0), "U(0.8, 2)": (0.8, 2.0)}


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def _prior_share(mus: np.ndarray, rate: np.ndarray, low: float, high: float) -> float:
    grid = np.linspace(low, high, 301)
    return float(np.interp(grid, mus, rate).mean())


def _scene(sim, index: int, args, mus: np.ndarray) -> dict:
    from sbi_grasp.data.generate import scene_rng
    from sbi_grasp.perception import EmptyCloudError
    from sbi_grasp.sim.gripper import REASONS, GraspSimulator

    for attempt in range(20):
        rng = scene_rng(args.seed, index, attempt)
        try:
            scene, points, _ = sim.observe(rng)
        except EmptyCloudError:
            continue
        break
    grasps = np.asarray(sim.proposal.sample(points, args.grasps, rng), np.float64)
    eta = scene.latent.spinning_friction / scene.latent.lateral_friction
    gripper = GraspSimulator(sim.world)
    dyn = scene.grasp_dynamics("prior")

    def run(h: np.ndarray, mu: float):
        for body in scene.object_ids:
            sim.world.p.changeDynamics(body, -1, lateralFriction=mu, spinningFriction=eta * mu)
        return gripper.execute(h, scene.object_ids, **dyn)

    top = run(grasps, float(mus[-1]))
    success = np.zeros((len(mus), len(grasps)), bool)
    success[-1] = top.success
    redo = np.flatnonzero(np.isin(top.reason, [REASONS.index("success"),
                                               REASONS.index("slipped")]))
    for j, mu in enumerate(mus[:-1]):
        if len(redo):
            success[j, redo] = run(grasps[redo], float(mu)).success
    return {"scene": index, "objects": list(scene.latent.object_names),
            "success": success.astype(int).tolist(), "redone": int(len(redo))}


def main() -> None:
    from tqdm import tqdm

    from sbi_grasp.data.generate import SceneSimulator, SimulationConfig

    parser = argparse.ArgumentParser()
    parser.add_argument("--objects", default=os.environ.get("SBI_GRASP_OBJECTS"))
    parser.add_argument("--scenario", default="packed", choices=["packed", "pile"])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--grasps", type=int, default=200)
    parser.add_argument("--proposal", default="uniform",
                        choices=["uniform", "topdown", "p0", "p1", "p2"],
                        help="p0, p1, p2: the run proposals of the shipped --model")
    parser.add_argument("--model", default="packed_6dof")
    parser.add_argument("--mu", default="0.5,0.6,0.7,0.8,0.9,1.0,1.25,1.5,2.0")
    parser.add_argument("--seed", type=int, default=1215)
    parser.add_argument("--out", type=Path, default=Path("runs/friction.json"))
    args = parser.parse_args()
    mus = np.array(sorted(float(v) for v in args.mu.split(",")))
    config = SimulationConfig(objects=args.objects, split="train",
                              scenario=args.scenario, seed=args.seed)
    done = json.loads(args.out.read_text()) if args.out.exists() else {"scenes": []}
    if done.get("settings", None) not in (None, vars(args) | {"out": str(args.out)}):
        raise SystemExit(f"{args.out} holds another measurement; pass another --out")
    done["settings"] = vars(args) | {"out": str(args.out)}
    from bench_simulate import make_proposal

    run_dir = tempfile.TemporaryDirectory()
    sim = SceneSimulator(config, make_proposal(args.proposal, args.model,
                                               Path(run_dir.name) / "r"))
    try:
        for i in tqdm(range(len(done["scenes"]), args.scenes), desc="scenes", unit="scene"):
            done["scenes"].append(_scene(sim, i, args, mus))
            args.out.parent.mkdir(parents=True, exist_ok=True)
            tmp = args.out.with_name(args.out.name + ".tmp")
            tmp.write_text(json.dumps(done))
            os.replace(tmp, args.out)
    finally:
        sim.close()
        run_dir.cleanup()
    report(done, mus)


def report(done: dict, mus: np.ndarray) -> None:
    per_scene = np.array([np.asarray(s["success"]).sum(1) for s in done["scenes"]])  # (S, M)
    n = np.array([len(s["success"][0]) for s in done["scenes"]])
    total, k = int(n.sum()), per_scene.sum(0)
    print(f"{len(n)} scenes, {total} grasps, objects {done['settings']['objects']}, proposal "
          f"{done['settings']['proposal']}, scenario {done['settings']['scenario']}")
    print("| μ | positives | share | 95 % interval |")
    print("|---|---|---|---|")
    for mu, kk in zip(mus, k, strict=True):
        lo, hi = _wilson(int(kk), total)
        print(f"| {mu:.2f} | {int(kk)} | {100 * kk / total:.2f} % | "
              f"{100 * lo:.2f}–{100 * hi:.2f} |")
    rng = np.random.default_rng(0)
    boot = rng.integers(0, len(n), size=(2000, len(n)))
    paper = PRIORS["paper U(1, 2)"]
    print("| prior | expected share of positives | ratio to the paper's (95 % scene bootstrap) |")
    print("|---|---|---|")
    for name, (a, b) in PRIORS.items():
        share = _prior_share(mus, k / total, a, b)
        ratios = []
        for idx in boot:
            rate = per_scene[idx].sum(0) / n[idx].sum()
            base = _prior_share(mus, rate, *paper)
            ratios.append(_prior_share(mus, rate, a, b) / base if base > 0 else np.nan)
        lo, hi = np.nanpercentile(ratios, [2.5, 97.5])
        ratio = share / _prior_share(mus, k / total, *paper)
        print(f"| {name} | {100 * share:.2f} % | {ratio:.3f} ({lo:.3f}–{hi:.3f}) |")


if __name__ == "__main__":
    main()
