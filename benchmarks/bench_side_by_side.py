"""Planning time of two checkouts of this repository, side by side on the same clouds.

Each checkout (a folder with ``inference/`` and ``sbi_grasp/``, e.g. made with ``git worktree
add /tmp/a <commit>``) plans with its own code and its own shipped models in a worker process
that has the checkout first on ``PYTHONPATH`` and one torch thread. The two workers plan every
cloud in turn (A B A B ...), so both see the same load; each first plans cloud 0 once, untimed
(the first plan of a process pays imports done on first use). The point clouds are made once,
by the checkout this script lives in (``bench_planner.clouds``: packed scenes of
``$SBI_GRASP_OBJECTS``' test split or the embedded set, a Dex-noise view each), and handed to
both workers, so the two sides plan the same inputs. The worker calls
``load_trained(None, model=...).posterior(P).map(seed=i)``: a checkout must have that API.

    python benchmarks/bench_side_by_side.py --a DIR --b DIR [--scenes 10]
        [--models packed_6dof ...] [--json out.json]

Prints each side's median and range and the per-cloud ratio B / A (above 1: A is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def worker(clouds_file: str, model: str) -> None:
    """Line protocol on stdin/stdout: ``i`` → plan cloud i, answer its seconds; EOF ends.

    Runs with the checkout under test first on ``PYTHONPATH``; the first line names the
    folders of the packages it imported, so the caller can check which code it runs.
    """
    import torch

    torch.set_num_threads(1)
    import inference
    import models
    import sbi_grasp
    from inference.models_store import load_trained

    pcs = np.load(clouds_file)
    trained = load_trained(None, model=model)
    dirs = [Path(m.__file__).resolve().parent for m in (inference, models, sbi_grasp)]
    print("ready", *dirs, flush=True)
    for line in sys.stdin:
        i = int(line)
        t0 = time.perf_counter()
        trained.posterior(pcs[i]).map(seed=i)
        print(f"{time.perf_counter() - t0:.6f}", flush=True)


class Side:
    """A worker process planning with the checkout ``root``."""

    def __init__(self, root: Path, clouds_file: str, model: str) -> None:
        env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", clouds_file,
               "--models", model]
        self.proc = subprocess.Popen(cmd, cwd=root, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline().split()
        expected = [str((root / name).resolve()) for name in ("inference", "models", "sbi_grasp")]
        if line[:1] != ["ready"] or line[1:] != expected:
            self.proc.kill()
            self.proc.wait()
            raise RuntimeError(f"the worker for {root} did not start with the packages "
                               f"{expected} (its first line: {' '.join(line) or 'none'})")

    def plan(self, i: int) -> float:
        self.proc.stdin.write(f"{i}\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def _checkout(path: str) -> Path:
    root = Path(path).resolve()
    if not ((root / "inference").is_dir() and (root / "sbi_grasp").is_dir()):
        raise SystemExit(f"{path} is not a checkout of this repository "
                         "(needs inference/ and sbi_grasp/)")
    return root


def side_by_side(pcs: list[np.ndarray], a: Path, b: Path, model: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        clouds_file = str(Path(tmp) / "clouds.npy")
        np.save(clouds_file, np.stack(pcs))
        sides = {}
        try:
            sides["A"] = Side(a, clouds_file, model)
            sides["B"] = Side(b, clouds_file, model)
            for s in sides.values():
                s.plan(0)  # untimed: the first plan of a process
            times = {name: [] for name in sides}
            for i in range(len(pcs)):
                for name, s in sides.items():
                    times[name].append(s.plan(i))
        finally:
            for s in sides.values():
                s.close()
    ta, tb = np.array(times["A"]), np.array(times["B"])
    ratio = tb / ta
    print(f"\n{model}: {len(pcs)} clouds, one thread, A B alternating")
    print("| side | checkout | median s | min | max |\n| --- | --- | --- | --- | --- |")
    for name, root, t in (("A", a, ta), ("B", b, tb)):
        print(f"| {name} | {root} | {np.median(t):.3f} | {t.min():.3f} | {t.max():.3f} |")
    print(f"B / A per cloud: median {np.median(ratio):.2f} (range {ratio.min():.2f}–"
          f"{ratio.max():.2f}); ratio of the medians {np.median(tb) / np.median(ta):.2f}")
    return {"a": str(a), "b": str(b), "A": ta.tolist(), "B": tb.tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", metavar="DIR", help="checkout A")
    ap.add_argument("--b", metavar="DIR", help="checkout B")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--models", nargs="+", default=["packed_6dof"])
    ap.add_argument("--json", default=None, help="write the times here")
    ap.add_argument("--worker", metavar="CLOUDS", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        worker(args.worker, args.models[0])
        return
    if args.a is None or args.b is None:
        ap.error("--a and --b are required")
    a, b = _checkout(args.a), _checkout(args.b)
    sys.path.insert(0, str(HERE.parent))
    sys.path.insert(0, str(HERE))
    from bench_planner import clouds

    pcs = clouds(args.scenes)
    out = {model: side_by_side(pcs, a, b, model) for model in args.models}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
