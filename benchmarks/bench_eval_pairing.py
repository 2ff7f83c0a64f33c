"""What pairing buys: interval widths of planner differences, paired against unpaired.

Reads the JSON of an ``sbi-grasp evaluate`` run and, for every variant against the reference
(the first), prints the GSR and DR differences with the paired round-bootstrap interval (the
same rounds resampled for both planners, as ``evaluate`` reports it) and with an unpaired one
(the two planners' rounds resampled independently), their widths and the ratio of widths; then
every variant's rounds, attempts, median planning time per attempt and outcomes.

    python benchmarks/bench_eval_pairing.py runs/eval/vgn.json
    python benchmarks/bench_eval_pairing.py runs/eval/vgn.json --against runs/eval/prior.json

``--against`` compares every variant with itself in a second run of the same seeds and rounds
(e.g. other dynamics): the scenes and views are the same, so the rounds pair across the runs;
``--pair A=B`` also pairs row A of this run with row B of the second (a row of a new planner
against the old one). Several summaries on either side are pooled: a row's rounds are those of
every file that has it (keyed by seed and round), so runs of other seeds add rounds:

    python benchmarks/bench_eval_pairing.py runs/eval/seed0.json runs/eval/seed1.json \
        --against runs/eval/base0.json runs/eval/base1.json --pair map6+cc+rank=heuristic+cc

``--per-object`` ends with the per-object table of the pooled rounds (removals, the objects
never removed, the failures aimed at each object by reason).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def _counts(rounds):
    return (np.array([r["successes"] for r in rounds], float),
            np.array([r["n_attempts"] for r in rounds], float),
            np.array([r["removed"] for r in rounds], float),
            np.array([r["placed"] for r in rounds], float))


def _unpaired(a, b, c, d, resamples=2000, seed=0):
    rng = np.random.default_rng(seed)
    n = len(a)
    i, j = rng.integers(0, n, (resamples, n)), rng.integers(0, n, (resamples, n))
    diff = a[i].sum(1) / np.maximum(b[i].sum(1), 1) - c[j].sum(1) / np.maximum(d[j].sum(1), 1)
    return np.quantile(100 * diff, [0.025, 0.975])


def _pooled(paths):
    """The first summary, and every row's results with the rounds of all files pooled."""
    first, results = None, {}
    for path in paths:
        summary = json.loads(open(path).read())
        first = first or summary
        for key, row in summary["results"].items():
            if key not in results:
                results[key] = {**row, "seeds": list(row["seeds"])}
                continue
            seen = {s["seed"] for s in results[key]["seeds"]}
            dup = seen & {s["seed"] for s in row["seeds"]}
            if dup:
                raise SystemExit(f"row {key!r}: seed {sorted(dup)} appears in two of {paths}")
            results[key]["seeds"] += row["seeds"]
            results[key]["rounds"] = results[key].get("rounds", 0) + row.get("rounds", 0)
            results[key]["attempts"] = results[key].get("attempts", 0) + row.get("attempts", 0)
            tally = dict(results[key].get("outcomes") or {})
            for name, n in (row.get("outcomes") or {}).items():
                tally[name] = tally.get(name, 0) + n
            results[key]["outcomes"] = tally
    return first, results


def main() -> None:
    from sbi_grasp.evaluation.stats import paired_ratio_difference, ratio_interval

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summary", nargs="+",
                        help="the JSON written by sbi-grasp evaluate --out (several: pooled)")
    parser.add_argument("--reference", default=None,
                        help="the row to pair against (default: the run's first)")
    parser.add_argument("--against", default=None, nargs="+",
                        help="a second summary of the same seeds and rounds to pair with "
                             "(several: pooled)")
    parser.add_argument("--pair", action="append", default=[], metavar="MINE=THEIRS",
                        help="with --against: also pair row MINE with row THEIRS of the second "
                             "summary (e.g. map6+cc+twin=map6+cc); repeatable")
    parser.add_argument("--per-object", action="store_true",
                        help="also the per-object table of the pooled rounds")
    args = parser.parse_args()
    summary, results = _pooled(args.summary)
    ref = args.reference or summary["reference"]
    if ref not in results:
        raise SystemExit(f"no row {ref!r} in {args.summary}; rows: {', '.join(results)}")

    def rounds(key):
        return {(s["seed"], r["round"]): r for s in results[key]["seeds"] for r in s["rounds"]}

    print(f"{'variant':<16} {'rounds':>6} {'GSR % [95 %]':>20} {'DR % [95 %]':>20}")
    for key in results:
        a, b, ra, pa = _counts(list(rounds(key).values()))
        g, r = (ratio_interval(a, b).scaled(100), ratio_interval(ra, pa).scaled(100))
        print(f"{key:<16} {len(a):>6} {g.estimate:6.1f} [{g.low:5.1f}, {g.high:5.1f}] "
              f"{r.estimate:6.1f} [{r.low:5.1f}, {r.high:5.1f}]")
    print()

    if args.against is not None:
        other = _pooled(args.against)[1]
        print(f"{'variant':<16} {'rate':<4} {'this − against':>15} {'paired 95 %':>17} "
              f"{'rounds':>6}")
        pairs = [(k, k) for k in results if k in other]
        for spec in args.pair:
            mine_key, _, their_key = spec.partition("=")
            if mine_key not in results or their_key not in other:
                raise SystemExit(f"--pair {spec}: need row {mine_key!r} in {args.summary} and "
                                 f"{their_key!r} in {args.against}")
            pairs.append((mine_key, their_key))
        for key, their_key in pairs:
            mine = rounds(key)
            theirs = {(s["seed"], r["round"]): r for s in other[their_key]["seeds"]
                      for r in s["rounds"]}
            common = sorted(set(mine) & set(theirs))
            a, b, ra, pa = _counts([mine[k] for k in common])
            c, d, rc, pc = _counts([theirs[k] for k in common])
            for name, (x, y, u, v) in (("GSR", (a, b, c, d)), ("DR", (ra, pa, rc, pc))):
                p = paired_ratio_difference(x, y, u, v).scaled(100)
                label = key if key == their_key else f"{key} − {their_key}"
                print(f"{label:<16} {name:<4} {p.estimate:+15.1f} [{p.low:+6.1f}, {p.high:+6.1f}] "
                      f"{len(common):>6}")
        print()

    ref_rounds = rounds(ref)
    print(f"{'variant':<16} {'rate':<4} {'difference':>11} {'paired 95 %':>17} {'width':>6} "
          f"{'unpaired 95 %':>17} {'width':>6} {'ratio':>6}")
    for key in results:
        if key == ref:
            continue
        mine = rounds(key)
        common = sorted(set(mine) & set(ref_rounds))
        a, b, ra, pa = _counts([mine[k] for k in common])
        c, d, rc, pc = _counts([ref_rounds[k] for k in common])
        for name, (x, y, u, v) in (("GSR", (a, b, c, d)), ("DR", (ra, pa, rc, pc))):
            p = paired_ratio_difference(x, y, u, v).scaled(100)
            lo, hi = _unpaired(x, y, u, v)
            print(f"{key:<16} {name:<4} {p.estimate:+11.1f} [{p.low:+6.1f}, {p.high:+6.1f}] "
                  f"{p.high - p.low:6.1f} [{lo:+6.1f}, {hi:+6.1f}] {hi - lo:6.1f} "
                  f"{(p.high - p.low) / (hi - lo):6.2f}")
    print()
    print(f"{'variant':<16} {'rounds':>6} {'attempts':>8} {'plan s / attempt':>16}  outcomes")
    for key, r in results.items():
        times = [a["plan_seconds"] for s in r["seeds"] for x in s["rounds"]
                 for a in x["attempts"]]
        print(f"{key:<16} {r['rounds']:>6} {r.get('attempts', 0):>8} "
              f"{np.median(times) if times else float('nan'):16.3f}  {r.get('outcomes')}")
    if args.per_object:
        from sbi_grasp.evaluation import format_per_object, per_object_removal

        print()
        tables = {key: {"per_object": per_object_removal(list(rounds(key).values()))}
                  for key in results}
        for line in format_per_object({"results": tables}):
            print(line)


if __name__ == "__main__":
    main()
