r"""Coverage of the trained posteriors of an SNRE run: per round, per ensemble member, ensemble.

Round t of a run (:mod:`inference.snre`) learns the posterior

.. math::

    \hat p_t(h \mid S=1, P) \propto p_t(h \mid P)\, \hat r_t(S=1 \mid h, P)
    = p_0(h \mid P) \prod_{k \le t} \hat r_k(S=1 \mid h, P),

where :math:`p_t \propto p_0 \prod_{k<t} \hat r_k` is that round's proposal and :math:`p_0` the
occupancy prior (eq. 4) times the uniform orientation. Pairs :math:`(h^*, P)` from the joint
:math:`p_t(h \mid P)\, p(S=1 \mid h, P)\, p(P)` are exactly the *successful* grasps of data
simulated from :math:`p_t`, so the held-out datasets of the run (``heldout/p<t>/``, simulated on
held-out scenes) supply true parameters :math:`h^* \sim p_t(h \mid S=1, P)` without any extra
simulation. For each round :func:`calibration`

1. picks up to ``n_truths`` successful held-out grasps (at most ``per_scene`` per scene, scenes
   taken round-robin in a random order);
2. for every scene with a truth and every *variant* of the posterior (the ensemble
   :math:`\hat r_t`, and each member :math:`r_{t,i}` alone in its place, with the earlier rounds
   kept as ensembles) draws ``m_samples`` samples by :class:`~inference.hmc.GeodesicHMC`
   (:meth:`~inference.posterior.GraspPosterior.sample`) and evaluates the unnormalised
   :math:`\log \hat p_t` at the truths and at the samples
   (:meth:`~inference.posterior.GraspPosterior.log_prob`; the normalising constant is common to
   both and cancels);
3. feeds :func:`~diagnostics.coverage.expected_coverage` (the truths of one scene share that
   scene's samples: each truth is still compared with draws of its own posterior) and
   summarises the curve (:func:`~diagnostics.coverage.coverage_summary`, the Clopper–Pearson
   band, which treats truths as independent, and the bootstrap band over scenes of
   :func:`~diagnostics.coverage.bootstrap_coverage`, which does not; the same code serves
   :mod:`diagnostics.calibrate`);
4. as a second view, SBC ranks (:func:`~diagnostics.sbc.sbc_ranks`) of the three position
   coordinates and the sign-invariant orientation statistics
   (:func:`~diagnostics.sbc.orientation_statistics`) of each truth among its samples.

The result is stored as ``calibration.json`` in the run directory (written atomically) and
reused by later calls with the same settings.

Caveat: the truths come from the proposal :math:`p_t` as it was *sampled* (exactly for
:math:`t = 0`, by HMC for :math:`t \ge 1`), and the posterior samples are HMC draws too; a
sampler that has not mixed shows up as miscalibration here.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from diagnostics.coverage import (
    bootstrap_coverage,
    coverage_band,
    coverage_contributions,
    coverage_summary,
)
from diagnostics.sbc import (
    ORIENTATION_STATISTICS,
    orientation_statistics,
    sbc_ranks,
    sbc_uniformity,
)

__all__ = [
    "CALIBRATION_FILE",
    "SBC_STATISTICS",
    "PosteriorLike",
    "select_truths",
    "grasp_statistics",
    "posterior_coverage",
    "calibration",
]

#: File name of the stored result in a run directory.
CALIBRATION_FILE = "calibration.json"

#: Names of the SBC statistics, in order: the position, then the orientation statistics.
SBC_STATISTICS = ("x", "y", "z", *ORIENTATION_STATISTICS)

_FORMAT_VERSION = 1


class PosteriorLike(Protocol):
    """What :func:`posterior_coverage` needs of a posterior (``GraspPosterior`` is one).

    ``sample`` returns site values ``{"x": (N, 3), "q": (N, 4|2)}`` with
    ``N = num_samples * num_chains``; ``log_prob(x, q)`` the unnormalised log density ``(N,)``.
    An optional ``dof`` attribute (6 or 4) says how grasps map to sites (default 6).
    """

    def sample(self, num_samples: int, *, num_chains: int, warmup_steps: int, num_steps: int,
               seed: int | None) -> dict[str, torch.Tensor]: ...

    def log_prob(self, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor: ...


def _check_int(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def select_truths(success, n_truths: int, *, per_scene: int = 2,
                  rng: np.random.Generator) -> list[tuple[int, int]]:
    """Choose up to ``n_truths`` successful grasps, at most ``per_scene`` per scene.

    Scenes are visited in a random order, round-robin (one truth per scene per pass), so the
    truths spread over as many scenes as possible; within a scene the grasps are random.

    Args:
        success: ``(S, M)`` booleans, grasp ``j`` of scene ``i`` lifted its object.
        n_truths: most truths returned (``>= 1``).
        per_scene: most truths per scene (``>= 1``).
        rng: the random stream.

    Returns:
        ``[(scene, grasp), ...]`` sorted, of length ``min(n_truths, available)``.

    Raises:
        ValueError: ``success`` not 2-D, counts below 1.
        TypeError: non-integer counts.
    """
    n_truths = _check_int(n_truths, "n_truths", 1)
    per_scene = _check_int(per_scene, "per_scene", 1)
    ok = np.asarray(success, dtype=bool)
    if ok.ndim != 2:
        raise ValueError(f"success must have shape (scenes, grasps), got {ok.shape}")
    pools = {int(i): list(rng.permutation(np.flatnonzero(ok[i]))[:per_scene])
             for i in rng.permutation(len(ok)) if ok[i].any()}
    chosen: list[tuple[int, int]] = []
    while pools and len(chosen) < n_truths:
        for i in list(pools):
            if len(chosen) == n_truths:
                break
            chosen.append((i, int(pools[i].pop(0))))
            if not pools[i]:
                del pools[i]
    return sorted(chosen)


def grasp_statistics(grasps) -> np.ndarray:
    """The SBC statistics of grasps: position and sign-invariant orientation statistics.

    Args:
        grasps: ``(*, 7)`` simulator grasps ``(x, q)``, ``q`` a scalar-last unit quaternion.

    Returns:
        ``(*, 11)`` NumPy array, columns named by ``SBC_STATISTICS``.
    """
    g = np.asarray(grasps.detach().cpu().numpy() if isinstance(grasps, torch.Tensor) else grasps,
                   dtype=np.float64)
    if g.ndim < 1 or g.shape[-1] != 7:
        raise ValueError(f"grasps must have shape (*, 7), got {g.shape}")
    q = g[..., 3:] / np.linalg.norm(g[..., 3:], axis=-1, keepdims=True)
    return np.concatenate([g[..., :3], orientation_statistics(q)], -1)


def _sites_to_grasps(x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    from inference.posterior import sites_to_grasps

    return sites_to_grasps(x.detach().double(), q.detach().double())


def _draw(posterior: PosteriorLike, m: int, *, num_chains: int, warmup_steps: int,
          num_steps: int, seed: int) -> dict[str, torch.Tensor]:
    chains = min(num_chains, m)
    draws = math.ceil(m / chains)
    sites = posterior.sample(draws, num_chains=chains, warmup_steps=warmup_steps,
                             num_steps=num_steps, seed=seed)
    for key in ("x", "q"):
        if key not in sites:
            raise ValueError(f"posterior.sample must return site '{key}', got {sorted(sites)}")
    n = len(sites["x"])
    if n < m:
        raise ValueError(f"posterior.sample returned {n} samples, expected at least {m}")
    keep = torch.as_tensor(np.random.default_rng(seed).permutation(n)[:m])
    return {k: sites[k][keep].detach() for k in ("x", "q")}


def _variant_result(lp_truth: np.ndarray, lp_samples: np.ndarray, stat_truth: np.ndarray,
                    stat_samples: np.ndarray, levels, rng: np.random.Generator,
                    groups: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    lv, terms = coverage_contributions(lp_truth, lp_samples, levels)
    cov = terms.mean(0)
    lower, upper = coverage_band(cov, len(lp_truth))
    groups = np.arange(len(lp_truth)) if groups is None else groups
    boot = bootstrap_coverage(terms, groups, n_boot=1000,
                              rng=np.random.default_rng(rng.integers(2**32)))
    ranks = sbc_ranks(stat_truth, stat_samples, rng=rng)
    m = lp_samples.shape[1]
    p_values, bins = None, None
    # The most bins (up to 20) that leave at least 5 expected ranks in each; none below 10 truths.
    for b in range(min(20, m + 1, len(ranks) // 5), 1, -1):
        try:
            p_values = sbc_uniformity(ranks, m, bins=b)["p_value"].tolist()
        except ValueError:
            continue
        bins = b
        break
    try:
        summary = coverage_summary(lv, cov)
    except ValueError:  # a single level or unsorted levels have no area
        summary = None
    return lv, {
        "coverage": cov.tolist(),
        "summary": summary,
        "band": {"lower": lower.tolist(), "upper": upper.tolist()},
        # truths of one scene share its samples: the interval that resamples whole scenes
        "bootstrap_band": {"lower": boot["low"].tolist(), "upper": boot["high"].tolist(),
                           "scenes": boot["scenes"]},
        "log_prob_truth": lp_truth.tolist(),
        "sbc": {"statistics": list(SBC_STATISTICS), "m": int(m), "ranks": ranks.tolist(),
                "p_value": p_values, "bins": bins},
    }


def posterior_coverage(variants: Mapping[str, Sequence[PosteriorLike]],
                       truths: Sequence[Any], *, m_samples: int = 64, num_chains: int = 16,
                       warmup_steps: int = 30, num_steps: int = 4, seed: int = 0,
                       levels=None) -> dict[str, Any]:
    """Expected coverage and SBC ranks of several posterior variants on the same scenes.

    Args:
        variants: variant name → one posterior per scene (same length as ``truths``), e.g.
            ``{"ensemble": [...], "member-0": [...]}``.
        truths: per scene, the true grasps ``(k_i, 7)`` (``k_i >= 1``; NumPy or tensor).
        m_samples: posterior samples per scene (``>= 1``).
        num_chains, warmup_steps, num_steps: passed to each posterior's ``sample``.
        seed: root seed; scene ``i`` of variant ``v`` samples with a seed spawned from it.
        levels: credibility levels (``None``: ``DEFAULT_LEVELS`` points on [0, 1]).

    Returns:
        ``{"levels": [L], "n_truths": n, "variants": {name: {"coverage": [L],
        "summary": coverage_summary, "band": {"lower", "upper"}, "log_prob_truth": [n],
        "sbc": {"statistics", "m", "ranks": [n][11], "p_value": [11] or None,
        "bins"}}}}`` (SBC p-values of a χ² test with the most bins, up to 20, that keep 5
        expected ranks per bin; ``None`` when there are too few truths).

    Raises:
        ValueError: no variants, lengths that disagree, empty or malformed truths.
        TypeError: non-integer sampler settings.
    """
    m_samples = _check_int(m_samples, "m_samples", 1)
    num_chains = _check_int(num_chains, "num_chains", 1)
    warmup_steps = _check_int(warmup_steps, "warmup_steps", 0)
    num_steps = _check_int(num_steps, "num_steps", 1)
    if not variants:
        raise ValueError("variants must name at least one posterior variant")
    truth_grasps = []
    for i, t in enumerate(truths):
        g = torch.as_tensor(np.asarray(t), dtype=torch.float64)
        if g.ndim != 2 or g.shape[0] < 1 or g.shape[1] != 7:
            raise ValueError(f"truths[{i}] must have shape (k, 7) with k >= 1, got "
                             f"{tuple(g.shape)}")
        truth_grasps.append(g)
    if not truth_grasps:
        raise ValueError("truths is empty: there is nothing to calibrate against")
    from inference.posterior import grasps_to_sites

    out: dict[str, Any] = {"levels": None, "n_truths": int(sum(len(g) for g in truth_grasps)),
                           "variants": {}}
    for v, (name, posteriors) in enumerate(variants.items()):
        posteriors = list(posteriors)
        if len(posteriors) != len(truth_grasps):
            raise ValueError(f"variant '{name}' has {len(posteriors)} posteriors for "
                             f"{len(truth_grasps)} scenes of truths")
        lp_truth, lp_samples, st_truth, st_samples, groups = [], [], [], [], []
        for i, (post, g) in enumerate(zip(posteriors, truth_grasps, strict=True)):
            scene_seed = int(np.random.SeedSequence(seed, spawn_key=(v, i)).generate_state(1)[0])
            sites = _draw(post, m_samples, num_chains=num_chains, warmup_steps=warmup_steps,
                          num_steps=num_steps, seed=scene_seed)
            dof = getattr(post, "dof", 6)
            t_sites = grasps_to_sites(g.numpy(), dof)
            with torch.no_grad():
                lt = post.log_prob(t_sites[:, :3], t_sites[:, 3:])
                ls = post.log_prob(sites["x"], sites["q"])
            lt = np.asarray(lt.detach().double().cpu(), dtype=np.float64).reshape(len(g))
            ls = np.asarray(ls.detach().double().cpu(), dtype=np.float64).reshape(m_samples)
            # A truth of zero prior density (e.g. outside the occupancy prior's support) ranks
            # below every sample: NaN from -inf arithmetic would hide that, so map it to -inf.
            lt = np.where(np.isnan(lt), -np.inf, lt)
            lp_truth.append(lt)
            groups += [i] * len(lt)
            lp_samples.append(np.broadcast_to(ls, (len(g), m_samples)))
            st_truth.append(grasp_statistics(g))
            sample_grasps = grasp_statistics(_sites_to_grasps(sites["x"], sites["q"]))
            st_samples.append(np.broadcast_to(sample_grasps, (len(g), *sample_grasps.shape)))
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(v, 2**31)))
        lv, res = _variant_result(np.concatenate(lp_truth), np.concatenate(lp_samples),
                                  np.concatenate(st_truth), np.concatenate(st_samples), levels,
                                  rng, np.asarray(groups))
        out["levels"] = lv.tolist()
        out["variants"][name] = res
    return out


# --------------------------------------------------------------------------- run directories
def _atomic_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _available_rounds(root: Path) -> list[int]:
    t = 0
    while (root / f"round-{t}" / "ratio.pt").exists():
        t += 1
    return [k for k in range(t) if (root / "heldout" / f"p{k}" / "dataset.json").exists()]


def _round_calibration(root: Path, t: int, occupancy, estimators, model: str,
                       settings: dict) -> dict:
    from inference.posterior import GraspPosterior
    from sbi_grasp.data.generate import load_dataset

    start = time.perf_counter()
    data = load_dataset(root / "heldout" / f"p{t}")
    rng = np.random.default_rng(np.random.SeedSequence(settings["seed"], spawn_key=(t,)))
    chosen = select_truths(data["success"], settings["n_truths"],
                           per_scene=settings["per_scene"], rng=rng)
    entry: dict[str, Any] = {
        "proposal": f"p{t}", "n_truths": len(chosen), "truths": [list(c) for c in chosen],
        "heldout_grasps": int(data["success"].size),
        "heldout_successes": int(data["success"].sum()),
        "members": len(estimators[t].members),
    }
    if not chosen:
        entry.update(levels=None, variants={}, scenes=[],
                     note=f"no successful grasp among the {data['success'].size} held-out grasps "
                          f"drawn from p{t}: coverage cannot be estimated")
        entry["seconds"] = time.perf_counter() - start
        return entry
    scenes = sorted({i for i, _ in chosen})
    truths = [data["grasps"][i][[j for s, j in chosen if s == i]] for i in scenes]
    earlier = list(estimators[:t])
    replacements = {"ensemble": estimators[t]}
    replacements.update({f"member-{i}": member
                         for i, member in enumerate(estimators[t].members)})
    variants = {name: [GraspPosterior(data["points"][i], occupancy, [*earlier, ratio],
                                      model=model) for i in scenes]
                for name, ratio in replacements.items()}
    result = posterior_coverage(
        variants, truths, m_samples=settings["m_samples"], num_chains=settings["num_chains"],
        warmup_steps=settings["warmup_steps"], num_steps=settings["num_steps"],
        seed=int(np.random.SeedSequence(settings["seed"], spawn_key=(t,)).generate_state(1)[0]),
        levels=settings["levels"])
    entry.update(levels=result["levels"], variants=result["variants"], scenes=scenes)
    entry["seconds"] = time.perf_counter() - start
    return entry


def calibration(run_dir: str | Path, rounds: Sequence[int] | None = None, *, n_truths: int = 32,
                m_samples: int = 64, seed: int = 0, per_scene: int = 2,
                num_chains: int | None = None, warmup_steps: int | None = None,
                num_steps: int | None = None, levels: int = 51,
                recompute: bool = False) -> dict[str, Any]:
    """Coverage of every round's posterior (ensemble and each member), stored in the run.

    Args:
        run_dir: an SNRE run directory (:mod:`inference.snre`) with ``round-<t>/ratio.pt`` and
            ``heldout/p<t>/`` for the rounds to check.
        rounds: rounds to check; ``None``: every round with a ratio and held-out data.
        n_truths: most true grasps per round (``>= 1``).
        m_samples: posterior samples per scene and variant.
        seed: root seed of the truth selection and the samplers.
        per_scene: most truths per held-out scene.
        num_chains, warmup_steps, num_steps: GeodesicHMC settings; ``None`` takes the run's
            ``hmc_chains``, ``max(hmc_warmup, 30)`` and ``hmc_steps``.
        levels: number of evenly spaced credibility levels on [0, 1] (``>= 2``).
        recompute: ignore a stored ``calibration.json``.

    Returns:
        ``{"version", "settings", "rounds": {"<t>": {"proposal", "n_truths", "truths",
        "scenes", "levels", "variants": {"ensemble" | "member-<i>": ...}, "seconds", ...}}}``
        (variant entries as in :func:`posterior_coverage`; a round without a successful
        held-out grasp has empty ``variants`` and a ``note``). The same dict is stored as
        ``run_dir/calibration.json`` and returned as is when the stored settings match.

    Raises:
        FileNotFoundError: not a run directory.
        ValueError: rounds that the run does not have, bad settings.
    """
    root = Path(run_dir)
    cfg_path = root / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{root} is not an SNRE run directory (no config.json)")
    config = json.loads(cfg_path.read_text())
    available = _available_rounds(root)
    if rounds is None:
        rounds = available
    else:
        if isinstance(rounds, int | str):
            raise TypeError("rounds must be a sequence of round numbers, e.g. [0, 1]")
        rounds = sorted({_check_int(t, "round", 0) for t in rounds})
        missing = [t for t in rounds if t not in available]
        if missing:
            raise ValueError(f"rounds {missing} are not in {root} (available: {available}; a "
                             "round needs round-<t>/ratio.pt and heldout/p<t>/)")
    levels = _check_int(levels, "levels", 2)
    settings = {
        "n_truths": _check_int(n_truths, "n_truths", 1),
        "m_samples": _check_int(m_samples, "m_samples", 1),
        "seed": _check_int(seed, "seed", 0),
        "per_scene": _check_int(per_scene, "per_scene", 1),
        "num_chains": _check_int(config["hmc_chains"] if num_chains is None else num_chains,
                                 "num_chains", 1),
        "warmup_steps": _check_int(max(config["hmc_warmup"], 30) if warmup_steps is None
                                   else warmup_steps, "warmup_steps", 0),
        "num_steps": _check_int(config["hmc_steps"] if num_steps is None else num_steps,
                                "num_steps", 1),
        "levels": levels,
    }
    path = root / CALIBRATION_FILE
    stored: dict[str, Any] | None = None
    if path.exists() and not recompute:
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError:
            stored = None
        if (stored is None or stored.get("version") != _FORMAT_VERSION
                or stored.get("settings") != settings):
            stored = None
    result = stored or {"version": _FORMAT_VERSION, "settings": settings, "rounds": {}}
    todo = [t for t in rounds if str(t) not in result["rounds"]]
    if todo:
        from inference.snre import load_run

        run = load_run(root)
        lv = np.linspace(0.0, 1.0, levels)
        for t in todo:
            result["rounds"][str(t)] = _round_calibration(
                root, t, run.occupancy, run.estimators, run.config.model,
                {**settings, "levels": lv})
        result["rounds"] = dict(sorted(result["rounds"].items(), key=lambda kv: int(kv[0])))
        _atomic_json(path, result)
    return {**result, "rounds": {k: v for k, v in result["rounds"].items()
                                 if int(k) in rounds}}
