"""How well a ranking ensemble orders the checked candidates, on collected views it never saw.

``python -m inference.ranker collect`` labels every checked candidate of every view of its
rounds (training objects); ``train`` fits the ranker on some rounds. This script scores the
ranker on *other* rounds of the same collection (``--rounds``): for every view, the success of
the first choice under the check's order, under the ranker's log ratio alone (passed candidates
by it, flagged ones after), under the planner's rule (the log ratio less the clearance term,
:class:`inference.pipeline.RankerScore`), and under a few alternatives (each clearance
margin and weight of ``--grid``, the MAP's log density added), paired by view, with a bootstrap
over rounds; and how often some candidate works (the ceiling).

    python benchmarks/bench_ranker.py runs/ranker/data --ranker runs/ranker/ranker.pt \\
        --rounds 400:1000

``--against OTHER`` scores a second ranker on the same views and prints its rows beside the
first one's and the paired difference of the two planner's rules (other − first).

It is a screen on training objects' scenes under the collection's rules; the benchmark is a
whole ``sbi-grasp evaluate`` run of a ranked preset on unseen objects.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

warnings.simplefilter("ignore")


def scores(data: dict, ranker_path: Path, model_dir=None,
           margins=()) -> tuple[np.ndarray, dict[float, np.ndarray]]:
    """The ranker's log ratio of every collected candidate, as the planner computes it, and the
    count of cloud points near each candidate's swept hand for the planner's margin and each of
    ``margins``."""
    import torch
    from tqdm.auto import tqdm

    from inference.models_store import load_trained
    from inference.pipeline import RankerScore, View
    from inference.ranker import check_ranker_model, load_ranker
    from sbi_grasp.collision import cloud_counts, hand_boxes

    torch.set_num_threads(1)
    trained = load_trained(model_dir, model="packed_6dof")
    ensemble = load_ranker(ranker_path)
    check_ranker_model(ensemble, trained.occupancy)
    stage = RankerScore(ensemble)
    boxes = hand_boxes()
    out = np.zeros(data["success"].shape, np.float32)
    margins = dict.fromkeys((stage.margin, *margins))
    near = {m: np.zeros(data["success"].shape, np.int64) for m in margins}
    for i in tqdm(range(len(out)), desc="views", unit="view"):
        out[i] = stage.log_ratios(View(data["points"][i], trained), data["grasps"][i])
        for m in margins:
            near[m][i] = cloud_counts(data["points"][i], data["grasps"][i], boxes, margin=m)
    return out, near


def first_choice(score: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Index per view of the best-scored passed candidate (else the first)."""
    from inference.ranker import FLAGGED, PADDING

    s = np.where((status != FLAGGED) & (status != PADDING), score, -np.inf)
    pick = np.argmax(s, axis=1)
    return np.where(np.isfinite(s.max(1)), pick, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", type=Path, help="collection folders")
    ap.add_argument("--ranker", type=Path, required=True)
    ap.add_argument("--rounds", default="0:100000", help="first:last rounds scored")
    ap.add_argument("--model-dir", default=None)
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--against", type=Path, default=None,
                    help="a second ranker scored on the same views, paired against --ranker")
    ap.add_argument("--grid", action="store_true",
                    help="also every clearance margin (0-20 mm) and weight (0.1-1) of a grid")
    args = ap.parse_args()
    from inference.ranker import CLEARANCE_MARGIN, CLEARANCE_WEIGHT, FREE, load_views

    span = tuple(int(x) for x in args.rounds.split(":"))
    data = load_views(args.data, span)
    margins = (0.0, 0.0025, 0.005, 0.0075, 0.01, 0.02) if args.grid else ()
    s, near = scores(data, args.ranker, args.model_dir, margins)
    n, k = data["success"].shape
    ok = data["success"]
    rule = s - CLEARANCE_WEIGHT * np.log1p(near[CLEARANCE_MARGIN])
    rows = {"check order": np.zeros(n, int),
            "ranker alone": first_choice(s, data["status"]),
            "planner's rule": first_choice(rule, data["status"])}
    free_first = rule + np.where(data["status"] == FREE, 1e3, 0.0)
    rows["rule, free first"] = first_choice(free_first, data["status"])
    lp = data["log_prob"]
    for w in (0.1, 0.3, 1.0):
        rows[f"rule + {w} log p"] = first_choice(rule + w * (lp - lp.max(1, keepdims=True)),
                                                 data["status"])
    if args.against is not None:
        s_b = scores(data, args.against, args.model_dir)[0]
        rows["other: ranker alone"] = first_choice(s_b, data["status"])
        rows["other: rule"] = first_choice(
            s_b - CLEARANCE_WEIGHT * np.log1p(near[CLEARANCE_MARGIN]), data["status"])
    for m in margins:
        for w in (0.1, 0.2, 0.3, 0.5, 1.0):
            rows[f"{1000 * m:g} mm, weight {w}"] = first_choice(s - w * np.log1p(near[m]),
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
            print(f"  {name:20s} first choice lifts {100 * got[m].mean():5.1f} %, "
                  f"{100 * d[m].mean():+5.1f} [{lo:+.1f}, {hi:+.1f}] against the check's order")
        if args.against is not None:
            d = (ok[np.arange(n), rows["other: rule"]].astype(float)
                 - ok[np.arange(n), rows["planner's rule"]])
            boot = [100 * d[ix][m[ix]].mean() for ix in draws]
            lo, hi = np.quantile(boot, [0.025, 0.975])
            print(f"  {args.against.name} − {args.ranker.name}, the planner's rule: "
                  f"{100 * d[m].mean():+.1f} [{lo:+.1f}, {hi:+.1f}] (paired by view)")
    # within-view discrimination: how often a lifting candidate outscores a failing one
    for name, sc in (("ranker", s), ("planner's rule", rule), ("MAP log density", lp)):
        auc = []
        for i in range(n):
            pos, neg = sc[i][ok[i]], sc[i][~ok[i]]
            if len(pos) and len(neg):
                auc.append((pos[:, None] > neg[None]).mean()
                           + 0.5 * (pos[:, None] == neg[None]).mean())
        print(f"within-view AUC of the {name}: {np.mean(auc):.3f} over {len(auc)} mixed views")


if __name__ == "__main__":
    main()
