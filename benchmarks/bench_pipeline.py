"""The planner pipeline against the evaluation rows of an earlier commit, on the same views:
the same grasps, and each side's planning time.

Views are the first attempt of clutter-removal rounds (``--seed``, rounds 0 … ``--views`` − 1;
the evaluation objects' test split, the protocol's rendering and noise), and each view is planned
by both sides with the same generator, the harness's stream of that attempt. ``--against DIR``
is a checkout of an earlier commit (``git archive <commit> | tar -x -C DIR``) that assembled its
planners from ``evaluate`` flags (``sbi_grasp.cli._VariantPlanners``, up to commit fb792ae); it
plans in a worker process with its own code and shipped models. Each preset is compared with the
row of flags it stands for (``ROWS``): the table gives how many views chose the same grasp
(exactly) and each side's median planning time, one thread each, the two sides alternating
view by view.

    git archive fb792ae | tar -x -C /tmp/fb792ae
    python benchmarks/bench_pipeline.py --against /tmp/fb792ae --objects \\
        ../shared/assets/vgn/packed [--views 12] [--preset packed_6dof:default]

``--profile SPEC`` instead plans the same views with one preset (one thread, after one untimed
plan) and prints the median seconds of each of its stages (``PlanResult.seconds``); without
``--against`` it profiles ``packed_6dof``:

    python benchmarks/bench_pipeline.py --profile packed_6dof --objects ../shared/assets/vgn/packed
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

warnings.simplefilter("ignore")

#: The flags of the earlier ``evaluate`` row each ``packed_6dof`` or heuristic preset stands
#: for: the row's planner, whether it was ranked, and the settings of ``_VariantPlanners``.
ROWS = {
    "packed_6dof:default": ("map6", True, {"vertical_copies": 25,
                                                          "width_check": True,
                                                          "empty_check": True}),
    "packed_6dof:pile": ("map6", True, {"vertical_copies": 25,
                                                       "empty_check": True}),
    "packed_6dof:ranked": ("map6", True, {}),
    "packed_6dof:checked": ("map6", False, {}),
    "heuristic:default": ("heuristic", False, {}),
}

_WORKER = """
import json, sys, time
import numpy as np
import torch
torch.set_num_threads(1)
from sbi_grasp.cli import _VariantPlanners
from sbi_grasp.evaluation import Variant
from inference.ranker import shipped_ranker
clouds = np.load(sys.argv[1])
planner, ranked, settings = json.loads(sys.argv[2])
factory = _VariantPlanners(None, None, None, 50, backoff=0.03,
                           ranker=str(shipped_ranker()) if ranked else None,
                           ranker_clearance=0.3 if ranked else None, **settings)
p = factory(Variant("old", planner, True, False, False, ranked))
for line in sys.stdin:
    i, seed, r = (int(v) for v in line.split())
    from sbi_grasp.evaluation import RoundStreams
    t0 = time.perf_counter()
    g = np.asarray(p.plan(clouds[i], RoundStreams(seed, r).planner(0)))
    dt = time.perf_counter() - t0
    print(json.dumps({"grasp": g[0].tolist() if len(g) else None, "seconds": dt}), flush=True)
"""


def _answer(worker) -> dict:
    """The worker's next JSON line (pybullet prints its own lines on stdout when imported)."""
    while True:
        line = worker.stdout.readline()
        if not line:
            raise RuntimeError("the baseline worker ended without an answer")
        if line.startswith("{"):
            return json.loads(line)


def views(objects: str | None, seed: int, n: int) -> list[np.ndarray]:
    """The first view's cloud of rounds 0 … n − 1 of ``seed`` (the harness's)."""
    from sbi_grasp.evaluation.protocol import ClutterConfig, RoundStreams, observe_round_view
    from sbi_grasp.sim.assets import object_set

    config = ClutterConfig(objects=objects)
    objs = object_set(config.objects, split=config.split)
    return [observe_round_view(config, RoundStreams(seed, r), objs) for r in range(n)]


def profile(spec: str, clouds: list[np.ndarray], seed: int) -> None:
    """Median seconds of each stage of ``spec`` over the views (one untimed plan first)."""
    from inference.pipeline import load_planner, planner_spec
    from sbi_grasp.evaluation import RoundStreams

    model, preset, preset_file = planner_spec(spec)
    planner = load_planner(model, preset, preset_file=preset_file)
    planner.plan_cloud(clouds[0], np.random.default_rng(0))
    seconds: dict[str, list[float]] = {}
    for i, cloud in enumerate(clouds):
        res = planner.plan_cloud(cloud, RoundStreams(seed, i).planner(0))
        for stage, t in res.seconds.items():
            seconds.setdefault(stage, []).append(t)
    total = np.median(seconds["total"])
    print(f"{planner.name}: {len(clouds)} views, one thread")
    print(f"{'stage':<16} {'median s':>9} {'range':>15} {'share of total':>15}")
    for stage, t in seconds.items():
        t = np.asarray(t)
        print(f"{stage:<16} {np.median(t):9.4f} {t.min():7.4f}–{t.max():.4f} "
              f"{100 * np.median(t) / total:14.0f} %")


def main() -> None:
    import torch

    from inference.pipeline import EvaluationPlanners
    from sbi_grasp.evaluation import RoundStreams

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", type=Path, default=None,
                    help="a checkout of the earlier commit (git archive)")
    ap.add_argument("--profile", default=None, metavar="SPEC",
                    help="time each stage of this planner spec instead")
    ap.add_argument("--objects", default=None, help="evaluation objects (test split)")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--preset", action="append", choices=sorted(ROWS), default=None,
                    help="presets to compare (repeatable; default: all of ROWS)")
    args = ap.parse_args()
    if args.against is not None and args.profile is not None:
        ap.error("give --against DIR or --profile SPEC, not both")
    if args.against is None and args.profile is None:
        args.profile = "packed_6dof"  # what `make bench` runs
    torch.set_num_threads(1)
    clouds = views(args.objects, args.seed, args.views)
    if args.profile is not None:
        profile(args.profile, clouds, args.seed)
        return
    print(f"{len(clouds)} views (seed {args.seed}, rounds 0-{len(clouds) - 1}, first attempt); "
          f"baseline {args.against}")
    print(f"{'preset':<38} {'same grasp':>10} {'pipeline s':>11} {'baseline s':>11}")
    with tempfile.TemporaryDirectory() as tmp:
        clouds_file = str(Path(tmp) / "clouds.npy")
        np.save(clouds_file, np.stack(clouds))
        for spec in args.preset or ROWS:
            env = dict(os.environ, PYTHONPATH=str(args.against.resolve()), OMP_NUM_THREADS="1")
            worker = subprocess.Popen(
                [sys.executable, "-c", _WORKER, clouds_file, json.dumps(ROWS[spec])],
                cwd=args.against, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL, text=True)
            planner = EvaluationPlanners().build(spec)
            same, ours, theirs = 0, [], []
            for i, cloud in enumerate(clouds):
                worker.stdin.write(f"{i} {args.seed} {i}\n")
                worker.stdin.flush()
                old = _answer(worker)
                t0 = time.perf_counter()
                g = planner.plan(cloud, RoundStreams(args.seed, i).planner(0))
                ours.append(time.perf_counter() - t0)
                theirs.append(old["seconds"])
                new = g[0].tolist() if len(g) else None
                same += new == old["grasp"]
            worker.stdin.close()
            worker.wait()
            print(f"{spec:<38} {same:>5} / {len(clouds):<4} {np.median(ours):11.3f} "
                  f"{np.median(theirs):11.3f}")


if __name__ == "__main__":
    main()
