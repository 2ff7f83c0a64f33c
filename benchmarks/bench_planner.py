"""Planning time per grasp with the shipped models (the whole plan: encode, candidates, ranking,
refinement).

Point clouds come from packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS, test split,
or the embedded set), the same for every mode. Modes:

* default: the median over scenes for 1 and 2 torch threads, every shipped model;
* ``--compare DIR``: one thread, side by side. ``DIR`` is either a checkout of this repository
  (a folder with ``inference/`` and ``sbi_grasp/``, e.g. ``git archive <commit> | tar -x -C
  DIR``; it plans with its own code and its own shipped models) or a trained model (an SNRE run
  directory or a model folder, planned with this checkout's code). Two worker processes, one
  per side, plan every cloud in turn (A B A B ...), so that both see the same load; the table
  gives each side's median and range and the per-cloud ratio baseline / this;
* ``--levers``: one thread, one process; every cloud is planned with each MAP setting in turn,
  from the paper's (exact p_0 candidates, 100 steps of lr 0.01 through a Pyro trace) to the
  default, one change at a time;
* ``--first-plan N``: N fresh processes per side (with ``--compare DIR``, a checkout, also
  that side; then no side-by-side run), each timing its first and its next three plans after
  loading a model.

    python benchmarks/bench_planner.py [--scenes 10] [--compare DIR] [--levers]
        [--first-plan 3] [--models packed_6dof ...]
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

SHIPPED = ("packed_6dof", "packed_6dof_topdown", "topdown_4dof")

#: MAP settings from the paper's to the default, one change at a time (``--levers``).
LEVERS = (
    ("paper: p_0 candidates, 100 steps, lr 0.01, Pyro trace",
     dict(proposal="prior", num_steps=100, patience=None, lr=0.01, trace_free=False)),
    ("+ grid proposal", dict(proposal="grid", num_steps=100, patience=None, lr=0.01,
                             trace_free=False)),
    ("+ step rule: lr x 0.003, q 0.1, 30 steps",
     dict(proposal="grid", num_steps=30, patience=None, lr={"x": 0.003, "q": 0.1},
          trace_free=False)),
    ("+ early stop (patience 5)", dict(proposal="grid", num_steps=30, patience=5,
                                       lr={"x": 0.003, "q": 0.1}, trace_free=False)),
    ("+ trace-free density (the default)", dict()),
)


def clouds(n: int) -> list[np.ndarray]:
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    out = []
    objects = object_set(None, "test")
    intr = CameraIntrinsics()
    with World() as world:
        for i in range(n):
            rng = np.random.default_rng(1000 + i)
            build_scene(world, objects, rng, n_objects=5)
            T = sample_viewpoint(rng)
            depth = DexNoise().apply(render_depth(world, intr, T), rng)
            out.append(point_cloud(depth, intr.K, T, rng))
    return out


def _is_checkout(path: Path) -> bool:
    return (path / "inference").is_dir() and (path / "sbi_grasp").is_dir()


def worker(clouds_file: str, model: str, model_dir: str | None) -> None:
    """Line protocol on stdin/stdout: ``i`` → plan cloud i, answer its seconds; EOF ends."""
    import torch

    torch.set_num_threads(1)
    from inference.models_store import load_trained

    pcs = np.load(clouds_file)
    trained = load_trained(model_dir, model=model)
    print("ready", flush=True)
    for line in sys.stdin:
        i = int(line)
        t0 = time.perf_counter()
        trained.posterior(pcs[i]).map(seed=i)
        print(f"{time.perf_counter() - t0:.6f}", flush=True)


class _Worker:
    def __init__(self, root: Path, clouds_file: str, model: str, model_dir: str | None) -> None:
        env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", clouds_file,
               "--models", model]
        if model_dir is not None:
            cmd += ["--compare", model_dir]
        self.proc = subprocess.Popen(cmd, cwd=root, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"worker in {root} did not start")

    def plan(self, i: int) -> float:
        self.proc.stdin.write(f"{i}\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def _sides(baseline: str | None, model: str) -> dict[str, tuple[Path, str | None]]:
    here = Path(__file__).resolve().parents[1]
    sides = {"this checkout": (here, None)}
    if baseline is not None:
        b = Path(baseline).resolve()
        sides[f"baseline {baseline}"] = (b, None) if _is_checkout(b) else (here, str(b))
    return sides


def compare(pcs: list[np.ndarray], baseline: str, models: list[str]) -> dict:
    """Alternating side-by-side MAP times of this checkout and ``baseline``."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        clouds_file = str(Path(tmp) / "clouds.npy")
        np.save(clouds_file, np.stack(pcs))
        for model in models:
            sides = _sides(baseline, model)
            workers = {name: _Worker(root, clouds_file, model, md)
                       for name, (root, md) in sides.items()}
            try:
                for w in workers.values():
                    w.plan(0)  # warm-up: the first plan of a process
                times = {name: [] for name in workers}
                for i in range(len(pcs)):
                    for name, w in workers.items():
                        times[name].append(w.plan(i))
            finally:
                for w in workers.values():
                    w.close()
            this, base = (np.array(t) for t in times.values())
            ratio = base / this
            out[model] = {"this": this.tolist(), "baseline": base.tolist()}
            print(f"\n{model}: {len(pcs)} clouds, one thread, alternating")
            print(f"{'side':<40} {'median s':>9} {'min':>7} {'max':>7}")
            for name, t in times.items():
                t = np.array(t)
                print(f"{name:<40} {np.median(t):9.3f} {t.min():7.3f} {t.max():7.3f}")
            print(f"{'ratio baseline / this (per cloud)':<40} {np.median(ratio):9.2f} "
                  f"{ratio.min():7.2f} {ratio.max():7.2f}")
    return out


def levers(pcs: list[np.ndarray], models: list[str]) -> None:
    """Each MAP setting of ``LEVERS`` on every cloud in turn, one process, one thread."""
    import torch

    from inference.models_store import load_trained

    torch.set_num_threads(1)
    for model in models:
        trained = load_trained(None, model=model)
        trained.posterior(pcs[0]).map(seed=0)  # warm-up
        times = {name: [] for name, _ in LEVERS}
        lps = {name: [] for name, _ in LEVERS}
        steps = {name: [] for name, _ in LEVERS}
        for i, P in enumerate(pcs):
            for name, kw in LEVERS:
                t0 = time.perf_counter()
                res = trained.posterior(P).map(seed=i, **kw)
                times[name].append(time.perf_counter() - t0)
                lps[name].append(float(res["log_prob"]))
                steps[name].append(res["steps"])
        print(f"\n{model}: {len(pcs)} clouds, one thread, settings alternating per cloud")
        print(f"{'setting':<56} {'median s':>9} {'range':>13} {'gain':>6} {'steps':>6} "
              f"{'Δ log p':>8}")
        prev = ref = None
        for name, _ in LEVERS:
            t = np.array(times[name])
            gain = "" if prev is None else f"{np.median(prev / t):6.2f}"
            dlp = 0.0 if ref is None else float(np.median(np.array(lps[name]) - ref))
            print(f"{name:<56} {np.median(t):9.3f} {t.min():6.3f}–{t.max():6.3f} {gain:>6} "
                  f"{np.median(steps[name]):6.0f} {dlp:+8.3f}")
            prev = t
            ref = np.array(lps[name]) if ref is None else ref
        t0, t1 = np.array(times[LEVERS[0][0]]), np.array(times[LEVERS[-1][0]])
        print(f"{'all levers (first / last, per cloud)':<56} {np.median(t0 / t1):9.2f} "
              f"{(t0 / t1).min():6.2f}–{(t0 / t1).max():6.2f}")


_FIRST = """
import sys, time
import numpy as np
import torch
torch.set_num_threads(1)
from inference.models_store import load_trained
pcs = np.load(sys.argv[1])
trained = load_trained(None, model=sys.argv[2])
out = []
for i in range(4):
    t0 = time.perf_counter()
    trained.posterior(pcs[i % len(pcs)]).map(seed=i)
    out.append(time.perf_counter() - t0)
print(" ".join(f"{t:.4f}" for t in out))
"""


def first_plan(pcs: list[np.ndarray], baseline: str | None, runs: int, model: str) -> None:
    """First plan of a fresh process (after loading the model) against its later plans."""
    with tempfile.TemporaryDirectory() as tmp:
        clouds_file = str(Path(tmp) / "clouds.npy")
        np.save(clouds_file, np.stack(pcs[:4]))
        sides = {name: root for name, (root, md) in _sides(baseline, model).items()
                 if md is None}
        res = {name: [] for name in sides}
        for _ in range(runs):
            for name, root in sides.items():
                env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
                line = subprocess.run([sys.executable, "-c", _FIRST, clouds_file, model],
                                      cwd=root, env=env, capture_output=True, text=True,
                                      check=True).stdout.split()
                res[name].append([float(v) for v in line])
    print(f"\nfirst plan of a process ({model}, {runs} processes per side, one thread)")
    print(f"{'side':<40} {'first s':>8} {'later s':>8} {'first − later':>14}")
    for name, rows in res.items():
        rows = np.array(rows)
        first, later = np.median(rows[:, 0]), np.median(rows[:, 1:])
        print(f"{name:<40} {first:8.3f} {later:8.3f} {first - later:14.3f}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--compare", metavar="DIR", default=None,
                        help="a checkout or a trained model to plan side by side with")
    parser.add_argument("--models", nargs="+", default=None, choices=SHIPPED)
    parser.add_argument("--levers", action="store_true")
    parser.add_argument("--first-plan", type=int, default=0, metavar="N")
    parser.add_argument("--json", default=None, help="write the compare times here")
    parser.add_argument("--worker", metavar="CLOUDS", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker(args.worker, args.models[0], args.compare)
        return
    models = args.models or (["packed_6dof"] if args.compare and not _is_checkout(
        Path(args.compare)) else list(SHIPPED))
    pcs = clouds(args.scenes)
    if args.levers:
        levers(pcs, models)
    if args.first_plan:
        for model in models:
            first_plan(pcs, args.compare, args.first_plan, model)
    if args.compare is not None and not args.first_plan:
        out = compare(pcs, args.compare, models)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
    if args.levers or args.first_plan or args.compare is not None:
        return
    import torch

    from inference.models_store import load_trained

    print(f"{'model':<22} {'threads':>7} {'MAP median s':>13} {'min':>6} {'max':>6}")
    for name in models:
        trained = load_trained(None, model=name)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            times = []
            for i, P in enumerate(pcs):
                t0 = time.perf_counter()
                trained.posterior(P).map(seed=i)
                times.append(time.perf_counter() - t0)
            print(f"{name:<22} {threads:>7} {np.median(times):13.3f} {min(times):6.3f} "
                  f"{max(times):6.3f}")


if __name__ == "__main__":
    main()
