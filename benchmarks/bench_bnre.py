"""Round 0 of an SNRE run trained again with the balanced loss (BNRE) on the same data.

    OMP_NUM_THREADS=1 python benchmarks/bench_bnre.py RUN_DIR OUT [--loss bnre] [--lam 100]
        [--eval-data DIR ...] [--name NAME] [--threads 1]

``RUN_DIR`` is an SNRE run directory whose round 0 is finished (``round-0/ratio.pt``); it is
only read. ``OUT`` receives two run directories with round 0 only, both loadable by
``sbi-grasp calibrate --model-dir`` and ``inference.models_store.load_trained``:

* ``OUT/nre/``: the run's own round 0 (``config.json``, ``occupancy/net.pt``,
  ``round-0/ratio.pt`` copied);
* ``OUT/<name>/`` (default ``<loss>``): the same occupancy network and round-0 data, a ratio
  ensemble trained by :func:`inference.nre.train_ensemble` exactly as ``run_snre`` trains
  round 0 (the run's members, epochs, batch size, patience and seed) except for ``loss`` (and
  ``lam``). With ``--loss nre`` it reproduces the run's ``round-0/ratio.pt`` bit for bit.

The round-0 data are copied to ``OUT/data/round-0`` first (the source run may go on and is
never written). Then both ensembles, and each member, are scored with the plain NRE
binary cross-entropy (the BNRE penalty left out) and the balance
``E_joint[σ(ℓ)] + E_marginal[σ(ℓ)] − 1`` on the run's validation scenes (the scene split
``run_snre`` used) and on every ``--eval-data`` dataset (e.g. a calibration's ``data/p0``: fresh
held-out scenes with p_0 grasps), with the same marginal pairings for both (``--pairings``
random pairings averaged). Added to ``OUT/scores.json`` (one entry per variant) and printed.
Copies and training are skipped when their output exists (the scores are recomputed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch


def _copy(src: Path, dst: Path) -> None:
    if dst.exists():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    if src.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
    else:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _round0_dir(root: Path, config: dict, occ_src: Path) -> None:
    (root / "round-0").mkdir(parents=True, exist_ok=True)
    _copy(occ_src, root / "occupancy" / "net.pt")
    (root / "config.json").write_text(json.dumps(config, indent=2))


@torch.no_grad()
def _scores(ensemble, occ, points, grasps, success, scenes: np.ndarray, pairings: int,
            seed: int) -> dict:
    """Plain NRE BCE and balance of the ensemble and of each member on ``scenes``."""
    from inference.nre import NRELoss, encode_scenes, marginal_pairing

    crit = NRELoss()
    pts = points[torch.as_tensor(scenes)]
    g, s = grasps[torch.as_tensor(scenes)], success[torch.as_tensor(scenes)].float()
    planes = encode_scenes(occ, pts)
    n, M = g.shape[:2]
    rng = np.random.default_rng(seed)
    names = ["ensemble"] + [f"member-{i}" for i in range(len(ensemble.members))]
    sums = {k: {"bce": 0.0, "balance": 0.0, "accuracy": 0.0} for k in names}
    for _ in range(pairings):
        order, partner = marginal_pairing(n, M, rng)
        lj = {k: [] for k in names}
        lm = {k: [] for k in names}
        for a in range(0, n, 4):
            sl = slice(a, a + 4)
            rows = torch.arange(a, min(a + 4, n))[:, None]
            o, p = torch.as_tensor(order[sl]), torch.as_tensor(partner[sl])
            h = g[rows, o]
            sub = planes.select(rows[:, 0])
            for kind, S in (("j", s[rows, o]), ("m", s[rows, p])):
                logs = ensemble.member_log_ratios(sub, h, S, validate=False)
                ens = torch.logsumexp(logs, 0) - np.log(len(ensemble.members))
                for k, v in zip(names, [ens, *logs], strict=True):
                    (lj if kind == "j" else lm)[k].append(v.reshape(-1))
        for k in names:
            j, m = torch.cat(lj[k]).double(), torch.cat(lm[k]).double()
            sums[k]["bce"] += float(crit(j, m)) / pairings
            sums[k]["balance"] += float(torch.sigmoid(j).mean() + torch.sigmoid(m).mean()
                                        - 1) / pairings
            sums[k]["accuracy"] += float(((j > 0).double().mean() + (m < 0).double().mean())
                                         / 2) / pairings
    sums["pairs"] = int(n * M)
    sums["scenes"] = int(n)
    return sums


def main() -> None:
    from inference.nre import train_ensemble
    from inference.occupancy import split_scenes
    from inference.posterior import load_model_module
    from inference.snre import _tensors
    from sbi_grasp.data.generate import load_dataset
    from sbi_grasp.nets.checkpoint import load_checkpoint, save_checkpoint
    from sbi_grasp.nets.ratio import RatioConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--loss", default="bnre", choices=["nre", "bnre"])
    ap.add_argument("--lam", type=float, default=100.0)
    ap.add_argument("--eval-data", type=Path, nargs="*", default=[])
    ap.add_argument("--pairings", type=int, default=4)
    ap.add_argument("--name", default=None,
                    help="folder of the retrained variant (default: the loss, and λ if not 100)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    src, out = args.run_dir, args.out
    config = json.loads((src / "config.json").read_text())
    if not (src / "round-0" / "ratio.pt").exists():
        raise SystemExit(f"{src} has no finished round 0 (round-0/ratio.pt)")
    _copy(src / "round-0" / "data", out / "data" / "round-0")
    _round0_dir(out / "nre", config, src / "occupancy" / "net.pt")
    _copy(src / "round-0" / "ratio.pt", out / "nre" / "round-0" / "ratio.pt")
    name = args.name or (args.loss if args.lam == 100.0 else f"{args.loss}-lam{args.lam:g}")
    if name == "nre":
        raise SystemExit("OUT/nre holds the run's own round 0: give the variant another --name")
    _round0_dir(out / name, {**config, "loss": args.loss}, src / "occupancy" / "net.pt")

    module = load_model_module(config["model"])
    occ, _, _ = load_checkpoint(out / "nre" / "occupancy" / "net.pt", kind="ConvOccupancyNet")
    data = load_dataset(out / "data" / "round-0")
    points, grasps, success = _tensors(data, module.DOF)
    seed = int(np.random.SeedSequence(config["seed"]).generate_state(8)[3])  # run_snre, t = 0
    ratio_path = out / name / "round-0" / "ratio.pt"
    if not ratio_path.exists():
        t0 = time.perf_counter()
        ens = train_ensemble(RatioConfig.for_occupancy(occ.config, dof=module.DOF), occ, points,
                             grasps, success, n_members=config["members"], seed=seed,
                             progress=False, epochs=config["epochs"],
                             batch_size=config["batch_size"], patience=config["patience"],
                             loss=args.loss, lam=args.lam)
        hist = ens.training_histories
        save_checkpoint(ratio_path, ens, ens.config, extra={"round": 0})
        (out / name / "metrics.json").write_text(json.dumps(
            {"round-0": {"seconds": time.perf_counter() - t0, "histories": hist,
                         "loss": args.loss, "lam": args.lam}}, indent=1, default=str))
        print(f"trained {name} round 0 in {time.perf_counter() - t0:.0f} s "
              f"(best epochs {[h['best_epoch'] for h in hist]})", flush=True)
    _, val = split_scenes(len(points), 0.1, np.random.default_rng(seed))
    sets = {"validation (run's split)": (points, grasps, success, val)}
    for d in args.eval_data:
        e = load_dataset(d)
        sets[str(d)] = (*_tensors(e, module.DOF), np.arange(len(e["points"])))
    score_path = out / "scores.json"
    scores = json.loads(score_path.read_text()) if score_path.exists() else {}
    for variant in ("nre", name):
        ens = load_checkpoint(out / variant / "round-0" / "ratio.pt", kind="RatioEnsemble")[0]
        scores[variant] = {}
        for label, (p, g, s, idx) in sets.items():
            scores[variant][label] = _scores(ens, occ, p, g, s, idx, args.pairings, seed=1)
            r = scores[variant][label]
            members = [r[f"member-{i}"]["bce"] for i in range(len(ens.members))]
            print(f"{variant:>5} on {label}: {r['scenes']} scenes, {r['pairs']} pairs; ensemble "
                  f"BCE {r['ensemble']['bce']:.4f}, balance {r['ensemble']['balance']:+.4f}, "
                  f"accuracy {r['ensemble']['accuracy']:.3f}; members' BCE "
                  f"{' '.join(f'{b:.4f}' for b in members)} (mean {np.mean(members):.4f})",
                  flush=True)
    score_path.write_text(json.dumps(scores, indent=1))


if __name__ == "__main__":
    main()
