r"""Expected coverage of a trained model on fresh held-out scenes (``sbi-grasp calibrate``).

Round :math:`t` of SNRE learns :math:`\hat r_t` from grasps drawn from its proposal
:math:`p_t \propto p_0 \prod_{k<t} \hat r_k`. The posterior that round claims is *calibrated*
is

.. math::

    \hat p_t(h \mid S=1, P) \propto p_t(h \mid P)\, \hat r_t(S=1 \mid h, P),

the learned ratio relative to its own proposal. (The proposal p_{t+1} used for planning is
the same product, and as the rounds go on it becomes a tempered posterior
:math:`\propto p_0\, p(S=1 \mid h)^{t}`, sharper than :math:`p(h \mid S=1)`; that is
intended for planning and is *not* what coverage tests.) Successful grasps drawn from
:math:`p_t` are exact draws of the true :math:`p_t(h \mid S=1, P)`, so:

1. simulate ``scenes`` fresh scenes of the held-out split (``seed`` fixes them; the same scenes
   serve every round), with ``grasps[t]`` grasps per scene from :math:`p_t` (exactly for
   :math:`t=0`, for :math:`t \ge 1` by the SNRE ``default`` preset's sampler, GeodesicHMC
   with its global moves);
   every successful grasp is a truth;
2. per scene with a truth and per variant — the ensemble :math:`\hat r_t`, and each member
   :math:`r_{t,i}` in its place — draw ``m_samples`` samples of :math:`\hat p_t` by GeodesicHMC
   and rank the truths' densities among the samples' (:mod:`diagnostics.coverage`); the truths
   of one scene share its samples, so per-truth work is nearly free;
3. the sampler control: per scene, ``control_truths`` exact draws of :math:`p_0` as truths and
   GeodesicHMC draws of :math:`p_0` with the same settings as samples. An exact sampler gives
   the diagonal; a curve off it is the sampler's (too few effectively independent draws, a
   chain that has not forgotten its start), not the model's;
4. coverage curves with 95 % intervals from a bootstrap over scenes (truths of one scene are
   not independent); scenes are weighted by their number of truths (every truth counts once:
   the expectation over successful grasps, in which a scene weighs by its success rate); the
   equal-weight-per-scene curve is stored beside it (``scene_weighted``). Beside the pointwise
   band (each level alone at 95 %) a simultaneous band holds the whole curve at 95 %
   (:func:`simultaneous_band`), and the same replicates give a 95 % interval of the signed
   area (``signed_area_interval``);
5. pass/fail (``verdict``, :func:`verdict`) is read off the simultaneous by-scene bootstrap
   band: ``calibrated`` when the diagonal lies within it at every level, ``not_overconfident``
   when the diagonal is nowhere above it. Neither pointwise ruler is a test of "on the
   diagonal at every level": over ~50 correlated levels an exact sampler's curve (200 scenes,
   16 truths each) leaves the pointwise bootstrap band at some level in 43 % of repeats, and
   a per-level Clopper–Pearson band of as many independent truths
   (``diagnostics.coverage.coverage_band``) in 58 %, being narrower (it ignores that the
   truths of a scene share its samples; the bootstrap band is 1.0–1.3× its width). The
   simultaneous band was left in 8 % of those repeats (nominal 5 %); with ~20 scenes the
   bootstrap over so few scenes makes it too narrow (20 %). BENCHMARKS.md, "sbi-grasp
   calibrate", has the figures.

Everything is written under ``out``: the datasets (``data/p<t>/``, resumable shard by shard),
one record per finished scene (``scenes/round-<t>.jsonl``, so a killed run resumes), then
``coverage.json`` and ``coverage.png``.

``coverage.json``::

    {"rounds": [{"round": t, "truths": n, "scenes": s,
                 "ensemble": {"levels", "coverage", "signed_area", "band_low", "band_high",
                              "diagonal_outside_band", "scene_weighted": {...},
                              "simultaneous_band": {"low", "high", "q", "diagonal_outside"},
                              "signed_area_interval": [low, high],
                              "verdict": {"calibrated", "not_overconfident", "below",
                                          "above", "band"}},
                 "members": [{"signed_area", ...}, ...],
                 "control": {...}}],
     "settings": {...}, "weighting": "..."}
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diagnostics.coverage import bootstrap_coverage, coverage_contributions, coverage_summary

__all__ = ["ModelProposal", "calibrate", "summarise_round", "simultaneous_band", "verdict",
           "plot_coverage_rounds", "COVERAGE_FILE", "WEIGHTING"]

COVERAGE_FILE = "coverage.json"

WEIGHTING = ("every truth counts once: a scene weighs by its number of successful grasps "
             "(its success rate), the expectation over successful grasps; 'scene_weighted' "
             "gives every scene with a truth the same weight")


def _load(model_dir: str | None, model: str):
    from inference.models_store import load_trained

    return load_trained(model_dir, model=model)


class ModelProposal:
    """The proposal p_t of a trained model: p_0 for t = 0, else p_0 Π_{k<t} r̂_k by GeodesicHMC.

    Picklable (holds the model's location; networks load lazily in each worker).
    """

    def __init__(self, model_dir: str | None, model: str, rounds_used: int, *, chains: int,
                 warmup: int, steps: int, candidates: int = 1) -> None:
        self.model_dir = None if model_dir is None else str(model_dir)
        self.model = model
        self.rounds_used = rounds_used
        self.chains, self.warmup, self.steps = chains, warmup, steps
        self.candidates = candidates
        self.name = f"p{rounds_used}"
        self._trained = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_trained"] = None
        return state

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        from inference.posterior import sites_to_grasps

        if self._trained is None:
            self._trained = _load(self.model_dir, self.model)
        post = self._trained.posterior(points, rounds=self.rounds_used)
        seed = int(rng.integers(2**31 - 1))
        if self.rounds_used == 0:
            sites = post.sample_prior(n, seed=seed)
        else:
            chains = min(self.chains, n)
            draws = math.ceil(n / chains)
            if self.candidates > 1:  # as SNRE samples it: with global i-SIR moves
                from inference.isir import sample_with_global_moves

                grouped, _ = sample_with_global_moves(
                    post, draws, num_chains=chains, warmup_steps=self.warmup,
                    num_steps=self.steps, candidates=self.candidates, seed=seed)
                sites = {k: v.reshape(-1, *v.shape[2:]) for k, v in grouped.items()}
            else:
                sites = post.sample(draws, num_chains=chains, warmup_steps=self.warmup,
                                    num_steps=self.steps, seed=seed)
            keep = torch.as_tensor(rng.permutation(draws * chains)[:n])
            sites = {k: v[keep] for k, v in sites.items()}
        return sites_to_grasps(sites["x"], sites["q"]).double().numpy()


def _log_probs(post, truth_sites: Mapping[str, torch.Tensor], m: int, settings: Mapping,
               seed: int) -> tuple[list[float], list[float]]:
    chains = min(settings["num_chains"], m)
    draws = math.ceil(m / chains)
    sites = post.sample(draws, num_chains=chains, warmup_steps=settings["warmup_steps"],
                        num_steps=settings["num_steps"], seed=seed)
    keep = torch.as_tensor(np.random.default_rng(seed).permutation(len(sites["x"]))[:m])
    with torch.no_grad():
        ls = post.log_prob(sites["x"][keep], sites["q"][keep])
        lt = post.log_prob(truth_sites["x"], truth_sites["q"])
    lt = torch.nan_to_num(lt.double(), nan=-math.inf)
    return lt.tolist(), ls.double().tolist()


def _scene_record(i: int, points, truths: np.ndarray, trained, t: int, settings: Mapping,
                  seed: int) -> dict[str, Any]:
    from inference.posterior import GraspPosterior, grasps_to_sites, load_model_module

    dof = load_model_module(trained.model).DOF
    rec: dict[str, Any] = {"scene": i, "truths": len(truths), "variants": {}}
    earlier = list(trained.ratios[:t])
    variants = {"ensemble": trained.ratios[t]}
    if settings["members"]:
        variants.update({f"member-{j}": mem for j, mem in enumerate(trained.ratios[t].members)})
    if len(truths):
        h = grasps_to_sites(truths, dof)
        truth_sites = {"x": h[:, :3], "q": h[:, 3:]}
        for v, (name, ratio) in enumerate(variants.items()):
            post = GraspPosterior(points, trained.occupancy, [*earlier, ratio],
                                  model=trained.model)
            s = int(np.random.SeedSequence(seed, spawn_key=(t, i, v)).generate_state(1)[0])
            lt, ls = _log_probs(post, truth_sites, settings["m_samples"], settings, s)
            rec["variants"][name] = {"log_prob_truth": lt, "log_prob_samples": ls}
    if settings["control_truths"] > 0:
        post0 = GraspPosterior(points, trained.occupancy, [], model=trained.model)
        s = int(np.random.SeedSequence(seed, spawn_key=(t, i, 10_000)).generate_state(2)[1])
        truth_sites = post0.sample_prior(settings["control_truths"], seed=s + 1)
        lt, ls = _log_probs(post0, truth_sites, settings["m_samples"], settings, s)
        rec["control"] = {"log_prob_truth": lt, "log_prob_samples": ls}
    return rec


def simultaneous_band(terms: np.ndarray, groups: np.ndarray, levels: np.ndarray, *,
                      n_boot: int = 1000, confidence: float = 0.95,
                      rng: np.random.Generator | None = None) -> dict[str, Any]:
    """A band that holds the whole truth-weighted coverage curve at ``confidence``.

    The pointwise band of :func:`~diagnostics.coverage.bootstrap_coverage` holds each level
    at 95 %; over ~50 correlated levels an exact sampler's curve leaves it somewhere far more
    often than 5 % of the time. This one is the studentised maximum over the inner levels of
    a bootstrap over scenes: ``coverage ± q·sd``, with ``q`` the ``confidence`` quantile of
    ``max_level |replicate − coverage| / sd``.

    The same replicates give the percentile interval of the signed area (trapezoidal rule
    over ``levels``, as :func:`~diagnostics.coverage.coverage_summary`).

    Returns:
        ``{"low", "high", "q", "area_low", "area_high"}`` (``low``/``high`` of shape ``(L,)``).
    """
    rng = rng or np.random.default_rng(0)
    labels, inverse = np.unique(groups, return_inverse=True)
    sums = np.zeros((len(labels), terms.shape[1]))
    np.add.at(sums, inverse, terms)
    counts = np.bincount(inverse, minlength=len(labels)).astype(np.float64)
    full = sums.sum(0) / counts.sum()
    reps = np.empty((n_boot, terms.shape[1]))
    for b in range(n_boot):
        idx = rng.integers(0, len(labels), len(labels))
        reps[b] = sums[idx].sum(0) / counts[idx].sum()
    sd = reps.std(0)
    a = (1 - confidence) / 2
    areas = np.trapezoid(reps - levels, levels, axis=1)
    area = {"area_low": float(np.quantile(areas, a)), "area_high": float(np.quantile(areas, 1 - a))}
    inner = (levels > 0) & (levels < 1) & (sd > 0)
    if not inner.any():
        return {"low": full.tolist(), "high": full.tolist(), "q": 0.0, **area}
    stat = (np.abs(reps[:, inner] - full[inner]) / sd[inner]).max(1)
    q = float(np.quantile(stat, confidence))
    return {"low": np.clip(full - q * sd, 0, 1).tolist(),
            "high": np.clip(full + q * sd, 0, 1).tolist(), "q": q, **area}


def verdict(levels: np.ndarray, low: np.ndarray, high: np.ndarray) -> dict[str, Any]:
    """Pass/fail of a coverage curve against its simultaneous by-scene bootstrap band.

    ``calibrated``: the diagonal lies within the band at every inner level (the curve is not
    shown to differ from the diagonal anywhere); ``not_overconfident``: the diagonal is nowhere
    above the band (the curve is on or above the diagonal within its band at every level);
    ``below`` / ``above``: the levels where the whole band lies below / above the diagonal.
    """
    levels, low, high = (np.asarray(v, np.float64) for v in (levels, low, high))
    inner = (levels > 0) & (levels < 1)
    below = levels[inner & (high < levels)].tolist()
    above = levels[inner & (low > levels)].tolist()
    return {"calibrated": not below and not above, "not_overconfident": not below,
            "below": below, "above": above,
            "band": "simultaneous 95 % band of a bootstrap over scenes"}


def _curve(records: Sequence[Mapping], key: str, variant: str | None, levels: np.ndarray,
           n_boot: int, seed: int) -> dict[str, Any] | None:
    terms, groups = [], []
    for r in records:
        entry = r.get(key) if variant is None else r.get(key, {}).get(variant)
        if not entry or not entry["log_prob_truth"]:
            continue
        lt = np.asarray(entry["log_prob_truth"], np.float64)
        ls = np.broadcast_to(np.asarray(entry["log_prob_samples"], np.float64),
                             (len(lt), len(entry["log_prob_samples"])))
        _, c = coverage_contributions(lt, ls, levels)
        terms.append(c)
        groups += [r["scene"]] * len(lt)
    if not terms:
        return None
    terms = np.concatenate(terms)
    out: dict[str, Any] = {"truths": int(len(terms))}
    for weighting in ("truth", "scene"):
        b = bootstrap_coverage(terms, np.asarray(groups), weighting=weighting, n_boot=n_boot,
                               rng=np.random.default_rng(seed))
        summ = coverage_summary(levels, b["coverage"])
        inner = (levels > 0) & (levels < 1)
        outside = inner & ((levels < b["low"]) | (levels > b["high"]))
        entry = {"levels": levels.tolist(), "coverage": b["coverage"].tolist(),
                 "signed_area": summ["area"], "band_low": b["low"].tolist(),
                 "band_high": b["high"].tolist(), "scenes": b["scenes"],
                 "diagonal_outside_band": levels[outside].tolist(),
                 "summary": summ}
        if weighting == "truth":
            sim = simultaneous_band(terms, np.asarray(groups), levels, n_boot=n_boot,
                                    rng=np.random.default_rng(seed + 1))
            lo, hi = np.asarray(sim["low"]), np.asarray(sim["high"])
            outside_sim = levels[inner & ((levels < lo) | (levels > hi))].tolist()
            entry["simultaneous_band"] = {
                "low": sim["low"], "high": sim["high"], "q": sim["q"],
                "diagonal_outside": outside_sim}
            entry["signed_area_interval"] = [sim["area_low"], sim["area_high"]]
            entry["verdict"] = verdict(levels, lo, hi)
            out.update(entry)
        else:
            out["scene_weighted"] = entry
    return out


def summarise_round(t: int, records: Sequence[Mapping], *, levels: int = 51,
                    n_boot: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Coverage of round ``t`` from its per-scene records (ensemble, members, control)."""
    lv = np.linspace(0.0, 1.0, levels)
    names = sorted({n for r in records for n in r.get("variants", {}) if n.startswith("member")},
                   key=lambda n: int(n.split("-")[1]))
    ens = _curve(records, "variants", "ensemble", lv, n_boot, seed)
    return {
        "round": t,
        "truths": int(sum(r["truths"] for r in records)),
        "scenes": len(records),
        "scenes_with_truths": int(sum(1 for r in records if r["truths"])),
        "grasps": int(sum(r.get("grasps", 0) for r in records)),
        "ensemble": ens,
        "members": [_curve(records, "variants", n, lv, n_boot, seed) for n in names],
        "control": _curve(records, "control", None, lv, n_boot, seed),
    }


def plot_coverage_rounds(result: Mapping[str, Any]):
    """One panel per round: ensemble (thick, with its bootstrap band), members, the control."""
    from matplotlib.figure import Figure

    rounds = result["rounds"]
    fig = Figure(figsize=(4.6 * max(1, len(rounds)), 4.4), layout="constrained")
    axes = fig.subplots(1, max(1, len(rounds)), squeeze=False)[0]
    for ax, r in zip(axes, rounds, strict=False):
        ax.plot([0, 1], [0, 1], color="black", linewidth=0.8, linestyle=":")
        for m in r["members"]:
            if m:
                ax.plot(m["levels"], m["coverage"], color="tab:blue", linewidth=0.7, alpha=0.5)
        c = r.get("control")
        if c:
            ax.plot(c["levels"], c["coverage"], color="tab:green", linewidth=1.2,
                    label=f"sampler control (p0, {c['truths']} truths)")
        e = r.get("ensemble")
        if e:
            ax.fill_between(e["levels"], e["band_low"], e["band_high"], color="tab:orange",
                            alpha=0.3, linewidth=0)
            ax.plot(e["levels"], e["coverage"], color="tab:orange", linewidth=2.2,
                    label=f"ensemble ({e['truths']} truths, area {e['signed_area']:+.3f})")
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="credibility level",
               ylabel="expected coverage", title=f"round {r['round']}: p̂{r['round']}")
        ax.legend(fontsize=7, loc="upper left")
    # One panel is too narrow for the caption on one line.
    sep = "\n" if len(rounds) < 2 else " "
    fig.suptitle(f"coverage on fresh held-out scenes{sep}(band: bootstrap over scenes, 95 %; "
                 f"thin: members;{sep}above the diagonal = conservative)", fontsize=9)
    return fig


def _atomic_write(path: Path, text: str | bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(text, bytes):
        tmp.write_bytes(text)
    else:
        tmp.write_text(text)
    os.replace(tmp, path)


def _read_records(path: Path) -> dict[int, dict]:
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a kill
                continue
            out[int(rec["scene"])] = rec
    return out


def calibrate(model_dir: str | Path | None = None, model: str = "packed_6dof", *,
              objects: str | None, scenes: int, seed: int, out: str | Path,
              grasps: Sequence[int] | None = None, m_samples: int = 32, num_chains: int = 32,
              warmup_steps: int = 50, num_steps: int = 6, members: bool = True,
              control_truths: int = 16, levels: int = 51, n_boot: int = 1000,
              rounds: Sequence[int] | None = None, progress: bool = True) -> dict[str, Any]:
    """Coverage of every round of a trained model (module docstring); resumable.

    Args:
        model_dir: an SNRE run directory or a model folder; ``None``: the shipped ``model``.
        model: the shipped model's name when ``model_dir`` is None.
        objects: the object set (its ``test`` split is used).
        scenes: fresh held-out scenes (``>= 1``).
        seed: fixes the scenes, the grasps and the samplers.
        out: output folder (created; rerun the same call to resume).
        grasps: grasps per scene drawn from each round's proposal (default: 4000 for p_0,
            where successes are rare, 240 for later rounds): many truths per scene, since a
            scene's samples serve all of its truths and the samplers cost more than the
            simulation.
        m_samples: posterior samples per scene and variant.
        num_chains, warmup_steps, num_steps: GeodesicHMC settings of the posterior samples
            (and of the control). The default, as many chains as samples, keeps one draw per
            chain after warm-up, so the samples of a scene are independent of each other
            (several draws of one chain are correlated).
        members: also score every ensemble member alone.
        control_truths: exact p_0 truths per scene for the sampler control (0: no control).
        levels: credibility levels on [0, 1].
        n_boot: bootstrap replicates.
        rounds: rounds to check (default: all).
        progress: progress bars.

    Returns:
        The ``coverage.json`` content.
    """
    from tqdm.auto import tqdm

    from inference.snre import PRESETS
    from sbi_grasp.data.generate import SimulationConfig, load_dataset, simulate

    for name, value, low in (("scenes", scenes, 1), ("m_samples", m_samples, 2),
                             ("num_chains", num_chains, 1), ("warmup_steps", warmup_steps, 0),
                             ("num_steps", num_steps, 1), ("control_truths", control_truths, 0),
                             ("levels", levels, 2), ("n_boot", n_boot, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    trained = _load(None if model_dir is None else str(model_dir), model)
    n_rounds = len(trained.ratios)
    if n_rounds == 0:
        raise ValueError("the model has no trained round: nothing to calibrate")
    rounds = list(range(n_rounds)) if rounds is None else sorted(set(rounds))
    bad = [t for t in rounds if not 0 <= t < n_rounds]
    if bad:
        raise ValueError(f"rounds {bad} are not in the model (it has rounds 0..{n_rounds - 1})")
    grasps = list(grasps) if grasps is not None else [4000] + [240] * (n_rounds - 1)
    if len(grasps) < n_rounds or any(g < 1 for g in grasps):
        raise ValueError(f"grasps must give a positive count for each of the {n_rounds} "
                         f"rounds, got {grasps}")
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    (root / "scenes").mkdir(exist_ok=True)
    preset = PRESETS["default"]
    settings = {"m_samples": m_samples, "num_chains": num_chains, "warmup_steps": warmup_steps,
                "num_steps": num_steps, "members": bool(members),
                "control_truths": control_truths}
    header = {"model": trained.model, "model_dir": None if model_dir is None else str(model_dir),
              "objects": objects, "scenes": scenes, "seed": seed, "grasps": grasps[:n_rounds],
              "proposal_sampler": {k: preset.get(k, 1) for k in (
                  "hmc_chains", "hmc_warmup", "hmc_steps", "hmc_candidates")},
              **settings}
    hpath = root / "settings.json"
    if hpath.exists():
        old = json.loads(hpath.read_text())
        if old != json.loads(json.dumps(header)):
            diffs = sorted(k for k in set(old) | set(header) if old.get(k) != header.get(k))
            raise ValueError(f"{root} holds a calibration with other settings (differs in "
                             f"{diffs}); use another --out or the same settings")
    else:
        _atomic_write(hpath, json.dumps(header, indent=1))
    result: dict[str, Any] = {"settings": header, "weighting": WEIGHTING, "rounds": []}
    start = time.perf_counter()
    for t in rounds:
        proposal = ModelProposal(header["model_dir"], trained.model, t,
                                 chains=preset["hmc_chains"], warmup=preset["hmc_warmup"],
                                 steps=preset["hmc_steps"],
                                 candidates=preset.get("hmc_candidates", 1))
        cfg = SimulationConfig(scenes=scenes, grasps_per_scene=grasps[t], seed=seed,
                               objects=objects, split="test", scenes_per_shard=4)
        data_dir = simulate(cfg, root / "data" / f"p{t}", proposal=proposal, progress=progress)
        data = load_dataset(data_dir)
        rec_path = root / "scenes" / f"round-{t}.jsonl"
        done = _read_records(rec_path)
        todo = [i for i in range(scenes) if i not in done]
        with open(rec_path, "a") as fh, tqdm(total=scenes, initial=scenes - len(todo),
                                              unit="scene", disable=not progress,
                                              desc=f"coverage p̂{t}") as bar:
            for i in todo:
                ok = np.asarray(data["success"][i], bool)
                rec = _scene_record(i, data["points"][i], data["grasps"][i][ok], trained, t,
                                    settings, seed)
                rec["grasps"] = int(ok.size)
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                done[i] = rec
                bar.update(1)
        records = [done[i] for i in range(scenes)]
        result["rounds"].append(summarise_round(t, records, levels=levels, n_boot=n_boot,
                                                seed=seed))
    result["seconds"] = time.perf_counter() - start
    _atomic_write(root / COVERAGE_FILE, json.dumps(result, indent=1))
    fig = plot_coverage_rounds(result)
    tmp = root / "coverage.png.tmp"
    fig.savefig(tmp, format="png", dpi=110)
    os.replace(tmp, root / "coverage.png")
    return result
