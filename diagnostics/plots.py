r"""Figures of an SNRE run: coverage, per-scene success, one scene's posterior, MCMC chains.

Every function returns a :class:`matplotlib.figure.Figure` (``fig.savefig`` renders with Agg);
all but the ArviZ ones are built without ``pyplot``.

* :func:`plot_coverage`, :func:`plot_calibration`: expected coverage curves
  :math:`c(\alpha)` of the ensemble (thick) and of each member (thin) against the diagonal, with
  the ensemble's pointwise 95 % Clopper–Pearson band; above the diagonal is conservative, below
  overconfident (:mod:`diagnostics.coverage`).
* :func:`plot_success_distribution`: the distribution over held-out scenes of the per-scene
  success rate :math:`p(S=1 \mid P)` of grasps drawn from each proposal (the paper's Fig. 6).
* :func:`plot_scene_posterior`: one scene (the paper's Fig. 7): the point cloud with posterior
  samples and the MAP grasp as a gripper, the marginals of the position :math:`x`, and the
  approach axis (third column of :math:`R(q)`, sign-invariant) on a Mollweide projection as
  longitude :math:`\operatorname{atan2}(a_y, a_x)` and latitude :math:`\arcsin a_z`; top-down
  (:math:`a = -e_z`) is the south pole.
* :func:`plot_traces`, :func:`plot_ranks`: trace and rank plots (Vehtari et al. 2021) of the
  scalar components of a :func:`~diagnostics.mcmc.to_datatree` posterior, drawn by
  ``arviz_plots``; in a rank plot the draws of all chains are ranked together and each chain's
  ECDF of ranks should stay inside the envelope of uniform ranks. These two come through
  ``pyplot`` (ArviZ's matplotlib backend) and are closed there before they are returned.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from diagnostics.arrays import as_numpy
from sbi_grasp.geometry import quat_to_matrix

__all__ = [
    "plot_coverage",
    "plot_calibration",
    "plot_success_distribution",
    "approach_lonlat",
    "plot_scene_posterior",
    "scalar_components",
    "plot_traces",
    "plot_ranks",
]

_ENSEMBLE = "ensemble"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")




# ------------------------------------------------------------------------------------ coverage
def _coverage_axes(ax, levels: np.ndarray, curves: Mapping[str, np.ndarray], n: int,
                   ensemble: str, title: str | None) -> None:
    from diagnostics.coverage import coverage_band

    ax.plot([0, 1], [0, 1], color="0.4", linestyle="--", linewidth=1, label="calibrated")
    if ensemble in curves:
        lower, upper = coverage_band(curves[ensemble], n)
        ax.fill_between(levels, lower, upper, color="tab:blue", alpha=0.15, linewidth=0,
                        label="95 % Clopper–Pearson")
    for name, cov in curves.items():
        if name == ensemble:
            continue
        ax.plot(levels, cov, linewidth=0.9, alpha=0.8, label=name)
    if ensemble in curves:
        ax.plot(levels, curves[ensemble], color="tab:blue", linewidth=2.6, label=ensemble)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="credibility level", ylabel="expected coverage",
           aspect="equal")
    ax.text(0.04, 0.93, "conservative", transform=ax.transAxes, fontsize=8, color="0.35")
    ax.text(0.55, 0.05, "overconfident", transform=ax.transAxes, fontsize=8, color="0.35")
    ax.set_title(title or _count(n, "truth"), fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=7,
              frameon=False)


def _check_curves(levels, curves: Mapping[str, object], n: int) -> tuple[np.ndarray, dict]:
    lv = as_numpy(levels, "levels")
    if lv.ndim != 1 or lv.size < 2:
        raise ValueError(f"levels must have shape (L,) with L >= 2, got {lv.shape}")
    if not curves:
        raise ValueError("curves must hold at least one coverage curve")
    out = {}
    for name, cov in curves.items():
        c = as_numpy(cov, f"curves['{name}']")
        if c.shape != lv.shape:
            raise ValueError(f"curves['{name}'] has shape {c.shape}, levels {lv.shape}")
        out[str(name)] = c
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a positive number of truths, got {n!r}")
    return lv, out


def plot_coverage(levels, curves: Mapping[str, object], n: int, *, ensemble: str = _ENSEMBLE,
                  title: str | None = None) -> Figure:
    """Coverage curves of one posterior: members thin, the ensemble thick, with its band.

    Args:
        levels: ``(L,)`` credibility levels.
        curves: name → ``(L,)`` coverage; the entry named ``ensemble`` is drawn thick with its
            95 % Clopper–Pearson band (:func:`~diagnostics.coverage.coverage_band`).
        n: number of truths behind the curves.
        ensemble: the name of the ensemble's curve.
        title: panel title (default ``n = ... truths``).

    Returns:
        The figure.
    """
    lv, cv = _check_curves(levels, curves, n)
    fig = Figure(figsize=(4.6, 5.2), layout="constrained")
    _coverage_axes(fig.add_subplot(), lv, cv, int(n), ensemble, title)
    return fig


def plot_calibration(calib: Mapping) -> Figure:
    """One coverage panel per round of a :func:`~diagnostics.calibration.calibration` result.

    A round without truths gets an empty panel that says so.
    """
    rounds = calib.get("rounds") if isinstance(calib, Mapping) else None
    if not rounds:
        raise ValueError("calib has no rounds (expected the dict returned by calibration())")
    fig = Figure(figsize=(4.6 * len(rounds), 5.4), layout="constrained")
    for k, (t, entry) in enumerate(rounds.items()):
        ax = fig.add_subplot(1, len(rounds), k + 1)
        if not entry.get("variants"):
            ax.text(0.5, 0.5, "no successful held-out grasp:\ncoverage not estimated",
                    ha="center", va="center", transform=ax.transAxes)
            ax.set(xlim=(0, 1), ylim=(0, 1), aspect="equal", xlabel="credibility level")
            ax.set_title(f"round {t} (p̂{t})", fontsize=10)
            continue
        curves = {name: v["coverage"] for name, v in entry["variants"].items()}
        lv, cv = _check_curves(entry["levels"], curves, entry["n_truths"])
        _coverage_axes(ax, lv, cv, int(entry["n_truths"]), _ENSEMBLE,
                       f"round {t}: {_count(entry['n_truths'], 'truth')}, "
                       f"{_count(len(entry.get('scenes', [])), 'scene')}")
    return fig


# --------------------------------------------------------------------- per-scene success (Fig 6)
def plot_success_distribution(per_scene: Mapping[str, Sequence[float]], *,
                              reference: Mapping[str, float] | None = None) -> Figure:
    """Distribution of the per-scene success rate over held-out scenes, one column per proposal.

    Args:
        per_scene: proposal name → per-scene success rates in [0, 1] (``metrics.json``'s
            ``heldout/<proposal>/per_scene_success``), in the order to draw.
        reference: optional proposal name → the paper's GSR in percent, marked as a red bar.

    Returns:
        The figure: violins (where a distribution has spread) with every scene as a dot and the
        mean (the GSR when every scene has as many grasps) as a black bar.
    """
    if not per_scene:
        raise ValueError("per_scene must name at least one proposal")
    values = {}
    for name, v in per_scene.items():
        a = as_numpy(v, f"per_scene['{name}']").ravel()
        if a.size == 0 or not np.isfinite(a).all() or (a < 0).any() or (a > 1).any():
            raise ValueError(f"per_scene['{name}'] must be a non-empty list of rates in [0, 1]")
        values[str(name)] = 100 * a
    fig = Figure(figsize=(1.6 + 1.5 * len(values), 4.2), layout="constrained")
    ax = fig.add_subplot()
    pos = np.arange(len(values))
    spread = [k for k, a in enumerate(values.values()) if np.ptp(a) > 0 and a.size > 1]
    if spread:
        parts = ax.violinplot([list(values.values())[k] for k in spread], positions=pos[spread],
                              showextrema=False, widths=0.8)
        for body in parts["bodies"]:
            body.set_alpha(0.35)
    jitter = np.random.default_rng(0)  # deterministic horizontal jitter of the dots
    for k, a in enumerate(values.values()):
        ax.scatter(k + jitter.uniform(-0.12, 0.12, a.size), a, s=10, color="0.25", zorder=3)
        ax.hlines(a.mean(), k - 0.3, k + 0.3, color="black", linewidth=2, zorder=4,
                  label="mean (this run)" if k == 0 else None)
        if reference and k < len(values) and list(values)[k] in reference:
            ax.hlines(reference[list(values)[k]], k - 0.3, k + 0.3, color="tab:red",
                      linewidth=2, linestyle=":", zorder=4,
                      label="paper's GSR" if k == 0 else None)
    ax.set_xticks(pos, list(values))
    ax.set(ylabel="per-scene success rate p(S=1 | P) [%]", xlabel="proposal")
    top = max(max(a.max() for a in values.values()), max((reference or {0: 1}).values()))
    ax.set_ylim(-0.02 * max(top, 1), 1.1 * max(top, 1))
    n_scenes = {a.size for a in values.values()}
    ax.set_title(f"held-out scenes ({'/'.join(map(str, sorted(n_scenes)))} per proposal)",
                 fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    return fig


# ------------------------------------------------------------------------ one scene (Fig. 7)
def approach_lonlat(q) -> tuple[np.ndarray, np.ndarray]:
    """Approach axis (hand z, third column of ``R(q)``) as Mollweide longitude and latitude.

    Args:
        q: ``(*, 4)`` unit quaternions, scalar-last.

    Returns:
        ``(lon, lat)`` in radians, ``(*)`` each: ``lon = atan2(a_y, a_x) ∈ (-π, π]``,
        ``lat = arcsin(a_z) ∈ [-π/2, π/2]``; identical for ``q`` and ``-q``; top-down grasps
        have ``lat = -π/2``.
    """
    qa = as_numpy(q, "q")
    if qa.ndim < 1 or qa.shape[-1] != 4:
        raise ValueError(f"q must have shape (*, 4), got {qa.shape}")
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    a = quat_to_matrix(qa)[..., :, 2]
    return np.arctan2(a[..., 1], a[..., 0]), np.arcsin(np.clip(a[..., 2], -1.0, 1.0))


def _check_grasps(g, name: str) -> np.ndarray:
    a = as_numpy(g, name)
    if a.ndim != 2 or a.shape[1] != 7 or len(a) == 0:
        raise ValueError(f"{name} must have shape (N, 7) with N >= 1, got {a.shape}")
    return a


def plot_scene_posterior(points, samples, map_grasp=None, *, max_grippers: int = 10,
                         title: str | None = None, workspace_size: float = 0.3) -> Figure:
    """One scene's posterior: point cloud, samples and MAP; x marginals; approach directions.

    Args:
        points: ``(P, 3)`` point cloud in F_S.
        samples: ``(N, 7)`` posterior samples as grasps ``(x, q)``.
        map_grasp: ``(7,)`` MAP grasp drawn as a thick gripper (optional).
        max_grippers: the first samples drawn as thin grippers (the rest as dots).
        title: figure title.
        workspace_size: side of the workspace cube (axis limits).

    Returns:
        The figure: 3-D scene, Mollweide map of the approach axis, three position histograms.
    """
    from sbi_grasp.demo import draw_grasps

    pts = as_numpy(points, "points")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    s = _check_grasps(samples, "samples")
    mp = None if map_grasp is None else _check_grasps(np.reshape(as_numpy(map_grasp, "map_grasp"),
                                                                 (1, -1)), "map_grasp")
    fig = Figure(figsize=(13, 8.5), layout="constrained")
    grid = fig.add_gridspec(2, 3, height_ratios=[1.6, 1])
    ax3 = fig.add_subplot(grid[0, :2], projection="3d")
    ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c=pts[:, 2], cmap="viridis", alpha=0.5)
    ax3.scatter(s[:, 0], s[:, 1], s[:, 2], s=6, color="tab:orange", label="posterior samples")
    k = min(max_grippers, len(s))
    if k:
        draw_grasps(ax3, s[:k], ["tab:orange"] * k, linewidth=0.8)
    if mp is not None:
        draw_grasps(ax3, mp, ["tab:red"], linewidth=3.0)
        ax3.plot([], [], color="tab:red", linewidth=3, label="MAP grasp")
    ax3.set(xlim=(0, workspace_size), ylim=(0, workspace_size), zlim=(0, workspace_size),
            xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax3.legend(loc="upper left", fontsize=8)
    ax3.set_title("point cloud, posterior samples, MAP", fontsize=10)

    axm = fig.add_subplot(grid[0, 2], projection="mollweide")
    lon, lat = approach_lonlat(s[:, 3:])
    axm.scatter(lon, lat, s=6, color="tab:orange", alpha=0.7)
    if mp is not None:
        mlon, mlat = approach_lonlat(mp[:, 3:])
        axm.scatter(mlon, mlat, s=80, marker="X", color="tab:red", zorder=4, label="MAP")
    axm.scatter([0.0], [-np.pi / 2], s=160, marker="*", color="black", zorder=5,
                label="top-down")
    axm.grid(True, alpha=0.4)
    axm.tick_params(labelsize=6)
    axm.legend(loc="lower right", fontsize=7, bbox_to_anchor=(1.05, -0.25))
    axm.set_title("approach axis (hand z)", fontsize=10)

    for d, label in enumerate(("x", "y", "z")):
        ax = fig.add_subplot(grid[1, d])
        ax.hist(s[:, d], bins=min(30, max(5, len(s) // 4)), range=(0, workspace_size),
                color="tab:orange", alpha=0.8)
        if mp is not None:
            ax.axvline(mp[0, d], color="tab:red", linewidth=2, label="MAP")
            ax.legend(fontsize=8)
        ax.set(xlabel=f"{label} [m]", ylabel="samples")
    if title:
        fig.suptitle(title)
    return fig


# ------------------------------------------------------------------------------- MCMC chains
def scalar_components(tree, var_names: Sequence[str] | None = None
                      ) -> list[tuple[str, np.ndarray]]:
    """The scalar components of posterior variables as ``(label, (chains, draws))`` pairs.

    Args:
        tree: an ArviZ ``DataTree`` (:func:`~diagnostics.mcmc.to_datatree`).
        var_names: variables to take; ``None``: ``x`` and ``q_orientation`` when present
            (else every variable).

    Returns:
        ``[("x[0]", array), ..., ("q_orientation[approach_angle]", array), ...]``.
    """
    post = tree["posterior"]
    available = [str(v) for v in post.data_vars]
    if var_names is None:
        var_names = [v for v in ("x", "q_orientation") if v in available] or available
    missing = [v for v in var_names if v not in available]
    if missing:
        raise ValueError(f"variables {missing} are not in the posterior (available: "
                         f"{available})")
    out = []
    for name in var_names:
        da = post[name].transpose("chain", "draw", ...)
        extra = da.dims[2:]
        values = np.asarray(da.values, dtype=np.float64)
        if not extra:
            out.append((name, values))
            continue
        coords = [list(da[d].values) for d in extra]
        for idx in np.ndindex(*values.shape[2:]):
            label = ",".join(str(coords[j][i]) for j, i in enumerate(idx))
            out.append((f"{name}[{label}]", values[(slice(None), slice(None), *idx)]))
    return out


def _component_tree(tree, var_names, max_components):
    import arviz_base

    comps = scalar_components(tree, var_names)[:max_components]
    return arviz_base.from_dict({"posterior": dict(comps)}), comps[0][1].shape


def _arviz_figure(plot, *args, **kwargs) -> Figure:
    """Draw with an ``arviz_plots`` function (matplotlib backend) and hand back its figure.

    ArviZ makes its figure through ``pyplot``; the figure is removed from pyplot's registry
    at once, so nothing accumulates there (saving it still works).
    """
    import matplotlib.pyplot as plt

    pc = plot(*args, backend="matplotlib", **kwargs)
    fig = pc.viz["figure"].item()
    plt.close(fig)
    return fig


def plot_traces(tree, var_names: Sequence[str] | None = None, *,
                max_components: int = 8) -> Figure:
    """Trace plots (ArviZ): value against draw, one line per chain.

    Args:
        tree: ArviZ ``DataTree`` with a ``posterior`` group.
        var_names: as in :func:`scalar_components`.
        max_components: at most this many scalar components (in order).
    """
    import arviz_plots

    sub, (chains, draws) = _component_tree(tree, var_names, max_components)
    fig = _arviz_figure(arviz_plots.plot_trace, sub)
    fig.suptitle(f"trace plots: {chains} chains × {draws} draws", fontsize=10)
    return fig


def plot_ranks(tree, var_names: Sequence[str] | None = None, *,
               max_components: int = 8) -> Figure:
    """Rank plots (ArviZ): each chain's ranks among all chains' draws, as a fractional ECDF.

    Under mixing every chain's ECDF of ranks stays inside the simultaneous envelope.

    Args:
        tree: ArviZ ``DataTree`` with a ``posterior`` group.
        var_names: as in :func:`scalar_components`.
        max_components: at most this many scalar components (in order).
    """
    import arviz_plots

    sub, _ = _component_tree(tree, var_names, max_components)
    fig = _arviz_figure(arviz_plots.plot_rank, sub)
    fig.suptitle("rank plots (chains that agree stay inside the envelope)", fontsize=10)
    return fig
