"""The empty check on replayed runs: grasps with no cloud points between the fingers.

A grasp whose open fingers hold no point of the cloud between them closes, as far as the camera
shows, on nothing (the outcome ``empty``). This replays the attempts of stored ``evaluate``
runs (``sbi_grasp.evaluation.protocol.replay_run``: each round rebuilt, each view rendered again,
each recorded grasp executed as it was), counts the cloud points between the fingers of the
grasp that was executed (``collision.closing_counts``) and splits the attempts by outcome, as
``bench_collision`` splits collisions: for each threshold ``k``, the attempts with fewer than
``k`` points, i.e. what a preset's ``empty_check`` (threshold ``EMPTY_POINTS``) would have
skipped::

    python benchmarks/bench_empty.py runs/ev/m4p_s0.json [more runs] [--threshold 1 3 10]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter


def _returning(gen, out: list):
    """``gen``'s items; its return value appended to ``out`` at the end."""
    out.append((yield from gen))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="evaluate summaries (JSON) to replay")
    ap.add_argument("--threshold", nargs="+", type=int, default=[1, 3, 10],
                    help="flag attempts with fewer than this many points between the fingers")
    args = ap.parse_args()
    from tqdm.auto import tqdm

    from sbi_grasp.collision import closing_counts, hand_boxes
    from sbi_grasp.evaluation.protocol import replay_run

    boxes = hand_boxes()
    tally: Counter = Counter()
    total: Counter = Counter()
    for path in args.runs:
        summary = json.loads(open(path).read())
        n = sum(len(r["attempts"]) for res in summary["results"].values()
                for s in res["seeds"] for r in s["rounds"])
        differ: list[int] = []
        for rep in tqdm(_returning(replay_run(summary), differ), total=n, desc=path,
                        unit="attempt"):
            a = rep.attempt
            reason = "success" if a["outcome"] == "success" else a["reason"]
            count = int(closing_counts(rep.points, [a["grasp"]], boxes)[0])
            total[rep.row, reason] += 1
            for k in args.threshold:
                tally[rep.row, reason, k] += count < k
        print(f"{path}: {differ[0]} of {n} replayed outcomes differ from the recorded ones")
    for row in sorted({key[0] for key in total}):
        reasons = sorted({key[1] for key in total if key[0] == row},
                         key=lambda r: (r != "success", r))
        print(f"{row}: attempts with fewer than k cloud points between the fingers")
        print(f"  {'outcome':20s} {'attempts':>8s} " + " ".join(f"{'k=' + str(k):>8s}"
                                                             for k in args.threshold))
        for reason in reasons:
            print(f"  {reason:20s} {total[row, reason]:8d} " + " ".join(
                f"{tally[row, reason, k]:8d}" for k in args.threshold))


if __name__ == "__main__":
    main()
