"""The mixture-move sampler against large-pool SIR on real p_t targets: are the chains exact?

For each held-out scene (VGN packed/test by default; seed ``--seed``), ``E[log R]`` and
``E[x]`` (cm) of the shipped 6-DoF model's p_``--round`` are estimated twice:

* sampling-importance weights of ``--pool`` exact p_0 draws (near-exact as the pool grows; the
  standard error uses the weights' effective sample size);
* ``--chains`` chains × ``--draws`` draws of GeodesicHMC with mixture i-SIR moves
  (:func:`inference.isir.sample_with_global_moves`, K = ``--candidates``), the standard error
  from the spread of the chain means.

Printed per scene: both estimates, their standard errors and the z-score of the difference
(|z| < 2 for most rows when the sampler is exact).

    OMP_NUM_THREADS=1 python benchmarks/bench_sampler_exactness.py --scenes 1,2
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import torch

warnings.simplefilter("ignore")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="1,2", help="comma-separated scene indices")
    ap.add_argument("--objects", default="/work/shared/assets/vgn/packed")
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--round", type=int, default=2, help="t of p_t (ratios used)")
    ap.add_argument("--pool", type=int, default=200_000)
    ap.add_argument("--chains", type=int, default=10)
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--candidates", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from inference.isir import sample_with_global_moves
    from inference.models_store import load_trained
    from sbi_grasp.data.generate import SceneSimulator, SimulationConfig, scene_rng

    trained = load_trained(None)
    sim = SceneSimulator(SimulationConfig(objects=args.objects, split="test", seed=args.seed))
    names = ["log R", "x cm", "y cm", "z cm"]
    try:
        for i in (int(a) for a in args.scenes.split(",")):
            _, points, _ = sim.observe(scene_rng(args.seed, i))
            post = trained.posterior(points, rounds=args.round)
            lrs, xs = [], []
            chunk = 50_000
            for k in range(math.ceil(args.pool / chunk)):
                s = post.sample_prior(min(chunk, args.pool - k * chunk), seed=900 + k)
                with torch.no_grad():
                    lrs.append(post.log_ratio(post.module.to_grasp(s["x"], s["q"])).double())
                xs.append(s["x"].double())
            lr, x = torch.cat(lrs), torch.cat(xs)
            w = torch.softmax(lr, 0)
            ess = float(1 / (w * w).sum())
            f = torch.cat([lr[:, None], x * 100], 1)
            ref = (w[:, None] * f).sum(0)
            se_ref = (w[:, None] * (f - ref) ** 2).sum(0).sqrt() / math.sqrt(ess)

            t0 = time.perf_counter()
            g, info = sample_with_global_moves(post, args.draws, num_chains=args.chains,
                                               warmup_steps=20, num_steps=4,
                                               candidates=args.candidates, seed=77,
                                               proposal="mixture")
            secs = time.perf_counter() - t0
            flat_x = g["x"].reshape(-1, 3)
            flat_q = g["q"].reshape(-1, g["q"].shape[-1])
            with torch.no_grad():
                clr = post.log_ratio(post.module.to_grasp(flat_x, flat_q)).double()
            cf = torch.cat([clr.reshape(args.chains, -1)[..., None], g["x"].double() * 100], -1)
            per_chain = cf.mean(1)
            est, se_c = per_chain.mean(0), per_chain.std(0) / math.sqrt(args.chains)
            z = (est - ref) / torch.sqrt(se_c ** 2 + se_ref ** 2)
            print(f"scene {i}: SIR ESS {ess:.0f}; chains {secs:.0f} s, moves accepted "
                  f"{info['moved']:.2f}")
            for name, a, b, sa, sb, zz in zip(names, ref, est, se_ref, se_c, z, strict=True):
                print(f"  {name:6s} SIR {a:8.3f} ± {sa:.3f}   chains {b:8.3f} ± {sb:.3f}   "
                      f"z {zz:+.2f}")
    finally:
        sim.close()


if __name__ == "__main__":
    main()
