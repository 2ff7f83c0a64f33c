r"""A self-contained HTML report of an SNRE run (``sbi-grasp report RUN_DIR``).

:func:`build_report` reads a run directory (:mod:`inference.snre`) and writes one HTML file
with every figure embedded as a base64 PNG and no external resource, so it opens offline in any
browser. Sections:

1. summary: what was run, how much data the networks saw, and warnings when the run is too
   small for its figures to mean much (e.g. the ``smoke`` preset);
2. the grasp success rate of each proposal on held-out scenes beside the paper's Table II
   (uniform 0.05 %, :math:`p_0` 0.96 %, :math:`p_1` 14 %, :math:`p_2` 19.6 %), with the failure
   reasons;
3. expected coverage per round (:func:`diagnostics.calibration.calibration`): curves of the
   ensemble and its members, the signed area :math:`\int (c(\alpha) - \alpha)\,d\alpha`
   (positive: conservative, negative: overconfident), the worst level, whether the diagonal
   leaves the 95 % Clopper–Pearson band, and SBC p-values when there are enough truths;
4. the distribution of per-scene success over held-out scenes (the paper's Fig. 6);
5. one held-out scene (the paper's Fig. 7): posterior samples of the last round's
   :math:`\hat p(h \mid S=1, P)` by GeodesicHMC and the MAP (eqs. 12-16);
6. health of those chains: trace and rank plots, the ArviZ summary
   (:func:`diagnostics.mcmc.mcmc_summary`: R-hat, ESS) and the sampler's acceptance and
   divergences;
7. the run's ``config.json`` and the versions of the software that produced the page.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
import os
import platform
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure

__all__ = ["PAPER_TABLE_II", "build_report", "figure_to_png", "coverage_verdict"]

#: The paper's Table II: grasp success rate (%) of grasps drawn from each proposal.
PAPER_TABLE_II: dict[str, float] = {"uniform": 0.05, "p0": 0.96, "p1": 14.0, "p2": 19.6}

#: Below this many positives a round's ratio estimator is reported as barely trained.
_FEW_POSITIVES = 100
#: Below this many truths a coverage curve is reported as indicative only.
_FEW_TRUTHS = 20

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1250px; color: #222; line-height: 1.45; padding: 0 1em; }
h1 { border-bottom: 2px solid #345; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: .8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #eef2f6; }
td.name, th.name { text-align: left; }
.warn { background: #fff4e0; border-left: 4px solid #e69500; padding: .5em 1em; }
.ok { color: #1a7f37; } .bad { color: #b3261e; }
figure { margin: 1em 0; } figcaption { font-size: .9em; color: #555; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
pre { background: #f6f8fa; padding: .8em; overflow-x: auto; font-size: .85em; }
.side { display: flex; gap: 2em; flex-wrap: wrap; align-items: flex-start; }
"""


def figure_to_png(fig: Figure, dpi: int = 90) -> bytes:
    """Render a figure to PNG bytes (Agg)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _img(fig: Figure, alt: str, caption: str, dpi: int = 90) -> str:
    data = base64.b64encode(figure_to_png(fig, dpi)).decode("ascii")
    return (f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else ("es" if noun.endswith("s") else "s"))


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _table(header: list[str], rows: list[list[Any]], *, row_attrs: list[str] | None = None,
           cls: str = "") -> str:
    head = "".join(f'<th class="name">{_esc(h)}</th>' if i == 0 else f"<th>{_esc(h)}</th>"
                   for i, h in enumerate(header))
    body = []
    for k, row in enumerate(rows):
        attrs = f" {row_attrs[k]}" if row_attrs else ""
        cells = "".join(f'<td class="name">{c}</td>' if i == 0 else f"<td>{c}</td>"
                        for i, c in enumerate(row))
        body.append(f"<tr{attrs}>{cells}</tr>")
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody>' \
           "</table>"


def coverage_verdict(entry: Mapping[str, Any], variant: str = "ensemble") -> dict[str, Any]:
    """Verdict on one variant of a calibration round.

    Args:
        entry: a round of :func:`diagnostics.calibration.calibration`.
        variant: ``ensemble`` or ``member-<i>``.

    Returns:
        ``{"verdict": "conservative" | "overconfident" | "calibrated" | "not estimated",
        "significant": bool, "area", "abs_area", "worst_level", "worst_gap"}``: the verdict
        follows the sign of the area; ``significant`` says whether the diagonal leaves the
        pointwise 95 % Clopper–Pearson band of the curve at some level.
    """
    v = (entry.get("variants") or {}).get(variant)
    if not v or v.get("summary") is None:
        return {"verdict": "not estimated", "significant": False, "area": math.nan,
                "abs_area": math.nan, "worst_level": math.nan, "worst_gap": math.nan}
    s = v["summary"]
    lv = np.asarray(entry["levels"])
    lower, upper = np.asarray(v["band"]["lower"]), np.asarray(v["band"]["upper"])
    significant = bool(((lv < lower - 1e-12) | (lv > upper + 1e-12)).any())
    if s["area"] > 0:
        verdict = "conservative"
    elif s["area"] < 0:
        verdict = "overconfident"
    else:
        verdict = "calibrated"
    return {"verdict": verdict, "significant": significant, **s}


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for label, dist in (("sbi-grasp", "sbi-grasp"), ("torch", "torch"), ("pyro", "pyro-ppl"),
                        ("pybullet", "pybullet"), ("geoopt", "geoopt"), ("numpy", "numpy"),
                        ("arviz-stats", "arviz-stats"), ("matplotlib", "matplotlib")):
        try:
            out[label] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[label] = "not installed"
    out["torch"] = torch.__version__
    return out


def _proposal_order(heldout: Mapping[str, Any]) -> list[str]:
    rounds = sorted((k for k in heldout if k.startswith("p") and k[1:].isdigit()),
                    key=lambda k: int(k[1:]))
    return (["uniform"] if "uniform" in heldout else []) + rounds + sorted(
        k for k in heldout if k != "uniform" and k not in rounds)


# ----------------------------------------------------------------------------------- sections
def _summary(root: Path, config: dict, metrics: dict, calib: dict) -> str:
    heldout = metrics.get("heldout", {})
    n_rounds = sum(1 for k in metrics if k.startswith("round-"))
    warnings = []
    for t in range(n_rounds):
        m = metrics.get(f"round-{t}", {})
        if m.get("positives", 0) < _FEW_POSITIVES:
            warnings.append(
                f"round {t}'s ratio ensemble was trained on {m.get('grasps', 0)} grasps with only "
                f"{m.get('positives', 0)} successes: it is barely trained, so the posteriors and "
                "figures below illustrate the pipeline rather than a usable planner.")
    iou = metrics.get("occupancy", {}).get("iou_heldout")
    if iou is not None and iou < 0.5:
        warnings.append(f"the occupancy network's held-out IoU is {iou:.2f} (< 0.5): the "
                        "position prior p(x | o=1, P) does not yet follow the objects.")
    for t, entry in calib["rounds"].items():
        n = entry["n_truths"]
        if n == 0:
            warnings.append(f"round {t}: no successful held-out grasp from p{t}, so its "
                            "coverage could not be estimated.")
        elif n < _FEW_TRUTHS:
            warnings.append(f"round {t}: coverage rests on {n} true grasp(s) only; its "
                            "confidence band is wide and the verdict is indicative.")
    n_scenes = config.get("heldout_scenes") or 0
    if heldout and n_scenes < 50:
        warnings.append(
            f"Table II uses {n_scenes} held-out scenes × {config.get('heldout_grasps')} grasps "
            "per proposal; differences of a few percent are within noise at this size.")
    gsr = ", ".join(f"{k} {100 * heldout[k]['gsr']:.2f} %" for k in _proposal_order(heldout))
    text = (f"<p>Run directory <code>{_esc(root)}</code>: model <code>{_esc(config.get('model'))}"
            f"</code>, {n_rounds} SNRE round(s), {config.get('members')} ensemble members, seed "
            f"{config.get('seed')}. Held-out grasp success rate per proposal: {_esc(gsr)}.</p>")
    if warnings:
        text += '<div class="warn"><b>Read with care:</b><ul>' + "".join(
            f"<li>{_esc(w)}</li>" for w in warnings) + "</ul></div>"
    rows = []
    for t in range(n_rounds):
        m = metrics.get(f"round-{t}", {})
        rows.append([f"round {t} (from p{t})", m.get("grasps", "–"), m.get("positives", "–"),
                     f"{100 * m.get('success_rate', math.nan):.2f} %",
                     f"{m.get('seconds', math.nan):.1f}"])
    if rows:
        text += "<h3>Training data per round</h3>" + _table(
            ["round", "grasps", "successes", "success rate", "training time [s]"], rows)
    if iou is not None:
        text += f"<p>Occupancy network: held-out IoU {iou:.3f}.</p>"
    return text


def _table_ii(metrics: dict) -> str:
    heldout = metrics.get("heldout", {})
    if not heldout:
        return "<p>No held-out evaluation in this run.</p>"
    names = _proposal_order(heldout)
    reason_names = next((v["reason_names"] for v in heldout.values() if "reason_names" in v), [])
    rows, attrs = [], []
    for name in names:
        h = heldout[name]
        per = np.asarray(h.get("per_scene_success", []), dtype=float)
        counts = h.get("reasons", [])
        total = sum(counts) if counts else 0
        successes = counts[0] if counts and reason_names and reason_names[0] == "success" \
            else "–"
        paper = PAPER_TABLE_II.get(name)
        row = [_esc(name), f"{100 * h['gsr']:.2f}", successes, total, len(per),
               "–" if paper is None else f"{paper:g}"]
        row += [f"{100 * c / total:.1f} %" if total else "–" for c in counts[1:]]
        rows.append(row)
        attrs.append(f'data-proposal="{_esc(name)}" data-gsr="{h["gsr"]!r}"')
    header = ["proposal", "GSR this run [%]", "successes", "grasps", "scenes", "paper [%]"]
    header += [f"{r}" for r in reason_names[1:]]
    return (_table(header, rows, row_attrs=attrs, cls="table-ii")
            + "<p>Paper's Table II: 7500 held-out scenes × 2000 grasps per proposal with a "
              "3-finger Robotiq hand; this run uses VGN's parallel-jaw Panda hand. The last "
              "columns split the failures by reason (share of all grasps).</p>"
            + _sampler_table(metrics))


def _sampler_table(metrics: dict) -> str:
    """The health of every proposal drawn by Markov chains (``metrics[...]["sampler"]``)."""
    from inference.health import HEALTH_KEYS

    entries = [(f"round-{t} data (p{t})", metrics[k]["sampler"])
               for t in range(1, 100) if "sampler" in metrics.get(k := f"round-{t}", {})]
    entries += [(f"held-out {name}", h["sampler"])
                for name, h in metrics.get("heldout", {}).items() if "sampler" in h]
    if not entries:
        return ""
    keys = [k for k in HEALTH_KEYS if k != "r_hat_components"]
    keys += ["r_hat_median", "r_hat_iid_median", "global_moves_accepted"]
    keys = [k for k in keys if any(k in rec for _, rec in entries)]

    def fmt(v):
        if isinstance(v, float) and not math.isfinite(v):
            return "–"
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    rows = [[_esc(label)] + [fmt(rec.get(k, math.nan)) for k in keys] for label, rec in entries]
    return ("<h3>The proposals' sampler</h3>"
            + _table(["proposal", *keys], rows, cls="sampler-health")
            + "<p>Per proposal, over its scenes: the largest R-hat and smallest bulk ESS (of the "
              "position and the rotation matrix's entries), the mean acceptance, the "
              "divergences, the smallest effective sample size of the starting points' "
              "importance weights and of distinct starting points. R-hat has its own noise: "
              "r_hat_iid (r_hat_iid_q95) is the median (95 % quantile) that exact independent "
              "draws of the same shape reach for the same statistic, r_hat_iid_median that of "
              "the median over scenes. An R-hat well above its floor means the chains "
              "disagree: the proposal's draws are not those of p_t.</p>")


def _coverage_section(calib: dict) -> str:
    from diagnostics.plots import plot_calibration

    parts = []
    if calib["rounds"]:
        fig = plot_calibration(calib)
        parts.append(_img(fig, "expected coverage per round",
                          "Expected coverage of highest-density regions: ensemble (thick, with "
                          "its 95 % Clopper–Pearson band) and each member alone (thin). Above "
                          "the diagonal: conservative; below: overconfident."))
    s = calib["settings"]
    parts.append(f"<p>Settings: up to {s['n_truths']} truths per round ({s['per_scene']} per "
                 f"scene), {s['m_samples']} GeodesicHMC samples per scene and variant "
                 f"({s['num_chains']} chains, {s['warmup_steps']} warm-up steps, "
                 f"{s['num_steps']} leapfrog steps), seed {s['seed']}.</p>")
    for t, entry in calib["rounds"].items():
        parts.append(f'<h3 id="coverage-round-{_esc(t)}">Round {_esc(t)}: p̂<sub>{_esc(t)}'
                     f"</sub> ∝ p<sub>{_esc(t)}</sub> r̂<sub>{_esc(t)}</sub></h3>")
        if not entry.get("variants"):
            parts.append(f'<p class="coverage-verdict" data-round="{_esc(t)}" '
                         f'data-verdict="not estimated">{_esc(entry.get("note", ""))}</p>')
            continue
        ens = coverage_verdict(entry)
        sig = ("the diagonal leaves the 95 % band" if ens["significant"]
               else "the diagonal stays inside the 95 % band: not significant")
        cls = "ok" if ens["verdict"] == "conservative" else "bad"
        parts.append(
            f'<p class="coverage-verdict" data-round="{_esc(t)}" '
            f'data-verdict="{ens["verdict"]}">Ensemble: <b class="{cls}">{ens["verdict"]}</b> '
            f"(area {ens['area']:+.3f}, worst gap {ens['worst_gap']:+.3f} at level "
            f"{ens['worst_level']:.2f}; {sig}). {_count(entry['n_truths'], 'truth')} on "
            f"{_count(len(entry.get('scenes', [])), 'held-out scene')}, out of "
            f"{_count(entry.get('heldout_successes', 0), 'success')} among "
            f"{entry.get('heldout_grasps', '?')} held-out grasps from p{_esc(t)}.</p>")
        rows = []
        for name in entry["variants"]:
            v = coverage_verdict(entry, name)
            rows.append([_esc(name), v["verdict"], "yes" if v["significant"] else "no",
                         f"{v['area']:+.3f}", f"{v['abs_area']:.3f}", f"{v['worst_level']:.2f}",
                         f"{v['worst_gap']:+.3f}"])
        parts.append(_table(["variant", "verdict", "outside band", "area", "|area|",
                             "worst level", "gap there"], rows, cls="coverage-table"))
        sbc = entry["variants"]["ensemble"]["sbc"]
        if sbc.get("p_value"):
            parts.append("<p>SBC uniformity (χ² p-values, ensemble):</p>" + _table(
                ["statistic", "p-value"],
                [[_esc(n), f"{p:.3f}"] for n, p in zip(sbc["statistics"], sbc["p_value"],
                                                        strict=True)]))
        else:
            parts.append("<p>SBC ranks: too few truths for a χ² test of uniformity (ranks "
                         "stored in calibration.json).</p>")
    return "".join(parts)


def _fig6(metrics: dict) -> str:
    from diagnostics.plots import plot_success_distribution

    heldout = metrics.get("heldout", {})
    per = {k: heldout[k]["per_scene_success"] for k in _proposal_order(heldout)
           if heldout[k].get("per_scene_success")}
    if not per:
        return "<p>No per-scene success rates in metrics.json.</p>"
    fig = plot_success_distribution(per, reference=PAPER_TABLE_II)
    return _img(fig, "per-scene success distribution",
                "Per-scene success rate over held-out scenes for each proposal (dots: scenes; "
                "black: mean; red dotted: the paper's GSR). Compare with the paper's Fig. 6.")


def _scene_and_chains(root: Path, config: dict, scene_index: int, seed: int) -> str:
    from diagnostics.mcmc import mcmc_summary, sampler_summary, to_datatree
    from diagnostics.plots import plot_ranks, plot_scene_posterior, plot_traces
    from inference.hmc import chains
    from inference.snre import load_run
    from sbi_grasp.data.generate import load_dataset

    source = next((root / "heldout" / n for n in ("uniform", "p0")
                   if (root / "heldout" / n / "dataset.json").exists()), None)
    if source is None:
        return "<p>No held-out scenes in this run.</p>"
    data = load_dataset(source)
    n_scenes = len(data["points"])
    if not 0 <= scene_index < n_scenes:
        raise ValueError(f"scene_index {scene_index} is out of range: the run has {n_scenes} "
                         "held-out scenes")
    run = load_run(root)
    post = run.posterior(data["points"][scene_index])
    n_chains = min(int(config.get("hmc_chains", 16)), 16)
    draws, warmup = 40, max(int(config.get("hmc_warmup", 30)), 30)
    steps = int(config.get("hmc_steps", 4))
    sites, mcmc = post.sample(draws, num_chains=n_chains, warmup_steps=warmup, num_steps=steps,
                              seed=seed, return_mcmc=True)
    best = post.map(num_candidates=512, top_k=8, num_steps=50, seed=seed)
    from inference.posterior import sites_to_grasps

    grasps = sites_to_grasps(sites["x"], sites["q"]).double().numpy()
    t = len(run.estimators)
    what = f"p̂{t}" if t else "the prior p0"
    fig7 = plot_scene_posterior(data["points"][scene_index], grasps,
                                best["grasp"].double().numpy(),
                                title=f"held-out scene {scene_index}: samples of {what}")
    grouped = {k: v.detach() for k, v in chains(mcmc).items() if k in ("x", "q")}
    if grouped["q"].shape[-1] == 2:  # 4-DoF: yaw vectors → quaternions for the statistics
        grouped["q"] = sites_to_grasps(grouped["x"], grouped["q"])[..., 3:]
    stats = {k: v.detach() for k, v in mcmc.kernel.sample_stats().items()}
    tree = to_datatree(grouped, stats)
    table = mcmc_summary(tree)
    per_chain = sampler_summary(tree)
    attrs = table.attrs
    lp = float(best["log_prob"])
    parts = [
        _img(fig7, "posterior on one held-out scene",
             f"Held-out scene {scene_index}: {len(grasps)} GeodesicHMC samples of {what} "
             f"(orange; the first ten drawn as grippers), the MAP grasp (red; log density "
             f"{lp:.2f}), the position marginals and the approach axis on a Mollweide "
             "projection (★: top-down). Compare with the paper's Fig. 7."),
        "<h2 id='mcmc'>MCMC health of these chains</h2>",
        f"<p>{attrs['num_chains']} chains × {attrs['num_draws']} draws after {warmup} warm-up "
        f"steps, {steps} leapfrog steps per transition. Mean acceptance "
        f"{attrs.get('mean_acceptance', math.nan):.3f}, {attrs.get('num_divergent', 0)} "
        f"divergent transitions, max R-hat {attrs['max_r_hat']:.3f}, min bulk ESS "
        f"{attrs['min_ess_bulk']:.0f}. R-hat above 1.01 means the chains have not mixed.</p>",
        _img(plot_traces(tree), "trace plots", "Trace plots of the position and of the "
             "sign-invariant orientation statistics (one colour per chain)."),
        _img(plot_ranks(tree), "rank plots", "Rank plots: each chain's ranks among all draws; "
             "flat histograms mean the chains sample the same distribution."),
        "<h3>ArviZ summary</h3>",
        table.to_html(float_format=lambda v: f"{v:.4g}", classes="arviz-summary", border=0),
        "<h3>Per chain</h3>",
        per_chain.to_html(float_format=lambda v: f"{v:.4g}", classes="sampler-summary",
                          border=0),
    ]
    return "".join(parts)


def _provenance(root: Path, config: dict) -> str:
    versions = _versions()
    rows = [[_esc(k), _esc(v)] for k, v in versions.items()]
    return ("<h3>Configuration (config.json)</h3>"
            f'<pre class="config">{_esc(json.dumps(config, indent=2))}</pre>'
            "<h3>Software</h3>" + _table(["package", "version"], rows, cls="versions"))


def build_report(run_dir: str | Path, out: str | Path | None = None, *, scene_index: int = 0,
                 seed: int = 0, calibration_settings: Mapping[str, Any] | None = None) -> Path:
    """Write the HTML report of an SNRE run; returns its path.

    Args:
        run_dir: the run directory (``config.json``, ``metrics.json``, networks, held-out data).
        out: output file; default ``run_dir/report.html``.
        scene_index: the held-out scene shown in the Fig. 7 section.
        seed: seed of the calibration and of the scene's sampler and MAP.
        calibration_settings: keyword arguments for
            :func:`~diagnostics.calibration.calibration` (``n_truths``, ``m_samples``, ...).

    Returns:
        The path written (atomically: a temporary file in the same folder, then renamed).

    Raises:
        FileNotFoundError: not a run directory.
        ValueError: ``scene_index`` out of range.
        TypeError: ``scene_index`` or ``seed`` not integers.
    """
    from diagnostics.calibration import calibration

    for name, value in (("scene_index", scene_index), ("seed", seed)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    root = Path(run_dir)
    if not (root / "config.json").exists():
        raise FileNotFoundError(f"{root} is not an SNRE run directory (no config.json)")
    config = json.loads((root / "config.json").read_text())
    metrics_path = root / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    calib = calibration(root, seed=int(seed), **dict(calibration_settings or {}))
    out_path = root / "report.html" if out is None else Path(out)
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    body = [
        f"<h1>sbi-grasp run report</h1><p>Generated {now} from <code>{_esc(root.resolve())}"
        "</code>.</p>",
        "<h2 id='summary'>Summary</h2>", _summary(root, config, metrics, calib),
        "<h2 id='table-ii'>Grasp success rate per proposal (Table II)</h2>",
        "<div class='side'>", _table_ii(metrics), "</div>",
        "<h2 id='coverage'>Expected coverage</h2>", _coverage_section(calib),
        "<h2 id='fig6'>Per-scene success over held-out scenes (Fig. 6)</h2>", _fig6(metrics),
        "<h2 id='fig7'>Posterior on a held-out scene (Fig. 7)</h2>",
        _scene_and_chains(root, config, int(scene_index), int(seed)),
        "<h2 id='provenance'>What produced this page</h2>", _provenance(root, config),
    ]
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>sbi-grasp report: {_esc(root.name)}</title><style>{_CSS}</style></head>"
            f"<body>{''.join(body)}</body></html>")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.{os.getpid()}.tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out_path)
    return out_path
