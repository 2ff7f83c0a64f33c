"""The p_t sampler against a near-exact reference, per held-out scene (issue: Table II's sampler).

For each held-out scene (VGN packed/test by default) and each proposal p_t, t ≥ 1, of a trained
model (the shipped 6-DoF model by default), ``--grasps`` grasps are drawn by ``--methods``:

* ``short``: the ``default`` preset's chains (``hmc_chains``, ``hmc_warmup``, ``hmc_steps``)
  with an i-SIR global move among ``hmc_candidates`` points after every transition whose
  candidates are exact p_0 draws (:mod:`inference.isir`, ``proposal="prior"``);
* ``mix``: the same chains with i-SIR moves whose candidates come from a kernel-mixture
  proposal fitted before the chains run (:func:`inference.isir.fit_mixture`) instead of p_0,
  as SNRE samples every round's data and Table II; ``mix-<K>``: with K candidates per move;
* ``hmc``: the same chains without the global moves (GeodesicHMC alone);
* ``long``: GeodesicHMC alone with ``--long-warmup`` warm-up steps of ``--long-steps`` leapfrog
  steps;
* ``old``: GeodesicHMC alone, 50 chains, started the way the shipped models' proposals were
  (resampling with replacement from 32 × chains prior draws; 20 warm-up steps of 4);
* ``hmc-<chains>-<warmup>-<steps>``: any other GeodesicHMC setting (to choose the preset's);
* ``reference``: sampling-importance-resampling of ``--grasps`` grasps from ``--pool`` exact
  p_0 draws weighted by the learned ratios (exact as the pool grows; its ESS is printed).

Every set is executed in the same scene. Printed per scene: the success rate, the position
spread (mean of the three coordinates' standard deviations, mm) and the orientation spread
(1 − the largest eigenvalue of the mean of q qᵀ: 0 for one orientation, 0.75 for uniform on S³);
then pooled GSR with a Wilson 95 % interval and the HMC health records
(:func:`inference.health.sampler_health`; ``r_hat_iid``, ``r_hat_iid_q95`` and
``r_hat_iid_median`` are R-hat's noise floor for exact draws of the same shape).
``--out FILE`` writes everything as JSON.

    OMP_NUM_THREADS=1 python benchmarks/bench_sampler.py --scenes 10 [--pool 200000]
        [--objects /work/shared/assets/vgn/packed] [--model-dir DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

warnings.simplefilter("ignore")


def spreads(grasps: np.ndarray) -> tuple[float, float]:
    pos = float(np.std(grasps[:, :3], axis=0).mean() * 1000)
    q = grasps[:, 3:] / np.linalg.norm(grasps[:, 3:], axis=1, keepdims=True)
    eig = np.linalg.eigvalsh(q.T @ q / len(q))
    return pos, float(1 - eig[-1])


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return math.nan, math.nan
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def reference(post, n: int, pool: int, seed: int) -> tuple[dict, float]:
    chunk = 50_000
    xs, qs, lws = [], [], []
    for k in range(-(-pool // chunk)):
        s = post.sample_prior(min(chunk, pool - k * chunk), seed=seed + k)
        with torch.no_grad():
            lws.append(post.log_ratio(post.module.to_grasp(s["x"], s["q"])).double())
        xs.append(s["x"])
        qs.append(s["q"])
    lw = torch.cat(lws)
    w = torch.softmax(lw, 0)
    ess = float(1 / (w * w).sum())
    idx = torch.multinomial(w, n, replacement=True,
                            generator=torch.Generator().manual_seed(seed))
    return {"x": torch.cat(xs)[idx], "q": torch.cat(qs)[idx]}, ess


def hmc(post, n: int, chains: int, warmup: int, steps: int, seed: int, old_start: bool,
        candidates: int = 1, proposal: str = "prior", mixture: dict | None = None):
    from inference.health import sampler_health
    from inference.isir import sample_with_global_moves

    chains = min(chains, n)
    draws = math.ceil(n / chains)
    if candidates > 1:
        grouped, info = sample_with_global_moves(post, draws, num_chains=chains,
                                                 warmup_steps=warmup, num_steps=steps,
                                                 candidates=candidates, seed=seed,
                                                 proposal=proposal, mixture=mixture)
        health = sampler_health((info["kernel"], grouped, warmup), info["init"])
        health["global_moves_accepted"] = info["moved"]
        if "stage_ess" in info["proposal"]:
            health["mixture_relative_ess"] = info["proposal"]["stage_ess"]
        sites = {k: v.reshape(-1, *v.shape[2:]) for k, v in grouped.items()}
        keep = torch.as_tensor(np.random.default_rng(seed).permutation(draws * chains)[:n])
        return {k: sites[k][keep] for k in ("x", "q")}, health
    if old_start:  # the former start: resampling with replacement
        prior = post.sample_prior(32 * chains, seed=seed)
        with torch.no_grad():
            lw = post.log_ratio(post.module.to_grasp(prior["x"], prior["q"]))
        idx = torch.multinomial(torch.softmax(lw, 0), chains, replacement=True,
                                generator=torch.Generator().manual_seed(seed))
        init = {k: v[idx] for k, v in prior.items()}
        w = torch.softmax(lw.double(), 0)
        info = {"sir_ess": float(1 / (w * w).sum()),
                "distinct_starts": int(torch.unique(idx).numel())}
        from pyro.infer import MCMC

        from inference.hmc import GeodesicHMC
        from inference.hmc import chains as by_chain

        kernel = GeodesicHMC(post.conditioned_model(), step_size=0.05, num_steps=steps,
                             num_chains=chains, init_params=init, seed=seed)
        mcmc = MCMC(kernel, num_samples=draws, warmup_steps=warmup, disable_progbar=True)
        mcmc.run()
        sites = {k: v.reshape(-1, *v.shape[2:]) for k, v in by_chain(mcmc).items()}
    else:
        sites, mcmc = post.sample(draws, num_chains=chains, warmup_steps=warmup,
                                  num_steps=steps, seed=seed, return_mcmc=True)
        info = post.last_init
    keep = torch.as_tensor(np.random.default_rng(seed).permutation(draws * chains)[:n])
    return {k: sites[k][keep] for k in ("x", "q")}, sampler_health(mcmc, info)


def main() -> None:
    from inference.health import merge_health
    from inference.models_store import load_trained
    from inference.posterior import sites_to_grasps
    from inference.snre import PRESETS
    from sbi_grasp.data.generate import SceneSimulator, SimulationConfig, scene_rng
    from sbi_grasp.sim.gripper import GraspSimulator

    default = PRESETS["default"]
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--grasps", type=int, default=150)
    parser.add_argument("--pool", type=int, default=200_000)
    parser.add_argument("--objects", default="/work/shared/assets/vgn/packed")
    parser.add_argument("--model-dir", default=None, help="default: the shipped packed_6dof")
    parser.add_argument("--chains", type=int, default=default["hmc_chains"])
    parser.add_argument("--warmup", type=int, default=default["hmc_warmup"])
    parser.add_argument("--steps", type=int, default=default["hmc_steps"])
    parser.add_argument("--long-warmup", type=int, default=400)
    parser.add_argument("--long-steps", type=int, default=10)
    parser.add_argument("--candidates", type=int, default=default["hmc_candidates"])
    parser.add_argument("--methods", default="short,hmc,old,long,reference",
                        help="comma-separated; also hmc-<chains>-<warmup>-<leapfrog steps>, "
                             "mix, mix-<candidates>")
    parser.add_argument("--mix-stages", type=int, default=3, help="fit_mixture's stages")
    parser.add_argument("--mix-pool", type=int, default=8192, help="fit_mixture's pool")
    parser.add_argument("--rounds", default=None, help="proposals p_t to test, e.g. 2 (all)")
    parser.add_argument("--seed", type=int, default=1234)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    trained = load_trained(args.model_dir)
    methods = args.methods.split(",")
    sim = SceneSimulator(SimulationConfig(objects=args.objects, split="test", seed=args.seed))
    rounds = (range(1, len(trained.ratios) + 1) if args.rounds is None
              else [int(t) for t in args.rounds.split(",")])
    rows = []
    t_start = time.perf_counter()
    for i in range(args.scenes):
        rng = scene_rng(args.seed, i)
        scene, points, _ = sim.observe(rng)
        hand = GraspSimulator(sim.world)  # one hand per scene: every set runs on the same one
        for t in rounds:
            post = trained.posterior(points, rounds=t)
            for m in methods:
                seed = 1000 * i + t
                t0 = time.perf_counter()
                if m == "reference":
                    sites, ess = reference(post, args.grasps, args.pool, seed)
                    health = {"sir_ess": ess}
                else:
                    c, w, s = ((args.chains, args.long_warmup, args.long_steps) if m == "long"
                               else (args.chains, args.warmup, args.steps))
                    if m == "old":
                        c, w, s = 50, 20, 4
                    if m.startswith("hmc-"):  # hmc-<chains>-<warmup>-<leapfrog steps>
                        c, w, s = (int(v) for v in m.split("-")[1:])
                    k = args.candidates if m in ("short", "mix") else 1
                    if m.startswith("mix-"):
                        k = int(m.split("-")[1])
                    proposal = "mixture" if m.startswith("mix") else "prior"
                    sites, health = hmc(post, args.grasps, c, w, s, seed, m == "old", k,
                                        proposal, {"stages": args.mix_stages,
                                                   "pool": args.mix_pool})
                seconds = time.perf_counter() - t0
                g = sites_to_grasps(sites["x"], sites["q"]).double().numpy()
                ok = np.asarray(hand.execute(g, scene.object_ids,
                                             **scene.grasp_dynamics()).success, bool)
                pos, ori = spreads(g)
                rows.append({"scene": i, "proposal": f"p{t}", "method": m,
                             "successes": int(ok.sum()), "grasps": len(ok),
                             "position_spread_mm": pos, "orientation_spread": ori,
                             "seconds": seconds, "health": health})
                print(f"scene {i:2d} p{t} {m:<9} GSR {ok.mean():6.1%}  pos {pos:5.1f} mm  "
                      f"ori {ori:.3f}  {seconds:6.1f} s  "
                      + " ".join(f"{k}={v:.3g}" for k, v in health.items()
                                 if k in ("r_hat_max", "r_hat_iid", "global_moves_accepted",
                                          "mixture_relative_ess", "sir_ess")),
                      flush=True)
    sim.close()
    print(f"\n{args.scenes} scenes, {time.perf_counter() - t_start:.0f} s")
    print(f"{'proposal':<8} {'method':<10} {'GSR':>6} {'95 % interval':>15} "
          f"{'pos mm':>7} {'ori':>6} {'|ΔGSR| vs ref (scene mean)':>27}  health")
    summary = {}
    for t in rounds:
        ref = {r["scene"]: r["successes"] / r["grasps"] for r in rows
               if r["proposal"] == f"p{t}" and r["method"] == "reference"}
        for m in methods:
            sel = [r for r in rows if r["proposal"] == f"p{t}" and r["method"] == m]
            k, n = sum(r["successes"] for r in sel), sum(r["grasps"] for r in sel)
            lo, hi = wilson(k, n)
            dev = [abs(r["successes"] / r["grasps"] - ref[r["scene"]]) for r in sel
                   if r["scene"] in ref]
            health = (merge_health([r["health"] for r in sel]) if m != "reference" else
                      {"sir_ess": float(np.min([r["health"]["sir_ess"] for r in sel]))})
            entry = {"gsr": k / n, "interval": [lo, hi],
                     "position_spread_mm": float(np.mean([r["position_spread_mm"]
                                                          for r in sel])),
                     "orientation_spread": float(np.mean([r["orientation_spread"]
                                                          for r in sel])),
                     "abs_gsr_deviation_from_reference": float(np.mean(dev)) if dev else None,
                     "seconds_per_scene": float(np.median([r["seconds"] for r in sel])),
                     "health": health}
            summary[f"p{t}/{m}"] = entry
            hs = " ".join(f"{key}={val:.3g}" for key, val in health.items()
                          if key in ("r_hat_max", "r_hat_median", "r_hat_iid",
                                     "r_hat_iid_q95", "r_hat_iid_median", "ess_bulk_min",
                                     "sir_ess", "accept_mean", "global_moves_accepted"))
            print(f"p{t:<7} {m:<10} {k / n:6.1%} [{lo:5.1%}, {hi:5.1%}] "
                  f"{entry['position_spread_mm']:7.1f} {entry['orientation_spread']:6.3f} "
                  f"{entry['abs_gsr_deviation_from_reference'] or 0:27.3f}  {hs}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                   "rows": rows, "summary": summary}, indent=1))
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
