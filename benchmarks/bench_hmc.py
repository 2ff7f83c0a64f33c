"""Effective samples per second on the von Mises–Fisher target on S^3 (κ = 10).

GeodesicHMC (many vectorised chains, exact geodesic flow) against Pyro's own route to the sphere:
NUTS on a ``ProjectedNormal`` site reparametrised by ``ProjectedNormalReparam`` (an auxiliary
Gaussian in R^4 whose direction is q). The target is a uniform prior on S^3 times the factor
exp(κ μ·q). The statistic is t = μ·q, with E[t] = I_2(κ)/I_1(κ). ESS is ArviZ's bulk ESS
(``arviz_stats.base.array_stats.ess``, rank-normalised, over all chains). Wall time includes
warm-up. Each method runs ``--repeats`` times, side by side; the table shows the median.

Two comparisons, like for like:

1. one chain each (same draws and warm-up), one thread: the samplers themselves;
2. the same wall budget on the machine's two cores: GeodesicHMC's ``--chains`` vectorised
   chains in one process with two threads, against NUTS in two processes (one chain each, one
   thread each) given as many draws as fit in the same wall time (estimated from the one-chain
   run, then measured).

    python benchmarks/bench_hmc.py [--repeats 3] [--chains 64] [--samples 500] [--warmup 200]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pyro
import pyro.distributions as dist
import scipy.special
import torch
from arviz_stats.base import array_stats
from pyro import poutine
from pyro.infer import MCMC, NUTS
from pyro.infer.reparam import ProjectedNormalReparam

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.hmc import GeodesicHMC, chains  # noqa: E402
from models.sphere import UniformSphere  # noqa: E402

KAPPA = 10.0
MU = torch.tensor([0.0, 0.6, 0.0, 0.8])


def vmf_model():
    q = pyro.sample("q", UniformSphere(4))
    pyro.factor("vmf", KAPPA * (q * MU).sum(-1))


@poutine.reparam(config={"q": ProjectedNormalReparam()})
def projected_normal_model():
    q = pyro.sample("q", dist.ProjectedNormal(torch.zeros(4)))  # uniform on S^3
    pyro.factor("vmf", KAPPA * (q * MU).sum(-1))


def ess(t: np.ndarray) -> float:
    """Bulk ESS of ``t: (chains, draws)``."""
    return float(array_stats.ess(t, chain_axis=0, draw_axis=1))


def run_geodesic(seed: int, num_chains: int, samples: int, warmup: int) -> dict:
    kernel = GeodesicHMC(vmf_model, num_chains=num_chains, num_steps=5, seed=seed)
    mcmc = MCMC(kernel, num_samples=samples, warmup_steps=warmup, disable_progbar=True)
    t0 = time.perf_counter()
    mcmc.run()
    wall = time.perf_counter() - t0
    t = (chains(mcmc)["q"] @ MU).double().numpy()
    return {"wall": wall, "draws": t.size, "ess": ess(t), "mean": float(t.mean()),
            "accept": kernel.diagnostics()["acceptance rate"]}


def run_nuts(seed: int, samples: int, warmup: int) -> dict:
    pyro.set_rng_seed(seed)
    kernel = NUTS(projected_normal_model)
    mcmc = MCMC(kernel, num_samples=samples, warmup_steps=warmup, disable_progbar=True)
    t0 = time.perf_counter()
    mcmc.run()
    wall = time.perf_counter() - t0
    x = mcmc.get_samples(group_by_chain=True)["q_normal"]
    q = x / x.norm(dim=-1, keepdim=True)
    t = (q @ MU).double().numpy()
    return {"wall": wall, "draws": t.size, "ess": ess(t), "mean": float(t.mean()),
            "accept": float(mcmc.diagnostics()["acceptance rate"]["chain 0"])}


def _nuts_worker(job: tuple[int, int, int]) -> dict:
    seed, samples, warmup = job
    torch.set_num_threads(1)
    return run_nuts(seed, samples, warmup)


def nuts_two_processes(seed: int, samples: int, warmup: int) -> dict:
    """Two NUTS chains in two processes at once; ESS over both chains, wall of the pair."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    t0 = time.perf_counter()
    with ctx.Pool(2) as pool:
        parts = pool.map(_nuts_worker, [(seed, samples, warmup), (seed + 1000, samples, warmup)])
    wall = time.perf_counter() - t0
    return {"wall": wall, "draws": 2 * samples, "ess": sum(p["ess"] for p in parts),
            "mean": float(np.mean([p["mean"] for p in parts])),
            "accept": float(np.mean([p["accept"] for p in parts]))}


def _table(title: str, rows: dict[str, list[dict]], n_chains: dict[str, int],
           truth: float) -> None:
    print(title)
    head = (f"{'method':44s} {'chains':>6s} {'draws':>7s} {'wall s':>7s} {'ESS':>8s} "
            f"{'ESS/s':>8s} {'|err|':>8s} {'accept':>7s}")
    print(head)
    print("-" * len(head))
    for name, rs in rows.items():
        med = {k: statistics.median(r[k] for r in rs) for k in ("wall", "ess", "accept")}
        err = statistics.median(abs(r["mean"] - truth) for r in rs)
        eps = statistics.median(r["ess"] / r["wall"] for r in rs)
        print(f"{name:44s} {n_chains[name]:6d} {rs[0]['draws']:7d} {med['wall']:7.2f} "
              f"{med['ess']:8.0f} {eps:8.0f} {err:8.5f} {med['accept']:7.3f}")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chains", type=int, default=64)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    truth = scipy.special.iv(2, KAPPA) / scipy.special.iv(1, KAPPA)
    print(f"vMF on S^3, kappa={KAPPA}: E[mu.q] = I2/I1 = {truth:.5f}; median of "
          f"{args.repeats} repeats (warm-up included)\n")
    # 1. One chain each, one thread.
    torch.set_num_threads(1)
    one = {"GeodesicHMC, 1 chain": [], "NUTS + ProjectedNormalReparam, 1 chain": []}
    for r in range(args.repeats):
        one["GeodesicHMC, 1 chain"].append(run_geodesic(r, 1, args.samples, args.warmup))
        one["NUTS + ProjectedNormalReparam, 1 chain"].append(
            run_nuts(r, args.samples, args.warmup))
    _table("1. one chain each, one thread", one, {k: 1 for k in one}, truth)
    # 2. The same wall budget on two cores.
    nuts_per_draw = statistics.median(r["wall"] for r in
                                      one["NUTS + ProjectedNormalReparam, 1 chain"])
    nuts_per_draw /= args.samples + args.warmup
    name_g = f"GeodesicHMC, {args.chains} chains, 1 process x 2 threads"
    name_n = "NUTS + ProjectedNormalReparam, 2 processes"
    both = {name_g: [], name_n: []}
    for r in range(args.repeats):
        torch.set_num_threads(2)
        g = run_geodesic(r, args.chains, args.samples, args.warmup)
        torch.set_num_threads(1)
        both[name_g].append(g)
        draws = max(50, int(g["wall"] / nuts_per_draw) - args.warmup)
        both[name_n].append(nuts_two_processes(r, draws, args.warmup))
    _table("2. the same wall budget on 2 cores (NUTS draws sized to GeodesicHMC's wall time; "
           "process start-up included)", both, {name_g: args.chains, name_n: 2}, truth)


if __name__ == "__main__":
    main()
