"""Paired, resumable clutter-removal runs of several planner variants (``sbi-grasp evaluate``).

Every variant plays the same rounds: round ``r`` of seed ``s`` has the same scene and, attempt
by attempt, the same camera poses and depth noise for all of them (:class:`RoundStreams`), so
their rates are compared *paired*, round by round (:mod:`sbi_grasp.evaluation.stats`). Rounds
are stored as they finish (:class:`~sbi_grasp.evaluation.store.RoundStore`); a rerun skips
them. With one worker the run goes round by round through all variants, so an interrupted run
leaves comparable rounds of every variant; with more, each (variant, seed) is one task. Both
give the same records.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sbi_grasp.evaluation.protocol import (
    ClutterConfig,
    RoundRecord,
    RoundStreams,
    run_round,
)
from sbi_grasp.evaluation.stats import (
    binomial_interval,
    paired_ratio_difference,
    ratio_interval,
)
from sbi_grasp.evaluation.store import RoundStore, store_folder

__all__ = ["Variant", "run_evaluation", "run_stamp", "default_out", "summarize", "format_table",
           "per_object_removal", "format_per_object"]

PlannerFactory = Callable[["Variant"], Any]


@dataclass(frozen=True)
class Variant:
    """One row of the table: its key, the planner spec the factory builds it from, and the
    planner's whole configuration (its preset, as a dict) and digest when it has one.

    Rounds are stored under the key and the digest (:attr:`store_key`), so a preset changed
    under the same name starts new rounds instead of resuming others."""

    key: str
    planner: str
    preset: dict[str, Any] | None = None
    digest: str | None = None

    @property
    def store_key(self) -> str:
        safe = "".join(c if c.isalnum() or c in "-_.:+" else "_" for c in self.key).lstrip(".")
        return f"{safe}-{self.digest}" if self.digest else safe


def _round_dict(record: RoundRecord, variant: Variant, planner_name: str, seed: int,
                round_index: int) -> dict[str, Any]:
    return {"variant": variant.key, "planner": planner_name, "seed": int(seed),
            "round": int(round_index), **record.to_dict()}


def _start_round(planner, seed: int, round_index: int) -> None:
    hook = getattr(planner, "start_round", None)
    if hook is not None:
        hook(seed, round_index)


def _close(planner) -> None:
    close = getattr(planner, "close", None)
    if close is not None:
        close()


def _run_task(variant: Variant, seed: int, rounds: Sequence[int], config: ClutterConfig,
              make_planner: PlannerFactory, store_root: str | None,
              stamp: dict[str, Any]) -> list[dict[str, Any]]:
    """All ``rounds`` of one (variant, seed), each stored as it finishes (a worker's job)."""
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.world import World

    store = RoundStore(store_root, stamp) if store_root is not None else None
    planner = make_planner(variant)
    objects = object_set(config.objects, split=config.split)
    out = []
    try:
        with World() as world:
            for r in rounds:
                _start_round(planner, seed, r)
                rec = run_round(world, planner, objects, RoundStreams(seed, r), config)
                d = _round_dict(rec, variant, planner.name, seed, r)
                if store is not None:
                    store.put(variant.store_key, seed, r, d)
                out.append(d)
    finally:
        _close(planner)
    return out


def run_stamp(config: ClutterConfig, stamp: dict[str, Any] | None = None) -> dict[str, Any]:
    """What fixes the records of a run: the protocol (all but the number of rounds) and
    ``stamp``. Rounds, seeds and planners may grow between reruns; this may not."""
    return json.loads(json.dumps(
        {"protocol": {k: v for k, v in config.to_dict().items() if k != "rounds"},
         **(stamp or {})}))


def default_out(config: ClutterConfig, stamp: dict[str, Any] | None = None,
                root: str | Path = "out/evaluate") -> Path:
    """``root/<digest>.json``: one summary file per configuration (:func:`run_stamp`), so that
    rerunning the same command resumes without naming a file."""
    text = json.dumps(run_stamp(config, stamp), sort_keys=True)
    return Path(root) / f"{hashlib.sha256(text.encode()).hexdigest()[:12]}.json"


def run_evaluation(variants: Sequence[Variant], config: ClutterConfig, seeds: Sequence[int],
                   make_planner: PlannerFactory, *, out: str | Path | None = None,
                   stamp: dict[str, Any] | None = None, workers: int = 1,
                   progress: bool = True, extra: dict[str, Any] | None = None
                   ) -> dict[str, Any]:
    """Run (or resume) ``config.rounds`` rounds of every seed for every variant.

    Args:
        variants: the rows; the first is the reference of the paired differences.
        config: the protocol.
        seeds: root seeds of the rounds.
        make_planner: ``variant -> planner``; must be picklable when ``workers > 1``.
        out: the JSON summary, rewritten as rounds finish; its rounds folder
            (:func:`~sbi_grasp.evaluation.store.store_folder`) makes the run resumable.
        stamp: what else fixes the results (model folders, the hand, ...); the folder of a
            run with another ``config`` or ``stamp`` is refused.
        workers: processes running (variant, seed) tasks side by side.
        progress: show a progress bar.
        extra: more top-level entries of the summary.

    Returns:
        The summary (:func:`summarize`), also written to ``out``.
    """
    from tqdm.auto import tqdm

    if not variants:
        raise ValueError("no planner to evaluate")
    if len({v.key for v in variants}) != len(variants):
        raise ValueError(f"variant names repeat: {[v.key for v in variants]}")
    seeds = [int(s) for s in seeds]
    full_stamp = run_stamp(config, stamp)
    store_root = None
    store = None
    records: dict[tuple[str, int, int], dict[str, Any]] = {}
    if out is not None:
        out = Path(out)
        store_root = str(store_folder(out))
        store = RoundStore(store_root, full_stamp)
        for v in variants:
            for s in seeds:
                for r in range(config.rounds):
                    d = store.get(v.store_key, s, r)
                    if d is not None:
                        records[v.key, s, r] = d
    pending = {(v.key, s): [r for r in range(config.rounds) if (v.key, s, r) not in records]
               for v in variants for s in seeds}
    total = sum(len(p) for p in pending.values())
    by_key = {v.key: v for v in variants}

    def write() -> dict[str, Any]:
        summary = summarize(variants, config, seeds, records, extra=extra)
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(summary, indent=1))
            tmp.replace(out)
        return summary

    bar = tqdm(total=total, desc="evaluate", unit="round", disable=not progress or total == 0)
    if workers == 1 or total == 0:
        _run_serial(variants, config, seeds, make_planner, pending, records, store, write, bar)
    else:
        import concurrent.futures
        import multiprocessing

        import torch

        with concurrent.futures.ProcessPoolExecutor(
                max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=torch.set_num_threads,
                initargs=(torch.get_num_threads(),)) as pool:
            futures = [pool.submit(_run_task, by_key[key], s, rounds, config, make_planner,
                                   store_root, full_stamp)
                       for (key, s), rounds in pending.items() if rounds]
            for fut in concurrent.futures.as_completed(futures):
                for d in fut.result():
                    records[d["variant"], d["seed"], d["round"]] = d
                    bar.update(1)
                write()
    bar.close()
    return write()


def _run_serial(variants, config, seeds, make_planner, pending, records, store, write,
                bar) -> None:
    """Round by round through all variants in this process."""
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.world import World

    objects = object_set(config.objects, split=config.split)
    planners: dict[str, Any] = {}
    try:
        with World() as world:
            for s in seeds:
                for r in range(config.rounds):
                    for v in variants:
                        if r not in pending[v.key, s]:
                            continue
                        if v.key not in planners:
                            planners[v.key] = make_planner(v)
                        planner = planners[v.key]
                        _start_round(planner, s, r)
                        rec = run_round(world, planner, objects, RoundStreams(s, r), config)
                        d = _round_dict(rec, v, planner.name, s, r)
                        if store is not None:
                            store.put(v.store_key, s, r, d)
                        records[v.key, s, r] = d
                        bar.update(1)
                        write()
    finally:
        for planner in planners.values():
            _close(planner)


def _counts(rounds: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    return {"successes": np.array([d["successes"] for d in rounds], float),
            "attempts": np.array([d["n_attempts"] for d in rounds], float),
            "removed": np.array([d["removed"] for d in rounds], float),
            "placed": np.array([d["placed"] for d in rounds], float)}


def per_object_removal(rounds: Sequence[dict[str, Any]], *, level: float = 0.95
                       ) -> dict[str, Any]:
    """How often each object (by name) was placed and removed over ``rounds``.

    A round's ``objects`` lists the placed objects (a name twice if it was placed twice); an
    object is removed when a successful attempt lifted it. Rates are in percent with the exact
    binomial interval over the placements. ``failures`` counts, by reason, the failed attempts
    aimed at the object (an attempt's ``aimed``); ``unaimed_failures`` those recorded without
    an aim (written before it was kept; a planner's error has no grasp and counts in
    neither). Rounds recorded without ``objects`` give no
    per-object figures: the result says how many, and ``objects`` is ``None``.

    Returns:
        ``{"rounds", "objects": {name: {"placed", "removed", "rate", "failures"}},
        "never_removed", "unaimed_failures"}`` (objects sorted by name, ``never_removed`` the
        names placed but never removed), or ``{"rounds", "objects": None, "never_removed":
        None, "unavailable"}``.

    Raises:
        ValueError: a round says an object was lifted more often than it was placed.
    """
    unnamed = sum("objects" not in d for d in rounds)
    if unnamed:
        return {"rounds": len(rounds), "objects": None, "never_removed": None,
                "unavailable": f"{unnamed} of {len(rounds)} rounds were recorded without the "
                               "placed objects' names; rerun them with --out to a new file"}
    placed: Counter[str] = Counter()
    removed: Counter[str] = Counter()
    failures: dict[str, Counter[str]] = {}
    unaimed = 0
    for d in rounds:
        for a in d["attempts"]:
            if a["outcome"] == "success" or a.get("grasp") is None:
                continue
            if a.get("aimed") is None:
                unaimed += 1
            else:
                failures.setdefault(str(a["aimed"]), Counter())[str(a["reason"])] += 1
        here = Counter(str(o) for o in d["objects"])
        lifted = Counter(str(a["lifted"]) for a in d["attempts"]
                         if a["outcome"] == "success" and a.get("lifted") is not None)
        extra = lifted - here
        if extra:
            raise ValueError(
                f"round {d.get('round')} of seed {d.get('seed')} ({d.get('variant')}) lifted "
                f"{dict(extra)} more often than it placed them; the record is inconsistent")
        placed.update(here)
        removed.update(lifted)
    objects = {name: {"placed": placed[name], "removed": removed[name],
                      "rate": binomial_interval(removed[name], placed[name], level=level)
                      .scaled(100).to_dict(),
                      "failures": dict(sorted(failures.get(name, Counter()).items()))}
               for name in sorted(placed)}
    return {"rounds": len(rounds), "objects": objects,
            "never_removed": [n for n, o in objects.items() if o["removed"] == 0],
            "unaimed_failures": unaimed}


def summarize(variants: Sequence[Variant], config: ClutterConfig, seeds: Sequence[int],
              records: dict[tuple[str, int, int], dict[str, Any]], *,
              extra: dict[str, Any] | None = None, resamples: int = 2000,
              level: float = 0.95) -> dict[str, Any]:
    """The JSON summary of the finished rounds (rates in percent).

    ``results[variant]`` holds the pooled GSR and DR with their round-bootstrap intervals, the
    paired differences against the first variant over the rounds both finished, and
    ``seeds[i]["rounds"][r]["attempts"][k]``, every attempt.
    """
    ref = variants[0].key
    results: dict[str, Any] = {}
    keys = [(s, r) for s in seeds for r in range(config.rounds)]
    for v in variants:
        done = [(s, r) for s, r in keys if (v.key, s, r) in records]
        rounds = [records[v.key, s, r] for s, r in done]
        entry: dict[str, Any] = {
            "planner": rounds[0]["planner"] if rounds else v.planner,
            "spec": v.planner, "preset": v.preset, "preset_digest": v.digest,
            "rounds": len(rounds), "complete": len(rounds) == len(keys)}
        if rounds:
            c = _counts(rounds)
            entry.update({k: int(a.sum()) for k, a in c.items()})
            entry["gsr"] = ratio_interval(c["successes"], c["attempts"], level=level,
                                          resamples=resamples).scaled(100).to_dict()
            entry["dr"] = ratio_interval(c["removed"], c["placed"], level=level,
                                         resamples=resamples).scaled(100).to_dict()
            both = [(s, r) for s, r in done if (ref, s, r) in records]
            if both:
                a = _counts([records[v.key, s, r] for s, r in both])
                b = _counts([records[ref, s, r] for s, r in both])
                entry["paired"] = {
                    "against": ref, "rounds": len(both),
                    "gsr_difference": paired_ratio_difference(
                        a["successes"], a["attempts"], b["successes"], b["attempts"],
                        level=level, resamples=resamples).scaled(100).to_dict(),
                    "dr_difference": paired_ratio_difference(
                        a["removed"], a["placed"], b["removed"], b["placed"],
                        level=level, resamples=resamples).scaled(100).to_dict()}
            entry["per_object"] = per_object_removal(rounds, level=level)
            attempts = [a for d in rounds for a in d["attempts"]]
            times = [a["plan_seconds"] for a in attempts]
            entry["plan_seconds_median"] = float(np.median(times)) if times else None
            entry["outcomes"] = dict(Counter(
                a["reason"] if a["outcome"] != "planner_error" else "planner_error"
                for a in attempts))
            entry["stops"] = dict(Counter(d["stop"] for d in rounds))
            reach = [a["info"]["first_choice_reachable"] for a in attempts
                     if a.get("info", {}).get("first_choice_reachable") is not None]
            if (v.preset or {}).get("reachability"):
                entry["first_choice_reachable"] = (sum(reach) / len(reach) if reach else None)
        entry["seeds"] = []
        for s in seeds:
            rs = [records[v.key, s, r] for r in range(config.rounds) if (v.key, s, r) in records]
            att = sum(d["n_attempts"] for d in rs)
            placed = sum(d["placed"] for d in rs)
            entry["seeds"].append({
                "seed": s, "gsr": 100 * sum(d["successes"] for d in rs) / att if att else None,
                "dr": 100 * sum(d["removed"] for d in rs) / placed if placed else None,
                "rounds": rs})
        results[v.key] = entry
    return {"config": config.to_dict(), "seeds": list(seeds), "dynamics": config.dynamics,
            "contact_rule": config.contact_rule, "scenario": config.scenario,
            "units": "percent", "reference": ref,
            "intervals": {"method": "percentile bootstrap over rounds", "level": level,
                          "resamples": resamples, "paired": True},
            **(extra or {}), "results": results}


def _fmt(i: dict[str, float] | None, signed: bool = False) -> str:
    if i is None:
        return "—"
    f = "+.1f" if signed else ".1f"
    return f"{i['estimate']:{f}} [{i['low']:{f}}, {i['high']:{f}}]"


def format_table(summary: dict[str, Any]) -> list[str]:
    """The printed table: one line per variant, then the footer."""
    cfg = summary["config"]
    ref = summary["reference"]
    lines = [f"{'planner':<40} {'GSR % [95 % CI]':>21} {'DR % [95 % CI]':>21} "
             f"{'ΔGSR vs ' + ref:>24} {'ΔDR vs ' + ref:>24} {'plan s':>7}"]
    for key, r in summary["results"].items():
        paired = r.get("paired")
        d_gsr = "(reference)" if key == ref else _fmt(paired and paired["gsr_difference"], True)
        d_dr = "(reference)" if key == ref else _fmt(paired and paired["dr_difference"], True)
        t = r.get("plan_seconds_median")
        reach = (f"  first choice reachable {100 * r['first_choice_reachable']:.0f} %"
                 if r.get("first_choice_reachable") is not None else "")
        errors = r.get("outcomes", {}).get("planner_error", 0)
        err = f"  planner errors {errors}" if errors else ""
        lines.append(f"{r['planner']:<40} {_fmt(r.get('gsr')):>21} {_fmt(r.get('dr')):>21} "
                     f"{d_gsr:>24} {d_dr:>24} {t if t is None else f'{t:7.3f}':>7}{reach}{err}")
    seeds = summary["seeds"]
    seed_text = (f"seed {seeds[0]}" if len(seeds) == 1
                 else f"seeds {seeds[0]}–{seeds[-1]}")
    lines.append(
        f"({cfg['rounds']} rounds × {len(seeds)} seeds ({seed_text}), scenario {cfg['scenario']}, "
        f"{cfg['n_objects']} objects requested, placement budget {cfg['placement_attempts']}, "
        f"{cfg['max_consecutive_failures']} consecutive failures end a round; dynamics "
        f"{cfg['dynamics']}, contact rule {summary['contact_rule']}; 95 % percentile bootstrap "
        f"over rounds, differences paired against {ref})")
    return lines


def format_per_object(summary: dict[str, Any]) -> list[str]:
    """The per-object table: per object name, removed/placed of every variant, then the
    never-removed objects of each variant (rates over the placements, see
    :func:`per_object_removal`)."""
    results = summary["results"]
    tables = {key: r.get("per_object") for key, r in results.items()}
    lines = []
    for key, t in tables.items():
        if t is not None and t["objects"] is None:
            lines.append(f"{key}: no per-object figures ({t['unavailable']})")
    named = {key: t["objects"] for key, t in tables.items() if t and t["objects"] is not None}
    if not named:
        return lines or ["no finished rounds"]
    names = sorted({n for t in named.values() for n in t})
    width = max(len("object"), *(len(n) for n in names))
    cols = {key: max(len(key), 17) for key in named}
    lines.append(f"{'object':<{width}}  " + "  ".join(f"{k:>{cols[k]}}" for k in named))
    for n in names:
        cells = []
        for key, t in named.items():
            o = t.get(n)
            cells.append(f"{'—' if o is None else _rate_cell(o):>{cols[key]}}")
        lines.append(f"{n:<{width}}  " + "  ".join(cells))
    lines.append("(removed/placed and removal rate in %, per object name; placements pooled "
                 "over rounds)")
    for key, t in tables.items():
        if t is not None and t["never_removed"] is not None:
            never = ", ".join(t["never_removed"]) or "none"
            lines.append(f"never removed by {key} ({len(t['never_removed'])} of "
                         f"{len(t['objects'])}): {never}")
    for key, objects in named.items():
        worst = sorted(((sum(o.get("failures", {}).values()), n) for n, o in objects.items()),
                       key=lambda c: (-c[0], c[1]))
        worst = [(c, n) for c, n in worst if c > 0][:5]
        if worst:
            total = sum(sum(o.get("failures", {}).values()) for o in objects.values())
            lines.append(f"failures aimed at, {key} (the most of {total}): " + "; ".join(
                f"{n} {c} ({', '.join(f'{r} {k}' for r, k in objects[n]['failures'].items())})"
                for c, n in worst))
    return lines


def _rate_cell(o: dict[str, Any]) -> str:
    return f"{o['removed']}/{o['placed']} {o['rate']['estimate']:5.1f}"
