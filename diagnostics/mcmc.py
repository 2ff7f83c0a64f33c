r"""MCMC health with ArviZ (``arviz_base`` / ``arviz_stats`` 0.8, xarray ``DataTree``).

Chains from the geodesic HMC sampler on :math:`\mathbb R^3 \times \mathbb S^3` are checked with
the usual convergence diagnostics (Vehtari et al. 2021):

* rank-normalised split :math:`\hat R`: with the draws of all chains replaced by their normal
  scores, each chain split in two, :math:`W` the mean within-half variance and :math:`B / N` the
  variance of the half means, :math:`\hat R = \sqrt{((N-1)/N\, W + B/N) / W}`; the larger of the
  bulk and the folded (tail) versions is reported. Values above about 1.01 mean the chains have
  not mixed;
* bulk and tail effective sample sizes (ESS), from the chains' autocorrelations;
* the sampler's own statistics: mean acceptance probability, number of divergent transitions,
  step size and, when energies are recorded, the BFMI.

Orientation sites. :math:`q` and :math:`-q` are the same rotation, so the raw quaternion
components of two chains that visit the same rotations with opposite signs look unmixed. For
every site named in ``orientation_sites`` :func:`to_datatree` therefore adds the variable
``<site>_orientation`` holding :func:`diagnostics.sbc.orientation_statistics` (functions of the
rotation matrix, exactly sign-invariant) along the dimension ``<site>_statistic``;
:func:`mcmc_summary` reports those and leaves the raw site out by default.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import arviz_base
import arviz_stats
import numpy as np
import pandas as pd
from xarray import DataTree

from diagnostics.arrays import as_numpy
from diagnostics.sbc import ORIENTATION_STATISTICS, orientation_statistics

__all__ = [
    "SAMPLE_STATS_NAMES",
    "to_datatree",
    "mcmc_summary",
    "sampler_summary",
]

#: Accepted sample-statistic names → ArviZ's conventional names.
SAMPLE_STATS_NAMES: dict[str, str] = {
    "accept_prob": "acceptance_rate",
    "acceptance_rate": "acceptance_rate",
    "diverging": "diverging",
    "divergent": "diverging",
    "step_size": "step_size",
    "energy": "energy",
    "num_steps": "n_steps",
    "n_steps": "n_steps",
    "tree_depth": "tree_depth",
    "lp": "lp",
    "potential_energy": "lp",  # stored negated: lp = -potential energy
    "energy_error": "energy_error",
}

_ORIENTATION_ATTR = "orientation_sites"




def _check_draws(arrays: Mapping[str, np.ndarray], group: str,
                 shape: tuple[int, int] | None) -> tuple[int, int]:
    for name, a in arrays.items():
        if a.ndim < 2:
            raise ValueError(
                f"{group} '{name}' must have shape (chains, draws, *shape), got {a.shape}")
        if shape is None:
            shape = a.shape[:2]
        if a.shape[:2] != shape:
            raise ValueError(
                f"{group} '{name}' has (chains, draws) = {a.shape[:2]}, expected {shape} like "
                "the other variables")
        if np.issubdtype(a.dtype, np.floating) and np.isnan(a).any():
            raise ValueError(f"{group} '{name}' contains NaN")
    if shape is None or min(shape) < 1:
        raise ValueError(f"{group} needs at least one chain and one draw")
    return shape


def to_datatree(posterior: Mapping[str, object],
                sample_stats: Mapping[str, object] | None = None, *,
                orientation_sites: Sequence[str] = ("q",)) -> DataTree:
    """Convert MCMC draws to an ArviZ ``DataTree`` with sign-invariant orientation variables.

    Args:
        posterior: site name → ``(chains, draws, *shape)`` draws (NumPy arrays or tensors), e.g.
            ``pyro.infer.MCMC.get_samples(group_by_chain=True)``.
        sample_stats: optional name → ``(chains, draws)`` sampler statistics. Accepted names are
            the keys of ``SAMPLE_STATS_NAMES`` (``accept_prob``, ``diverging``, ``step_size``,
            ``energy``, ...); they are stored under ArviZ's names (``acceptance_rate``,
            ``diverging`` as booleans, ...).
        orientation_sites: posterior sites holding unit quaternions ``(chains, draws, 4)``; each
            gets ``<site>_orientation`` ``(chains, draws, 8)`` with dimension ``<site>_statistic``
            whose coordinates are ``ORIENTATION_STATISTICS``. Every named site must be present
            (pass ``()`` for models without one).

    Returns:
        A ``DataTree`` with groups ``posterior`` (and ``sample_stats``), dimensions ``chain`` and
        ``draw`` first; ``posterior.attrs["orientation_sites"]`` lists the sphere sites.

    Raises:
        ValueError: inconsistent ``(chains, draws)``, NaN draws, unknown statistic names, a
            missing or malformed orientation site, non-boolean ``diverging`` values.
        TypeError: non-numeric values or a ``str`` passed as ``orientation_sites``.
    """
    if not isinstance(posterior, Mapping) or not posterior:
        raise ValueError("posterior must be a non-empty dict of site name -> draws")
    if isinstance(orientation_sites, str):
        raise TypeError("orientation_sites must be a sequence of site names, e.g. ('q',)")
    post = {str(k): as_numpy(v, f"posterior '{k}'", dtype=None) for k, v in posterior.items()}
    shape = _check_draws(post, "posterior", None)

    dims: dict[str, list[str]] = {}
    coords: dict[str, list[str]] = {}
    for site in orientation_sites:
        if site not in post:
            raise ValueError(
                f"orientation site '{site}' is not in the posterior (sites: {sorted(post)}); "
                "pass orientation_sites=() when the model has none")
        q = post[site]
        if q.shape[2:] != (4,):
            raise ValueError(
                f"orientation site '{site}' must have shape (chains, draws, 4), got {q.shape}")
        name = f"{site}_orientation"
        if name in post:
            raise ValueError(f"posterior already has a variable named '{name}'")
        post[name] = orientation_statistics(q.astype(np.float64))
        dims[name] = [f"{site}_statistic"]
        coords[f"{site}_statistic"] = list(ORIENTATION_STATISTICS)

    data = {"posterior": post}
    if sample_stats:
        stats: dict[str, np.ndarray] = {}
        for key, value in sample_stats.items():
            if key not in SAMPLE_STATS_NAMES:
                raise ValueError(
                    f"unknown sample statistic '{key}'; accepted: {sorted(SAMPLE_STATS_NAMES)}")
            target = SAMPLE_STATS_NAMES[key]
            if target in stats:
                raise ValueError(f"sample statistic '{target}' given twice (as '{key}')")
            a = as_numpy(value, f"sample_stats '{key}'", dtype=None)
            if a.shape != shape:
                raise ValueError(
                    f"sample_stats '{key}' must have shape (chains, draws) = {shape}, got "
                    f"{a.shape}")
            if target == "diverging":
                if not np.isin(a, (0, 1)).all():
                    raise ValueError("sample_stats 'diverging' must hold booleans (or 0/1)")
                a = a.astype(bool)
            elif key == "potential_energy":
                a = -a
            stats[target] = a
        _check_draws(stats, "sample_stats", shape)
        data["sample_stats"] = stats

    tree = arviz_base.from_dict(data, dims=dims, coords=coords)
    tree["posterior"].attrs[_ORIENTATION_ATTR] = list(orientation_sites)
    return tree


def _default_var_names(tree: DataTree) -> list[str]:
    post = tree["posterior"]
    raw = set(post.attrs.get(_ORIENTATION_ATTR, []))
    return [str(v) for v in post.data_vars if v not in raw]


def mcmc_summary(tree: DataTree, var_names: Sequence[str] | None = None) -> pd.DataFrame:
    """Per-variable convergence table, with the sampler's totals in ``table.attrs``.

    Args:
        tree: from :func:`to_datatree` (any ``DataTree`` with a ``posterior`` group works).
        var_names: posterior variables to report; ``None`` gives every variable except the raw
            orientation sites (their ``<site>_orientation`` statistics are reported instead).

    Returns:
        ``pandas.DataFrame`` with one row per scalar component (``x[0]``,
        ``q_orientation[approach_angle]``, ...) and the columns of ``arviz_stats.summary``
        (``mean``, ``sd``, the credible interval, ``ess_bulk``, ``ess_tail``, ``r_hat``,
        ``mcse_mean``, ``mcse_sd``), unrounded. ``attrs`` holds ``num_chains``, ``num_draws``,
        ``max_r_hat``, ``min_ess_bulk`` and, when recorded, ``mean_acceptance`` and
        ``num_divergent``. R-hat is NaN where it cannot be computed (a single chain, or a
        component whose draws are all equal, as from a sampler that never moved; ArviZ then
        still reports the ESS as the number of draws); the NaN propagates to ``max_r_hat`` so
        a check ``max_r_hat < 1.01`` fails.

    Raises:
        ValueError: no ``posterior`` group, unknown variable names.
        TypeError: ``tree`` is not a ``DataTree``.
    """
    if not isinstance(tree, DataTree):
        raise TypeError(f"tree must be an xarray DataTree (see to_datatree), got {type(tree)}")
    if "posterior" not in tree.children:
        raise ValueError("tree has no 'posterior' group")
    if isinstance(var_names, str):
        var_names = [var_names]
    names = _default_var_names(tree) if var_names is None else list(var_names)
    missing = [v for v in names if v not in tree["posterior"].data_vars]
    if missing:
        raise ValueError(
            f"variables {missing} are not in the posterior "
            f"(available: {sorted(map(str, tree['posterior'].data_vars))})")
    if not names:
        raise ValueError("no posterior variables to summarise")
    # A component that never moved (constant draws) has no variance: ArviZ's ratios become NaN
    # with a floating-point warning. The NaN is the diagnosis here, so the warning is muted.
    with np.errstate(invalid="ignore", divide="ignore"):
        table = arviz_stats.summary(tree, var_names=names, kind="all", round_to="none")
    post = tree["posterior"]
    table.attrs.update({
        "num_chains": int(post.sizes["chain"]),
        "num_draws": int(post.sizes["draw"]),
        "max_r_hat": float(table["r_hat"].max(skipna=False)),
        "min_ess_bulk": float(table["ess_bulk"].min(skipna=False)),
    })
    if "sample_stats" in tree.children:
        ss = tree["sample_stats"]
        if "acceptance_rate" in ss.data_vars:
            table.attrs["mean_acceptance"] = float(ss["acceptance_rate"].mean())
        if "diverging" in ss.data_vars:
            table.attrs["num_divergent"] = int(ss["diverging"].sum())
    return table


def sampler_summary(tree: DataTree) -> pd.DataFrame:
    """Per-chain sampler statistics from the ``sample_stats`` group.

    Args:
        tree: from :func:`to_datatree` with ``sample_stats``.

    Returns:
        ``pandas.DataFrame`` indexed by chain with the columns available among
        ``mean_acceptance``, ``num_divergent``, ``mean_step_size``, ``mean_n_steps`` and
        ``bfmi`` (from ``energy``; below about 0.3 signals poor momentum resampling).

    Raises:
        ValueError: no ``sample_stats`` group.
    """
    if not isinstance(tree, DataTree):
        raise TypeError(f"tree must be an xarray DataTree (see to_datatree), got {type(tree)}")
    if "sample_stats" not in tree.children:
        raise ValueError("tree has no 'sample_stats' group; pass sample_stats to to_datatree")
    ss = tree["sample_stats"].to_dataset()
    columns: dict[str, np.ndarray] = {}
    for source, column in (("acceptance_rate", "mean_acceptance"), ("step_size", "mean_step_size"),
                           ("n_steps", "mean_n_steps")):
        if source in ss:
            columns[column] = ss[source].mean("draw").values.astype(float)
    if "diverging" in ss:
        columns["num_divergent"] = ss["diverging"].sum("draw").values.astype(int)
    if "energy" in ss:
        columns["bfmi"] = np.asarray(arviz_stats.bfmi(ss["energy"].values), dtype=float)
    return pd.DataFrame(columns, index=pd.Index(ss["chain"].values, name="chain"))
