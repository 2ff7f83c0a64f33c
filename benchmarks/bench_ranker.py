"""How well a ranking ensemble orders the checked candidates, on collected views it never saw.

``python -m inference.ranker collect`` labels every checked candidate of every view of its
rounds (training objects); ``train`` fits the ranker on some rounds. This script scores the
ranker on *other* rounds of the same collection (``--rounds``): for every view, the success of
the first choice under the check's order, under the ranker's order (passed candidates by the
ranker's log ratio, flagged ones after) and under the ranker plus the MAP's log density, paired
by view, with a bootstrap over rounds; and how often some candidate works (the ceiling).

    python benchmarks/bench_ranker.py runs/ranker/data --ranker runs/ranker/ranker.pt \\
        --rounds 400:1000

It is a screen on training objects' scenes under the collection's rules; the benchmark is a
whole ``sbi-grasp evaluate --ranker`` run on unseen objects.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

warnings.simplefilter("ignore")


def scores(data: dict, ranker_path: Path, model_dir=None) -> np.ndarray:
    """The ranker's log ratio of every collected candidate, as the planner computes it."""
    import torch
    from tqdm.auto import tqdm

    from inference.models_store import load_trained
    from inference.planner import MapPlanner
    from inference.ranker import RankedCheckedPlanner
    from sbi_grasp.collision import CollisionCheckedPlanner

    torch.set_num_threads(2)
    trained = load_trained(model_dir, model="packed_6dof")
    check = CollisionCheckedPlanner(MapPlanner(trained.occupancy, trained.ratios, trained.model))
    ranked = RankedCheckedPlanner(check, ranker_path)
    out = np.zeros(data["success"].shape, np.float32)
    for i in tqdm(range(len(out)), desc="views", unit="view"):
        out[i] = ranked.scores(data["points"][i], data["grasps"][i])
    return out


def first_choice(score: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Index per view of the best-scored passed candidate (else the first)."""
    from inference.ranker import FLAGGED

    s = np.where(status != FLAGGED, score, -np.inf)
    pick = np.argmax(s, axis=1)
    return np.where(np.isfinite(s.max(1)), pick, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", type=Path, help="collection folders")
    ap.add_argument("--ranker", type=Path, required=True)
    ap.add_argument("--rounds", default="0:100000", help="first:last rounds scored")
    ap.add_argument("--model-dir", default=None)
    ap.add_argument("--resamples", type=int, default=2000)
    args = ap.parse_args()
    from inference.ranker import load_views

    span = tuple(int(x) for x in args.rounds.split(":"))
    data = load_views(args.data, span)
    s = scores(data, args.ranker, args.model_dir)
    n, k = data["success"].shape
    ok = data["success"]
    rows = {"check order": np.zeros(n, int),
            "ranker": first_choice(s, data["status"])}
    from inference.ranker import FREE

    free_first = s + np.where(data["status"] == FREE, 1e3, 0.0)
    rows["ranker, free first"] = first_choice(free_first, data["status"])
    lp = data["log_prob"]
    for w in (0.1, 0.3, 1.0):
        rows[f"ranker + {w} log p"] = first_choice(s + w * (lp - lp.max(1, keepdims=True)),
                                                   data["status"])
    keys = [f"{sc}/{r}" for sc, r in zip(data["scenario"], data["round"], strict=True)]
    groups = {g: np.flatnonzero(np.array(keys) == g) for g in dict.fromkeys(keys)}
    rng = np.random.default_rng(0)
    names = list(groups)
    draws = [np.concatenate([groups[names[j]] for j in rng.integers(0, len(names), len(names))])
             for _ in range(args.resamples)]
    base = ok[np.arange(n), rows["check order"]].astype(float)
    print(f"{n} views of {len(groups)} rounds ({', '.join(sorted(set(data['scenario'])))}), "
          f"{k} candidates each; a candidate lifts in {ok.mean():.1%} of tries, some "
          f"candidate in {ok.any(1).mean():.1%} of views")
    for scen in sorted(set(data["scenario"])) + ["all"]:
        m = np.ones(n, bool) if scen == "all" else data["scenario"] == scen
        print(f"{scen}: {m.sum()} views")
        for name, pick in rows.items():
            got = ok[np.arange(n), pick].astype(float)
            d = got - base
            boot = [100 * d[ix][m[ix]].mean() for ix in draws]
            lo, hi = np.quantile(boot, [0.025, 0.975])
            print(f"  {name:18s} first choice lifts {100 * got[m].mean():5.1f} %, "
                  f"{100 * d[m].mean():+5.1f} [{lo:+.1f}, {hi:+.1f}] against the check's order")
    # within-view discrimination: how often a lifting candidate outscores a failing one
    for name, sc in (("ranker", s), ("MAP log density", lp)):
        auc = []
        for i in range(n):
            pos, neg = sc[i][ok[i]], sc[i][~ok[i]]
            if len(pos) and len(neg):
                auc.append((pos[:, None] > neg[None]).mean()
                           + 0.5 * (pos[:, None] == neg[None]).mean())
        print(f"within-view AUC of the {name}: {np.mean(auc):.3f} over {len(auc)} mixed views")


if __name__ == "__main__":
    main()
