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
  loading a model;
* ``--profile``: one thread, one process; where the time of a default plan goes (encoding,
  candidates, ranking, the steps and, inside the steps, the density's forward pass, the ratio's
  and the prior's share of it, the backward pass and the optimiser), from timers wrapped round
  the package's functions for the duration of the run, median over the clouds after one
  untimed plan. Then, on the last cloud's 20 best candidates, the ratio's and the prior's
  forward and forward + backward alone (median of 50); with ``--compile`` also the ratio's
  forward + backward through ``torch.compile`` (its compilation time apart); with ``--paper``
  the plans use the paper's MAP settings (the first row of ``--levers``) instead of the
  default.

    python benchmarks/bench_planner.py [--scenes 10] [--compare DIR] [--levers]
        [--first-plan 3] [--profile [--compile] [--paper]] [--models packed_6dof ...]
"""

from __future__ import annotations

import argparse
import contextlib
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


class _Timers:
    """Seconds spent in wrapped functions, by the path of wrapped calls they ran under, e.g.
    ``("steps", "log joint, trace-free", "ratio forward")``."""

    def __init__(self) -> None:
        self.seconds: dict[tuple[str, ...], float] = {}
        self.stack: list[str] = []

    def wrap(self, fn, label: str):
        def timed(*args, **kwargs):
            self.stack.append(label)
            key = tuple(self.stack)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0
                self.stack.pop()
        return timed


@contextlib.contextmanager
def _timed_package(timers: _Timers):
    """Wrap the functions a plan calls with ``timers`` (restored on exit)."""
    import torch

    import inference.map as map_mod
    from inference.posterior import GraspPosterior
    from inference.vectorised import VectorisedModel
    from models.priors import OccupancyPrior
    from sbi_grasp.nets.ratio import BoundRatios

    patches = [
        (GraspPosterior, "__init__", "encode + bind ratios"),
        (GraspPosterior, "sample_proposal", "candidates (grid proposal)"),
        (GraspPosterior, "sample_prior", "candidates (exact p_0)"),
        (GraspPosterior, "grid_proposal", "grid proposal"),
        (VectorisedModel, "log_joint", "log joint, Pyro trace"),
        (GraspPosterior, "log_density", "log joint, trace-free"),
        (BoundRatios, "__call__", "ratio forward"),
        (OccupancyPrior, "log_prob", "occupancy prior forward"),
        (torch.autograd, "grad", "backward"),
        (map_mod._SiteAdam, "step", "Adam"),
        (map_mod, "_refine", "steps"),
    ]
    saved = [(obj, attr, getattr(obj, attr)) for obj, attr, _ in patches]
    try:
        for obj, attr, label in patches:
            setattr(obj, attr, timers.wrap(getattr(obj, attr), label))
        yield
    finally:
        for obj, attr, fn in saved:
            setattr(obj, attr, fn)


def _tree(keys: list[tuple[str, ...]]) -> list[tuple[str, ...]]:
    """``keys`` depth first (children after their parent, in order of appearance), with a
    ``(*parent, "rest")`` row after the children of every parent."""
    out = []

    def visit(prefix: tuple[str, ...]) -> None:
        children = [k for k in keys if len(k) == len(prefix) + 1 and k[:-1] == prefix]
        for c in children:
            out.append(c)
            visit(c)
        if children:
            out.append(prefix + ("rest",))

    visit(())
    return out


def _part(sec: dict[tuple[str, ...], float], key: tuple[str, ...]) -> float:
    """Seconds of ``key``; a ``rest`` row is its parent less the parent's other children."""
    if key[-1] != "rest":
        return sec.get(key, 0.0)
    parent = key[:-1]
    total = sec[("whole plan",)] if not parent else sec.get(parent, 0.0)
    return total - sum(v for k, v in sec.items()
                       if len(k) == len(key) and k[:-1] == parent and k != ("whole plan",))


#: Names of the plan's top-level parts in the ``--profile`` table.
_TOP_NAMES = {("log joint, Pyro trace",): "ranking (log joint, Pyro trace)",
              ("log joint, trace-free",): "trace-free density checked at the kept candidates",
              ("rest",): "rest of the plan"}


def _median_time(fn, repeats: int = 50) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def profile(pcs: list[np.ndarray], models: list[str], compile_ratio: bool,
            paper: bool = False) -> None:
    """Where the time of a plan goes (``--profile``), one thread; the default MAP settings or
    (``paper``) the paper's."""
    import torch

    from inference.models_store import load_trained

    torch.set_num_threads(1)
    for model in models:
        trained = load_trained(None, model=model)
        settings = LEVERS[0][1] if paper else {}
        trained.posterior(pcs[0]).map(seed=0, **settings)  # untimed: a process's first plan
        per_cloud, steps, keys = [], [], []
        for i, P in enumerate(pcs):
            timers = _Timers()
            with _timed_package(timers):
                t0 = time.perf_counter()
                post = trained.posterior(P)
                res = post.map(seed=i, **settings)
                total = time.perf_counter() - t0
            keys += [k for k in timers.seconds if k not in keys]
            per_cloud.append({**timers.seconds, ("whole plan",): total})
            steps.append(res["steps"])
        n_steps = np.array(steps, float)
        kind = "paper-setting" if paper else "default"
        print(f"\n{model}: where a {kind} plan's time goes, {len(pcs)} clouds, one thread "
              f"(median over clouds; steps taken: median {np.median(n_steps):.0f}, "
              f"range {n_steps.min():.0f}–{n_steps.max():.0f})")
        print("| part | median ms | range ms | ms per step (median) |")
        print("| --- | --- | --- | --- |")
        for key in [*_tree(keys), ("whole plan",)]:
            v = np.array([1e3 * _part(c, key) for c in per_cloud])
            per = (f"{np.median(v / np.maximum(n_steps, 1)):.2f}" if key[0] == "steps"
                   else "")
            name = "· " * (len(key) - 1) + _TOP_NAMES.get(key, key[-1])
            print(f"| {name} | {np.median(v):.1f} | {v.min():.1f}–{v.max():.1f} | {per} |")
        _profile_parts(post, compile_ratio)


def _profile_parts(post, compile_ratio: bool) -> None:
    """The ratio's and the prior's forward and forward + backward alone, on 20 candidates."""
    import torch

    cands = post.sample_proposal(20, seed=0)
    x0, q0 = cands["x"], cands["q"]
    dx, dq = post._site_dists()
    ratio_fns = post._ratio_fns()

    def ratio(x, q):
        h = post.module.to_grasp(x, q)
        return sum(fn(h, post.S) for fn in ratio_fns)

    def prior(x, q):
        return dx.log_prob(x) + dq.log_prob(q)

    def fwd(f):
        def run():
            x, q = x0.clone().requires_grad_(), q0.clone().requires_grad_()
            return f(x, q)
        return run

    def fwd_bwd(f):
        def run():
            x, q = x0.clone().requires_grad_(), q0.clone().requires_grad_()
            return torch.autograd.grad(f(x, q).sum(), [x, q], allow_unused=True)
        return run

    print("\nalone, 20 candidates, median of 50 (ms):")
    print("| part | forward | forward + backward | backward |\n| --- | --- | --- | --- |")
    for name, f in (("ratio (all rounds)", ratio), ("prior (occupancy + orientation)", prior)):
        a, b = _median_time(fwd(f)), _median_time(fwd_bwd(f))
        print(f"| {name} | {1e3 * a:.2f} | {1e3 * b:.2f} | {1e3 * (b - a):.2f} |")
    if compile_ratio:
        compiled = torch.compile(ratio)
        t0 = time.perf_counter()
        fwd_bwd(compiled)()
        t_compile = time.perf_counter() - t0
        eager, comp = _median_time(fwd_bwd(ratio)), _median_time(fwd_bwd(compiled))
        print(f"ratio forward + backward, torch.compile: {1e3 * comp:.2f} ms against "
              f"{1e3 * eager:.2f} ms eager (first call, compiling: {t_compile:.1f} s)")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--compare", metavar="DIR", default=None,
                        help="a checkout or a trained model to plan side by side with")
    parser.add_argument("--models", nargs="+", default=None, choices=SHIPPED)
    parser.add_argument("--levers", action="store_true")
    parser.add_argument("--first-plan", type=int, default=0, metavar="N")
    parser.add_argument("--profile", action="store_true",
                        help="where a plan's time goes (one thread)")
    parser.add_argument("--compile", action="store_true",
                        help="with --profile: also the ratio's step through torch.compile")
    parser.add_argument("--paper", action="store_true",
                        help="with --profile: the paper's MAP settings instead of the default")
    parser.add_argument("--json", default=None, help="write the compare times here")
    parser.add_argument("--worker", metavar="CLOUDS", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker(args.worker, args.models[0], args.compare)
        return
    if (args.compile or args.paper) and not args.profile:
        parser.error("--compile and --paper go with --profile")
    models = args.models or (["packed_6dof"] if args.compare and not _is_checkout(
        Path(args.compare)) else list(SHIPPED))
    pcs = clouds(args.scenes)
    if args.profile:
        profile(pcs, models, args.compile, args.paper)
        return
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
