"""What a score threshold on the ranked planner buys: GSR and DR when low-scored views end rounds.

VGN's clutter removal ends a round when its network finds no grasp above a quality threshold.
A ranked preset's ``ranker_min_score: T`` does the same with the ranked planner's score (the
first choice's log ratio less the clearance term): a view whose first choice scores below ``T``
ends the round. Declining a view changes nothing before it, so the rounds of any threshold
follow from one run without it (:func:`inference.ranker.abstained_rounds`). This script reads
such runs and prints, for each threshold, GSR and DR with their round-bootstrap intervals and
the paired difference against the run itself (no threshold), and the lift rate of the attempts
by score. ``--dr-loss`` picks the threshold with the highest GSR whose DR is at most that many
points below the run's (choose it on training objects, then read other runs at it with
``--min-score``):

    python benchmarks/bench_abstain.py runs/ev/trp_s10.json runs/ev/trp_s11.json --dr-loss 1
    python benchmarks/bench_abstain.py runs/ev/pt_s0.json --min-score -1.094 --figure abstain.png

Several summaries are pooled (seeds of the same settings must differ); ``--row`` names the
ranked row (default: the only row with ranker scores).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def load_rounds(paths, row=None):
    """The ranked row's name and its rounds, pooled over the summaries at ``paths``."""
    rounds, name, seen = [], row, set()
    for path in paths:
        summary = json.loads(open(path).read())
        results = summary["results"]
        setting = json.dumps({k: v for k, v in summary["config"].items() if k != "rounds"},
                             sort_keys=True)
        ranked = [k for k, v in results.items()
                  if any("top_score" in (a.get("info") or {}) for s in v["seeds"]
                         for r in s["rounds"] for a in r["attempts"])]
        key = name or (ranked[0] if len(ranked) == 1 else None)
        if key is None or key not in results:
            raise SystemExit(f"{path}: name the ranked row with --row (rows with ranker scores: "
                             f"{', '.join(ranked) or 'none'})")
        name = key
        for s in results[key]["seeds"]:
            if (setting, s["seed"]) in seen:
                raise SystemExit(f"seed {s['seed']} of the same settings appears in two of "
                                 f"{paths}")
            seen.add((setting, s["seed"]))
            rounds += s["rounds"]
    return name, rounds


def rates(rounds, base):
    """GSR and DR of ``rounds`` with intervals, and their paired differences to ``base`` (%)."""
    from bench_eval_pairing import _counts  # the sibling script (this folder is on sys.path)

    from sbi_grasp.evaluation.stats import paired_ratio_difference, ratio_interval

    a, b, ra, pa = _counts(rounds)
    c, d, rc, pc = _counts(base)
    return (ratio_interval(a, b).scaled(100), ratio_interval(ra, pa).scaled(100),
            paired_ratio_difference(a, b, c, d).scaled(100),
            paired_ratio_difference(ra, pa, rc, pc).scaled(100))


def main() -> None:
    from inference.ranker import abstained_rounds

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summary", nargs="+",
                        help="JSON of sbi-grasp evaluate runs of a ranked preset")
    parser.add_argument("--row", default=None, help="the ranked row (e.g. packed_6dof:ranked)")
    parser.add_argument("--min-score", type=float, action="append", default=None,
                        help="thresholds to read (repeatable; default: a grid of the scores' "
                             "quantiles)")
    parser.add_argument("--dr-loss", type=float, default=None,
                        help="pick the grid's threshold with the highest GSR whose DR is at "
                             "most this many points below the run's")
    parser.add_argument("--figure", default=None, help="PNG of GSR and DR against the threshold")
    args = parser.parse_args()
    name, base = load_rounds(args.summary, args.row)
    abstained_rounds(base, -np.inf)  # refuses attempts without the ranker's scores
    attempts = [a for r in base for a in r["attempts"]]
    score = np.array([a["info"]["top_score"] if a["info"]["ranked"] else -np.inf
                      for a in attempts])
    lifted = np.array([a["outcome"] == "success" for a in attempts])
    print(f"{name}: {len(base)} rounds, {len(attempts)} attempts, "
          f"{100 * lifted.mean():.1f} % lifted; {int(np.isinf(score).sum())} with no passed "
          "candidate")
    print(f"\n{'first choice score':>24} {'attempts':>8} {'lifted %':>9}")
    finite = score[np.isfinite(score)]
    edges = np.quantile(finite, np.linspace(0, 1, 9))
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (score >= lo) & (score <= hi)
        print(f"{lo:11.2f} … {hi:10.2f} {int(m.sum()):>8} {100 * lifted[m].mean():9.1f}")
    if np.isinf(score).any():
        m = np.isinf(score)
        print(f"{'no passed candidate':>24} {int(m.sum()):>8} {100 * lifted[m].mean():9.1f}")

    grid = args.min_score or list(np.quantile(finite, [0.0, 0.01, 0.02, 0.03, 0.05, 0.075,
                                                       0.1, 0.15, 0.2, 0.3]))
    print(f"\n{'min score':>9} {'declined':>8} {'attempts':>8} {'GSR % [95 %]':>19} "
          f"{'DR % [95 %]':>19} {'ΔGSR [95 %]':>20} {'ΔDR [95 %]':>20}")
    rows = []
    for t in sorted(grid):
        cut = abstained_rounds(base, t)
        g, d, dg, dd = rates(cut, base)
        declined = sum(r["stop"] == "no_grasp" and o["stop"] != "no_grasp"
                       for r, o in zip(cut, base, strict=True))
        rows.append((t, g, d, dg, dd))
        print(f"{t:9.3f} {declined:>8} {sum(r['n_attempts'] for r in cut):>8} "
              f"{g.estimate:6.1f} [{g.low:5.1f}, {g.high:5.1f}] "
              f"{d.estimate:6.1f} [{d.low:5.1f}, {d.high:5.1f}] "
              f"{dg.estimate:+6.1f} [{dg.low:+5.1f}, {dg.high:+5.1f}] "
              f"{dd.estimate:+6.1f} [{dd.low:+5.1f}, {dd.high:+5.1f}]")
    if args.dr_loss is not None:
        ok = [r for r in rows if r[4].estimate >= -args.dr_loss]
        best = max(ok, key=lambda r: (r[1].estimate, -r[0]))
        print(f"\npicked: --ranker-min-score {best[0]:.3f} (GSR {best[1].estimate:.1f}, "
              f"DR {best[4].estimate:+.1f} against no threshold)")
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = [r[0] for r in rows]
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, label in ((1, "GSR"), (2, "DR")):
            est = [r[i].estimate for r in rows]
            ax.plot(t, est, marker="o", label=label)
            ax.fill_between(t, [r[i].low for r in rows], [r[i].high for r in rows], alpha=0.2)
        ax.set_xlabel("--ranker-min-score")
        ax.set_ylabel("%")
        ax.set_title(f"{name}, {len(base)} rounds")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.figure, dpi=120)
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
