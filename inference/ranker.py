"""A ranking round: the planner's own candidates, labelled by the simulator.

SNRE's rounds learn p(S=1 | h, P) where their proposals put grasps: p_0 and the tempered
posterior. The planner does not execute draws of either: it executes one of the MAP's refined
candidates (and their top-down copies) that its checks pass, backed off along their approach.
Some candidate of that list lifts an object in nearly every view, the first one in about four
of five (BENCHMARKS.md, "Re-ranking the checked candidates"): what misses is the order among
them.

This module learns that order where the planner works:

* :func:`collect` runs clutter-removal rounds on *training* objects with the pipeline of a
  preset (:mod:`inference.pipeline`: its proposers and checks, any ranker left out; default
  ``checked``), executes every candidate of every view in the simulator (each from the same
  state, the strict contact rule), then executes the pipeline's choice and goes on. One file
  per round (``<scenario>/round<r>.npz``, written under a temporary name and renamed), so a
  killed collection resumes.
* :func:`train_ranker` trains a ratio ensemble r̂_c on those views (the networks and loss of
  :func:`inference.nre.train_ensemble`): within a view all candidates come from the same
  proposal, so r̂_c orders them as p(S=1 | h, P) does.
* the ranking stage of a preset (``"ranker": "ranker.pt"``,
  :class:`inference.pipeline.RankerScore`) orders the passed candidates by r̂_c less a
  clearance term.

    python -m inference.ranker collect --objects ../shared/assets/vgn/pile --scenario packed \\
        --rounds 0:200 --out runs/ranker/data
    python -m inference.ranker train runs/ranker/data --out runs/ranker/ranker.pt
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["collect", "load_views", "train_ranker", "load_ranker", "shipped_ranker",
           "occupancy_digest", "check_ranker_model", "RANK_SEED",
           "CLEARANCE_MARGIN", "CLEARANCE_WEIGHT", "abstained_rounds"]

#: The root seed of the collection's rounds (apart from evaluation's seeds 0, 1, ...).
RANK_SEED = 1000
#: The clearance term of the ranking stage (:class:`inference.pipeline.RankerScore`): how far
#: (m) around the hand's swept boxes cloud points count as near, and the weight of
#: ``log(1 + near)`` against the log ratio.
CLEARANCE_MARGIN, CLEARANCE_WEIGHT = 0.005, 0.3
#: Status of a checked candidate: predicted free, backed off to a free pose, still flagged.
FREE, BACKED_OFF, FLAGGED = 0, 1, 2
_KEYS = ("points", "grasps", "status", "success", "reason", "log_prob", "rank")


def _save_round(path: Path, views: list[dict], meta: dict) -> None:
    arrays = ({k: np.stack([v[k] for v in views]) for k in _KEYS} if views else
              {k: np.zeros((0,)) for k in _KEYS})
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, meta=json.dumps(meta), **arrays)
    os.replace(tmp, path)


def collect(out_dir: str | Path, *, objects: str, scenario: str = "packed",
            rounds: tuple[int, int] = (0, 100), seed: int = RANK_SEED, dynamics: str = "vgn",
            allow_contact: bool = False, model_dir: str | Path | None = None,
            preset: str | None = None, progress: bool = True) -> Path:
    """Label every candidate of the views of rounds ``rounds[0] … rounds[1] - 1``.

    The views and candidates are those of a preset's pipeline without its ranker (``preset``,
    default ``checked``: the MAP's 20 candidates behind the collision check, the stages the
    shipped ranker was collected behind), and the round goes on with the grasp it chooses
    without the ranker (in the checks' order). Collected behind the ranked presets' own stages
    (``default`` in packed scenes, ``pile`` in piles: top-down copies and the empty check
    too), a ranker planned worse (BENCHMARKS.md, "One planner").

    Args:
        out_dir: where ``<scenario>/round<r>.npz`` are written (finished rounds are skipped).
        objects: the object set; its ``train`` split is used (the committed held-out objects
            and any test folder are never seen).
        scenario: ``"packed"`` or ``"pile"``.
        rounds: first and last (excluded) round index of seed ``seed``.
        dynamics: the grasps' dynamics (``"vgn"``: the benchmark's contact parameters).
        allow_contact: the contact rule of every execution: ``False`` (strict) fails a hand that
            touches anything on its approach, ``True`` closes it anyway (VGN's clutter-removal
            rule). A folder holds one rule; :func:`load_views` refuses a mix.
        model_dir: the 6-DoF planner's model (``None``: the shipped ``packed_6dof``).
        preset: the preset whose stages make the candidates (its ranker left out).

    Each file holds per view the cloud ``points (V, N, 3)``, the candidates as executed
    ``grasps (V, K, 7)`` in the checks' order, their ``status`` (:data:`FREE`,
    :data:`BACKED_OFF`, :data:`FLAGGED`: failed a check), ``success``, failure ``reason``, the
    proposer's ``log_prob`` (NaN for top-down copies) and ``rank`` (place in the proposer's
    order). A view's candidates are padded to the round's largest count with ``success``
    False and ``status`` -1 (:func:`load_views` drops them).
    """
    import dataclasses

    import torch
    from tqdm.auto import tqdm

    from inference.pipeline import GraspPlanner, resolve_planner
    from sbi_grasp.evaluation.protocol import (
        ClutterConfig,
        FunctionPlanner,
        RoundStreams,
        execute_in_place,
        run_round,
    )
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.gripper import GraspSimulator
    from sbi_grasp.sim.world import World

    first, last = (int(r) for r in rounds)
    if not 0 <= first < last:
        raise ValueError(f"rounds must be (first, last) with 0 <= first < last, got {rounds}")
    config = ClutterConfig(objects=str(objects), split="train", scenario=scenario,
                           dynamics=dynamics, rounds=last, allow_contact=bool(allow_contact))
    objs = object_set(config.objects, split="train")
    out = Path(out_dir) / scenario
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    model = "packed_6dof" if model_dir is None else model_dir
    chosen = resolve_planner(model, "checked" if preset is None else preset)
    unranked = dataclasses.replace(chosen.preset, ranker=None, ranker_min_score=None)
    from inference.models_store import load_trained

    planner = GraspPlanner(unranked, load_trained(chosen.root), label=f"{chosen.label} unranked")
    todo = [r for r in range(first, last) if not (out / f"round{r:05d}.npz").exists()]
    meta = {"objects": str(objects), "split": "train", "scenario": scenario, "seed": seed,
            "dynamics": dynamics, "model_dir": None if model_dir is None else str(model_dir),
            "contact": "allow-contact" if allow_contact else "strict",
            "preset": unranked.to_dict()}
    with World() as world:
        for r in tqdm(todo, desc=f"collect {scenario}", unit="round", disable=not progress):
            views: list[dict] = []
            current: dict = {}
            state: dict = {"sim": None}

            def plan(points, rng, current=current):
                res = planner.plan_cloud(points, rng)
                order = res.order if res.grasp is not None else np.arange(len(res.candidates))
                status = np.where(~res.passed, FLAGGED,
                                  np.where(res.backoff > 0, BACKED_OFF, FREE))
                current.update(points=np.asarray(points, np.float32),
                               grasps=np.asarray(res.candidates[order], np.float32),
                               status=status[order].astype(np.int8),
                               log_prob=res.log_prob[order].astype(np.float32),
                               rank=np.asarray(order, np.int16))
                return res.ranked()

            def execute(scene, grasp, state=state, views=views, current=current):
                if state["sim"] is None:
                    state["sim"] = GraspSimulator(world)
                sim, dyn = state["sim"], scene.grasp_dynamics(config.dynamics)
                o = sim.execute(current["grasps"].astype(float), scene.object_ids,
                                allow_contact=config.allow_contact, **dyn)
                views.append({**current, "success": o.success.astype(bool),
                              "reason": o.reason.astype(np.int8)})
                return execute_in_place(sim, scene, grasp, dyn, config.allow_contact)

            t0 = time.perf_counter()
            run_round(world, FunctionPlanner("collect", plan), objs, RoundStreams(seed, r),
                      config, execute=execute)
            _save_round(out / f"round{r:05d}.npz", _padded(views),
                        {**meta, "round": r, "seconds": time.perf_counter() - t0})
    return out


#: ``status`` of a padding row: a copy of one of the view's candidates that fills its row up.
PADDING = -1
_PER_CANDIDATE = ("grasps", "status", "success", "reason", "log_prob", "rank")


def _pad_view(view: dict, k: int) -> dict:
    """A view's candidates filled up to ``k`` with copies of its own, in turn (status
    :data:`PADDING`): a view with fewer candidates counts them a little more in training."""
    real = np.flatnonzero(view["status"] != PADDING)
    n = len(view["status"])
    if n >= k or not len(real):
        return view
    extra = real[np.arange(k - n) % len(real)]
    out = dict(view)
    for key in _PER_CANDIDATE:
        out[key] = np.concatenate([view[key], view[key][extra]])
    out["status"][n:] = PADDING
    return out


def _padded(views: list[dict]) -> list[dict]:
    """The views of one round with one candidate count (:func:`_pad_view`)."""
    k = max((len(v["status"]) for v in views), default=0)
    return [_pad_view(v, k) for v in views]


def load_views(folders, rounds=None) -> dict[str, Any]:
    """Every view of the round files under ``folders`` (``<scenario>/round<r>.npz``), stacked;
    ``rounds`` keeps rounds ``first … last - 1`` only (one ``(first, last)`` or a list of them).
    Adds ``round`` and ``scenario`` per view, and ``contact``, the one contact rule of all the
    files' labels (a mix is refused). Views with fewer candidates than the most are filled up
    with copies of their own (``status`` :data:`PADDING`).
    """
    spans = None if rounds is None else (
        [tuple(rounds)] if np.isscalar(rounds[0]) else [tuple(r) for r in rounds])
    parts: dict[str, list] = {k: [] for k in (*_KEYS, "round", "scenario")}
    contact: set[str] = set()
    width = 0
    for folder in [folders] if isinstance(folders, str | Path) else folders:
        for f in sorted(Path(folder).glob("*/round*.npz")):
            r = int(f.stem[5:])
            if spans is not None and not any(a <= r < b for a, b in spans):
                continue
            with np.load(f, allow_pickle=False) as z:
                rule = json.loads(str(z["meta"])).get("contact", "strict")
                contact.add(rule)
                if len(contact) > 1:
                    raise ValueError(f"{f} was labelled under the {rule!r} contact rule, other "
                                     f"files under {sorted(contact - {rule})}: collect one rule "
                                     "per folder and train on one")
                if z["success"].ndim != 2:
                    continue  # a round with no view
                n = len(z["success"])
                for k in _KEYS:
                    parts[k].append(z[k])
                width = max(width, z["success"].shape[1])
                parts["round"].append(np.full(n, r))
                parts["scenario"].append(np.full(n, f.parent.name))
    if not parts["success"]:
        raise ValueError(f"no labelled views under {folders}")
    if any(a.shape[1] != width for a in parts["success"]):  # rounds of other candidate counts
        for i in range(len(parts["success"])):
            views = [_pad_view({k: parts[k][i][v] for k in _PER_CANDIDATE}, width)
                     for v in range(len(parts["success"][i]))]
            for k in _PER_CANDIDATE:
                parts[k][i] = np.stack([v[k] for v in views])
    return {**{k: np.concatenate(v) for k, v in parts.items()}, "contact": contact.pop()}


def train_ranker(folders, out: str | Path, *, model_dir: str | Path | None = None,
                 rounds=None, members: int = 5, epochs: int = 30,
                 batch_size: int = 512, patience: int = 6, seed: int = 0,
                 progress: bool = True) -> dict[str, Any]:
    """Train the ranking ensemble r̂_c on collected views and save it to ``out``.

    The ensemble reads the occupancy planes of the 6-DoF model it ranks for (``model_dir``,
    default the shipped one), frozen; its member configuration is that model's last round's.
    Returns the training summary (views, candidates, success rate, histories).
    """
    import torch

    from inference.models_store import load_trained
    from inference.nre import train_ensemble
    from sbi_grasp.nets.checkpoint import save_checkpoint

    data = load_views(folders, rounds)
    trained = load_trained(model_dir, model="packed_6dof")
    config = trained.ratios[-1].config.member
    t0 = time.perf_counter()
    ensemble = train_ensemble(
        config, trained.occupancy, torch.as_tensor(data["points"]),
        torch.as_tensor(data["grasps"]), torch.as_tensor(data["success"]), n_members=members,
        seed=seed, progress=progress, epochs=epochs, batch_size=batch_size, patience=patience)
    summary = {"views": int(len(data["success"])), "candidates": int(data["success"].size),
               "success_rate": float(data["success"].mean()), "contact": data["contact"],
               "seconds": time.perf_counter() - t0, "members": members,
               "histories": getattr(ensemble, "training_histories", None)}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, ensemble, ensemble.config, extra={
        "ranker": {k: v for k, v in summary.items() if k != "histories"},
        "occupancy_digest": occupancy_digest(trained.occupancy),
        "data": [str(f) for f in ([folders] if isinstance(folders, str | Path) else folders)]})
    return summary


def occupancy_digest(net) -> str:
    """A short SHA-256 of an occupancy network's tensors: which network a ranker reads."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(net.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def load_ranker(path: str | Path):
    """A ranking ensemble saved by :func:`train_ranker`, with ``occupancy_digest`` (of the
    network whose planes it reads; ``None`` when the file does not record it)."""
    from sbi_grasp.nets.checkpoint import load_checkpoint

    ensemble, _, extra = load_checkpoint(path, kind="RatioEnsemble")
    ensemble.occupancy_digest = (extra or {}).get("occupancy_digest")
    return ensemble.eval()


def check_ranker_model(ranker, occupancy) -> None:
    """Refuse a ranker trained on the planes of another occupancy network than ``occupancy``
    (a ranker that records none is taken as it is)."""
    expected = getattr(ranker, "occupancy_digest", None)
    if expected is not None and expected != occupancy_digest(occupancy):
        raise ValueError("the ranker was trained on the planes of another occupancy network "
                         "than this planner's: train one for this model (python -m "
                         "inference.ranker collect/train --model-dir ...)")


def shipped_ranker() -> Path:
    """The ranking ensemble shipped with the package, for the shipped ``packed_6dof``."""
    from inference.models_store import shipped_model_dir

    return shipped_model_dir("packed_6dof") / "ranker.pt"


def abstained_rounds(rounds: list[dict[str, Any]], min_score: float) -> list[dict[str, Any]]:
    """The rounds a ranked preset with ``ranker_min_score=min_score`` gives, from the rounds of
    the same preset without it (the ``rounds`` of an ``evaluate`` summary's seed; ``top_score``
    and ``ranked``, the best score and the candidates scored, in each attempt's ``info``).

    Declining a view ends the round before that attempt, and everything before it is the same
    (same scenes, views and draws), so each round is cut at its first attempt whose first
    choice scores below ``min_score`` or had no passed candidate; a cut round stops with
    ``no_grasp``. Raises ``ValueError`` for an attempt without the scores (a record of an
    unranked planner, or one written before they were kept).
    """
    from sbi_grasp.evaluation.protocol import RoundRecord

    out = []
    for r in rounds:
        attempts = r["attempts"]
        cut = len(attempts)
        for i, a in enumerate(attempts):
            info = a.get("info") or {}
            if "top_score" not in info or "ranked" not in info:
                raise ValueError(f"round {r.get('round')} attempt {i} has no top_score: a "
                                 "run of a ranked preset (one with a ranker) is needed")
            if info["ranked"] == 0 or info["top_score"] < min_score:
                cut = i
                break
        record = RoundRecord.from_dict(r)
        if cut < len(attempts):
            record.attempts, record.stop = record.attempts[:cut], "no_grasp"
        out.append({**r, **record.to_dict()})
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m inference.ranker", description=__doc__.split(
        "\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="label every candidate on training scenes")
    c.add_argument("--objects", required=True, help="object set (its train split is used)")
    c.add_argument("--scenario", choices=("packed", "pile"), default="packed")
    c.add_argument("--rounds", default="0:100", help="first:last (last excluded)")
    c.add_argument("--seed", type=int, default=RANK_SEED)
    c.add_argument("--allow-contact", action="store_true",
                   help="label under VGN's contact rule (a touching approach still closes)")
    c.add_argument("--model-dir", default=None)
    c.add_argument("--preset", default=None,
                   help="the preset whose stages make the candidates, its ranker left out "
                        "(default: checked)")
    c.add_argument("--out", required=True)
    t = sub.add_parser("train", help="train the ranking ensemble on collected views")
    t.add_argument("data", nargs="+", help="collection folders")
    t.add_argument("--out", required=True, help="checkpoint written")
    t.add_argument("--rounds", default=None,
                   help="first:last rounds used, several comma-separated (default: all)")
    t.add_argument("--members", type=int, default=5)
    t.add_argument("--epochs", type=int, default=30)
    t.add_argument("--model-dir", default=None)
    args = ap.parse_args(argv)

    def span(text):
        return None if text is None else tuple(int(x) for x in text.split(":"))

    def spans(text):
        return None if text is None else [span(part) for part in text.split(",")]

    if args.cmd == "collect":
        collect(args.out, objects=args.objects, scenario=args.scenario, rounds=span(args.rounds),
                seed=args.seed, allow_contact=args.allow_contact, model_dir=args.model_dir,
                preset=args.preset)
    else:
        s = train_ranker(args.data, args.out, model_dir=args.model_dir, rounds=spans(args.rounds),
                         members=args.members, epochs=args.epochs)
        print(f"{s['views']} views, {s['candidates']} candidates ({s['success_rate']:.1%} "
              f"lift), trained in {s['seconds']:.0f} s; written to {args.out}")


if __name__ == "__main__":
    main()
