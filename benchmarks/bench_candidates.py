"""Every candidate of a checked planner, tried in the states a recorded evaluation went through.

The clutter-removal protocol is deterministic, so the grasps an ``sbi-grasp evaluate`` run
recorded rebuild every state of its rounds exactly. This script replays a run's rounds; at each
view it plans with the learned 6-DoF planner behind the collision check (the MAP seeded by the
round and attempt), executes every one of the check's ranked candidates from that same state
(the run's dynamics, the strict contact rule), then executes the recorded grasp and goes on. It
also counts, for each candidate and each ``--margins`` value, the swept points of the hand's
boxes grown by that margin that the occupancy network completes as occupied: a second
occupancy test that puts the candidates clear of it first (commit 44dd636 had it as
``evaluate --margin``; whole runs showed no gain, BENCHMARKS.md).

Outcomes are per candidate: any rule that reorders the same candidates can be scored on the
same states, paired by view. The report gives the first choice's success rate under each margin
(clear of the grown boxes first) against margin 0, with a bootstrap over views, on the even and
the odd rounds apart. It is a screen, not the benchmark: the states stay those of the recorded
run and only the first choice counts. A rule picked as the best of many on some views leads by
the largest of many noisy differences there: pick on the even rounds, read it on the odd ones,
and let a whole ``evaluate`` run decide (two rules that led such screens by 5 and 9 points
moved nothing in whole runs, BENCHMARKS.md).

    python benchmarks/bench_candidates.py runs/eval15/heldout_pile.json --variant map6+cc \\
        --rounds 0:50 --out runs/cands/heldout_pile_a.npz
    python benchmarks/bench_candidates.py --report runs/cands/heldout_pile_*.npz

Finished rounds are kept (the file is rewritten under a temporary name after each round), so
rerunning the command resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

warnings.simplefilter("ignore")

MARGINS = (0.0, 0.003, 0.006, 0.01)


def _grown(boxes: np.ndarray, margin: float) -> np.ndarray:
    return boxes + np.array([-margin, margin])[None, :, None]


def _occupied_counts(query, points, grasps, boxes, margin, spacing, threshold):
    """Occupied swept points of each grasp with the boxes grown by ``margin``: ``(N,)``."""
    from sbi_grasp.collision import swept_points
    from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE, quat_to_matrix

    local = swept_points(_grown(boxes, margin), spacing=spacing)
    R = quat_to_matrix(grasps[:, 3:] / np.linalg.norm(grasps[:, 3:], axis=-1, keepdims=True))
    world = np.einsum("nij,qj->nqi", R, local) + grasps[:, None, :3]
    keep = ((world >= 0.0) & (world <= WORKSPACE_SIZE)).all(-1) & (world[..., 2] > TABLE_HEIGHT)
    prob = np.zeros(keep.shape)
    if keep.any():
        prob[keep] = query(points, world[keep])
    return (prob >= threshold).sum(-1)


def _load(path: Path) -> dict:
    if not path.exists():
        return {}
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        return {int(r): {k: z[f"r{r}_{k}"] for k in meta["keys"]} for r in meta["rounds"]}


def _save(path: Path, rounds: dict, margins) -> None:
    keys = sorted(next(iter(rounds.values()))) if rounds else []
    arrays = {f"r{r}_{k}": v for r, d in rounds.items() for k, v in d.items()}
    meta = {"rounds": sorted(rounds), "keys": keys, "margins": list(margins)}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=json.dumps(meta), **arrays)
    os.replace(tmp, path)


def replay(run: Path, variant: str, first: int, last: int, out: Path, margins) -> None:
    import torch
    from tqdm.auto import tqdm

    from inference.models_store import load_trained
    from inference.planner import MapPlanner
    from sbi_grasp.collision import OCCUPANCY_THRESHOLD, CollisionCheckedPlanner, backed_off
    from sbi_grasp.evaluation.protocol import (
        ClutterConfig,
        FunctionPlanner,
        RoundStreams,
        execute_in_place,
        run_round,
    )
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.gripper import GraspSimulator
    from sbi_grasp.sim.world import World

    torch.set_num_threads(1)
    summary = json.loads(run.read_text())
    config = ClutterConfig(**summary["config"])
    folder = run.with_suffix(".rounds") / variant / "seed0"
    if not folder.is_dir():
        raise SystemExit(f"{folder} does not exist: is {variant!r} a variant of {run}?")
    objects = object_set(config.objects, split=config.split)
    trained = load_trained(None, model="packed_6dof")
    inner = MapPlanner(trained.occupancy, trained.ratios, trained.model)
    check = CollisionCheckedPlanner(inner)
    done = _load(out)
    todo = [r for r in range(first, last) if r not in done]
    with World() as world:
        for r in tqdm(todo, desc="rounds", unit="round"):
            record = json.loads((folder / f"round{r:05d}.json").read_text())
            recorded = [np.array(a["grasp"]) for a in record["attempts"]]
            state = {"k": 0, "sim": None}
            views: list[dict] = []
            current: dict = {}

            def plan(points, rng, r=r, recorded=recorded, state=state, current=current):
                k = state["k"]
                check.plan(points, np.random.default_rng((r, k)))
                G = inner.last["grasps"].double().numpy()
                moved, hits = check.last["backoff"], check.last["collides"]
                E = G.copy()
                for i in np.flatnonzero(hits & np.isfinite(moved)):
                    E[i] = backed_off(G[i:i + 1], [moved[i]])[0, 0]
                counts = np.stack([_occupied_counts(inner.occupancy_probability, points, E,
                                                    check.boxes, m, check.spacing,
                                                    OCCUPANCY_THRESHOLD) for m in margins])
                current.update(executed=E, moved=moved, hits=hits, counts=counts)
                return recorded[k][None]

            def execute(scene, grasp, state=state, views=views, current=current):
                if state["sim"] is None:
                    state["sim"] = GraspSimulator(world)
                sim, dyn = state["sim"], scene.grasp_dynamics(config.dynamics)
                o = sim.execute(current["executed"], scene.object_ids, allow_contact=False, **dyn)
                views.append({**current, "success": o.success.astype(bool),
                              "reason": o.reason.astype(int)})
                state["k"] += 1
                return execute_in_place(sim, scene, grasp, dyn, config.allow_contact)

            run_round(world, FunctionPlanner("replay", plan), objects, RoundStreams(0, r), config,
                      execute=execute)
            if views:
                done[r] = {k: np.stack([v[k] for v in views]) for k in views[0]}
                _save(out, done, margins)


def _first_choice(hits, moved, counts, min_points):
    """Index of the first candidate in ``evaluate --margin``'s order (one margin's counts)."""
    free = np.flatnonzero(~hits)
    rep = np.flatnonzero(hits & np.isfinite(moved))
    rep = rep[np.argsort(moved[rep], kind="stable")]
    passed = np.concatenate([free, rep])
    clear = passed[counts[passed] < min_points]
    if len(clear):
        return clear[0]
    return passed[0] if len(passed) else 0


def report(paths, min_points: int, resamples: int = 2000) -> None:
    from sbi_grasp.collision import OCCUPANCY_POINTS

    min_points = OCCUPANCY_POINTS if min_points is None else min_points
    views, margins = [], None
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
        margins = meta["margins"] if margins is None else margins
        if meta["margins"] != margins:
            raise SystemExit(f"{p} counts other margins ({meta['margins']}) than {margins}")
        for r, d in _load(Path(p)).items():
            views += [{**{k: d[k][i] for k in d}, "round": r} for i in range(len(d["success"]))]
    if not views:
        raise SystemExit("no finished views in " + ", ".join(map(str, paths)))
    print(f"{len(views)} views from {len(paths)} file(s); every candidate works in "
          f"{np.mean([v['success'].mean() for v in views]):.1%} of tries, some candidate in "
          f"{np.mean([v['success'].any() for v in views]):.1%} of views")
    for half, keep in (("even", 0), ("odd", 1)):
        part = [v for v in views if v["round"] % 2 == keep]
        if part:
            print(f"{half} rounds, {len(part)} views:")
            _report_margins(part, margins, min_points, resamples)


def _report_margins(views, margins, min_points, resamples):
    from sbi_grasp.sim.gripper import REASONS

    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(views), (resamples, len(views)))
    base = None
    for j, m in enumerate(margins):
        picks = [_first_choice(v["hits"], v["moved"], v["counts"][j], min_points) for v in views]
        ok = np.array([v["success"][i] for v, i in zip(views, picks, strict=True)], float)
        reasons = np.bincount([int(v["reason"][i]) for v, i in zip(views, picks, strict=True)],
                              minlength=len(REASONS))
        if base is None:
            base, base_picks = ok, picks
        d = ok - base
        lo, hi = np.quantile(100 * d[idx].mean(1), [0.025, 0.975])
        changed = sum(a != b for a, b in zip(picks, base_picks, strict=True))
        fails = ", ".join(f"{REASONS[k]} {n}" for k, n in enumerate(reasons)
                          if n and REASONS[k] != "success")
        print(f"  margin {1000 * m:4.1f} mm: first choice succeeds {100 * ok.mean():5.1f} %, "
              f"{100 * d.mean():+5.1f} [{lo:+.1f}, {hi:+.1f}] against 0 mm, {changed} views "
              f"changed; failures: {fails}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="+", type=Path,
                    help="the evaluate run's JSON, or with --report the files written")
    ap.add_argument("--variant", default="map6+cc", help="whose recorded grasps are replayed")
    ap.add_argument("--rounds", default="0:100", help="first:last (last excluded)")
    ap.add_argument("--margins", default=",".join(map(str, MARGINS)),
                    help="grown-box margins (m) to count occupied points for")
    ap.add_argument("--out", type=Path, help="the .npz file written (resumed when it exists)")
    ap.add_argument("--report", action="store_true", help="summarise files already written")
    ap.add_argument("--min-points", type=int, default=None,
                    help="occupied points that flag a grasp (default: the check's)")
    args = ap.parse_args()
    if args.report:
        report(args.inputs, args.min_points)
        return
    if len(args.inputs) != 1 or args.out is None:
        ap.error("a replay takes one run JSON and --out")
    first, last = (int(x) for x in args.rounds.split(":"))
    margins = tuple(float(m) for m in args.margins.split(","))
    if margins[0] != 0.0:
        ap.error("--margins must start with 0 (the reference)")
    t0 = time.perf_counter()
    replay(args.inputs[0], args.variant, first, last, args.out, margins)
    print(f"written to {args.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
