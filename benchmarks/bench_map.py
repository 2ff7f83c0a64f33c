"""Wall time of ``map_estimate`` (1800 candidates, top 20, 100 RiemannianAdam steps).

The default model stands in for a grasp model: x uniform in the 0.3 m workspace box, q uniform
on S^3, and a ``pyro.factor`` computed by a small MLP (7 → 256 → 256 → 1, SiLU, fixed random
weights) on h = (x, q) — about the cost of a small ratio network on 1800 × 7 inputs. Any model
can be timed with ``--model package.module:function`` (a Pyro model with no arguments). The
first call is a warm-up (lazy initialisation); the table shows the median of ``--repeats``.

    python benchmarks/bench_map.py [--repeats 5] [--model models.foo:model]
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time
from pathlib import Path

import pyro
import pyro.distributions as dist
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.map import map_estimate  # noqa: E402
from models.sphere import UniformSphere  # noqa: E402


def make_mlp_model(hidden: int = 256, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(7, hidden), torch.nn.SiLU(),
                              torch.nn.Linear(hidden, hidden), torch.nn.SiLU(),
                              torch.nn.Linear(hidden, 1))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) / p.shape[-1] ** 0.5)
    net.requires_grad_(False)
    lower, upper = torch.zeros(3), torch.full((3,), 0.3)

    def model():
        x = pyro.sample("x", dist.Uniform(lower, upper).to_event(1))
        q = pyro.sample("q", UniformSphere(4))
        pyro.factor("ratio", net(torch.cat([x, q], -1)).squeeze(-1))

    return model


def load_model(spec: str):
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--model", default=None, help="package.module:function (default: MLP)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = make_mlp_model() if args.model is None else load_model(args.model)
    map_estimate(model, seed=0)  # warm-up
    walls, lps = [], []
    for r in range(args.repeats):
        t0 = time.perf_counter()
        out = map_estimate(model, num_candidates=1800, top_k=20, num_steps=100, seed=r + 1)
        walls.append(time.perf_counter() - t0)
        lps.append(float(out["log_prob"]))
    name = "MLP 7-256-256-1" if args.model is None else args.model
    print(f"map_estimate: 1800 candidates, top 20, 100 steps; torch threads "
          f"{torch.get_num_threads()}; {args.repeats} repeats after one warm-up")
    head = f"{'model':28s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'best log p':>11s}"
    print(head)
    print("-" * len(head))
    print(f"{name:28s} {statistics.median(walls):9.3f} {min(walls):7.3f} {max(walls):7.3f} "
          f"{statistics.median(lps):11.3f}")


if __name__ == "__main__":
    main()
