r"""Simulation-based calibration (SBC) and sign-invariant orientation statistics.

SBC (Talts et al. 2018). Draw :math:`\theta^*_i \sim p(\theta)`, :math:`x_i \sim p(x \mid
\theta^*_i)` and :math:`m` samples :math:`\theta_{ij} \sim \hat p(\theta \mid x_i)`. For any
scalar statistic :math:`f`, if :math:`\hat p` is the exact posterior then :math:`f(\theta^*_i)`
and the :math:`f(\theta_{ij})` are exchangeable, so the rank

.. math::

    r_i = \#\{j : f(\theta_{ij}) < f(\theta^*_i)\} \in \{0, \dots, m\}

is uniform on its :math:`m + 1` values. Ranks piled at both ends (U shape) reveal an
overconfident posterior, a hump in the middle an underdispersed truth (too wide a posterior), a
slope a bias. :func:`sbc_uniformity` tests uniformity per statistic with Pearson's
:math:`\chi^2` over bins of rank values.

Orientation statistics. A grasp orientation is a unit quaternion :math:`q \in \mathbb S^3`, and
:math:`q` and :math:`-q` are the same rotation, so a raw component such as :math:`q_w` is not a
function of the rotation: its ranks, R-hat and ESS depend on which sign a sampler happened to
return. :func:`orientation_statistics` reads only the rotation matrix :math:`R(q)` (quadratic in
:math:`q`, hence exactly sign-invariant; :func:`sbi_grasp.geometry.quat_to_matrix`). With the
hand's z axis the approach direction and its y axis the fingers' closing direction
(``sbi_grasp.geometry``), the statistics, in order of ``ORIENTATION_STATISTICS``, are

* ``approach_angle`` :math:`= \arccos(-R_{zz}) \in [0, \pi]`: angle between the approach axis
  (third column of :math:`R`) and top-down (:math:`-z` of the workspace frame);
* ``angle_to_top_down`` :math:`= 2 \arccos |\langle q, q_\downarrow\rangle| \in [0, \pi]`: the
  full rotation angle to ``TOP_DOWN`` (also reacts to the yaw about the approach axis);
* ``approach_x, approach_y, approach_z``: the third column of :math:`R`;
* ``fingers_x, fingers_y, fingers_z``: the second column of :math:`R`.

The two columns determine :math:`R` (the first is their cross product), so together the
statistics lose nothing about the rotation; the angles are the interpretable summaries
(``approach_angle`` is a monotone function of ``approach_z``, so their SBC ranks coincide up to
reversal).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import stats

from diagnostics.arrays import as_numpy
from sbi_grasp.geometry import TOP_DOWN, quat_angle, quat_to_matrix

__all__ = [
    "ORIENTATION_STATISTICS",
    "orientation_statistics",
    "sbc_ranks",
    "sbc_uniformity",
]

#: Names of the columns returned by :func:`orientation_statistics`, in order.
ORIENTATION_STATISTICS = (
    "approach_angle",
    "angle_to_top_down",
    "approach_x",
    "approach_y",
    "approach_z",
    "fingers_x",
    "fingers_y",
    "fingers_z",
)




def orientation_statistics(q, *, atol: float = 1e-3):
    """Sign-invariant scalar statistics of grasp orientations (module docstring for the list).

    Args:
        q: ``(*, 4)`` unit quaternions, scalar-last (NumPy array or tensor).
        atol: tolerance on ``|‖q‖ - 1|``.

    Returns:
        ``(*, 8)`` of the same kind (and, for tensors, dtype and device) as ``q``, columns named
        by ``ORIENTATION_STATISTICS``; identical for ``q`` and ``-q``.

    Raises:
        ValueError: last dimension not 4, non-finite values or non-unit quaternions.
    """
    if not isinstance(q, torch.Tensor):
        q = as_numpy(q, "q")
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(
            f"q must have shape (*, 4) (scalar-last quaternions), got {tuple(q.shape)}")
    a = as_numpy(q, "q")
    if not np.isfinite(a).all():
        raise ValueError("q contains NaN or infinite values")
    norm_err = np.abs(np.linalg.norm(a, axis=-1) - 1)
    if (norm_err > atol).any():
        raise ValueError(
            f"q must be unit quaternions; the worst norm is off by {norm_err.max():.3g} "
            f"(atol {atol}); normalise them")
    R = quat_to_matrix(q)
    approach, fingers = R[..., :, 2], R[..., :, 1]
    if isinstance(q, torch.Tensor):
        top = q.new_tensor(TOP_DOWN).expand(q.shape)
        angle = torch.acos((-approach[..., 2]).clamp(-1.0, 1.0))
        return torch.cat([angle[..., None], quat_angle(q, top)[..., None], approach, fingers], -1)
    top = np.broadcast_to(np.asarray(TOP_DOWN), q.shape)
    angle = np.arccos(np.clip(-approach[..., 2], -1.0, 1.0))
    return np.concatenate([angle[..., None], quat_angle(q, top)[..., None], approach, fingers], -1)


def sbc_ranks(truth, samples, *, rng: np.random.Generator | None = None) -> np.ndarray:
    """SBC rank of each truth among its posterior samples, per scalar statistic.

    Args:
        truth: ``(n, d)`` true values of ``d`` scalar statistics (e.g. position coordinates and
            :func:`orientation_statistics`).
        samples: ``(n, m, d)`` the same statistics at ``m`` posterior samples per observation.
        rng: breaks ties between a truth and samples uniformly at random. Continuous posteriors
            have no ties; with ``rng=None`` a tie raises instead of being resolved silently.

    Returns:
        ``(n, d)`` integer ranks in ``{0, ..., m}``: the number of samples below the truth
        (plus a uniform share of the tied ones when ``rng`` is given).

    Raises:
        ValueError: shapes that disagree, non-finite values, ties without ``rng``.
    """
    t = as_numpy(truth, "truth")
    s = as_numpy(samples, "samples")
    if t.ndim != 2:
        raise ValueError(f"truth must have shape (n, d), got {t.shape}")
    if s.ndim != 3 or s.shape[0] != t.shape[0] or s.shape[2] != t.shape[1] or s.shape[1] < 1:
        raise ValueError(
            f"samples must have shape (n, m, d) = ({t.shape[0]}, m, {t.shape[1]}) with m >= 1, "
            f"got {s.shape}")
    if not (np.isfinite(t).all() and np.isfinite(s).all()):
        raise ValueError("truth and samples must be finite")
    below = (s < t[:, None, :]).sum(1)
    tied = (s == t[:, None, :]).sum(1)
    if tied.any():
        if rng is None:
            raise ValueError(
                f"{int((tied > 0).sum())} truth values tie with posterior samples; pass rng to "
                "break ties at random")
        below = below + rng.integers(0, tied + 1)
    return below.astype(np.int64)


def _bin_edges(m: int, bins: int) -> np.ndarray:
    """Edges splitting rank values ``0..m`` into ``bins`` contiguous groups of near-equal size."""
    return np.floor(np.linspace(0, m + 1, bins + 1) + 1e-9).astype(np.int64)


def sbc_uniformity(ranks, m: int, *, bins: int | None = None) -> dict[str, np.ndarray | int]:
    """Pearson χ² test that SBC ranks are uniform on ``{0, ..., m}``, per statistic.

    Rank values are grouped into ``bins`` contiguous bins; a bin holding ``w`` of the ``m + 1``
    values expects ``n w / (m + 1)`` ranks. Under calibration each p-value is (asymptotically)
    uniform, so a threshold ``p > a`` falsely rejects a calibrated statistic with probability
    ``a``.

    Args:
        ranks: ``(n, d)`` integer ranks from :func:`sbc_ranks`.
        m: number of posterior samples behind each rank.
        bins: number of bins, ``2 <= bins <= m + 1``, with at least 5 expected ranks in every
            bin; ``None`` picks ``min(20, m + 1, n // 5)``.

    Returns:
        ``{"chi2": (d,), "p_value": (d,), "counts": (d, bins), "expected": (bins,),
        "bins": bins}``.

    Raises:
        ValueError: ranks outside ``{0..m}``, too few ranks for the bins, bad ``bins``.
        TypeError: ``m`` or ``bins`` not integers, non-integer ranks.
    """
    for name, v in (("m", m), ("bins", bins)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | np.integer)):
            raise TypeError(f"{name} must be an integer, got {type(v).__name__}")
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    r = np.asarray(ranks.detach().cpu().numpy() if isinstance(ranks, torch.Tensor) else ranks)
    if r.ndim != 2 or r.shape[0] < 1:
        raise ValueError(f"ranks must have shape (n, d), got {r.shape}")
    if not np.issubdtype(r.dtype, np.integer):
        raise TypeError(f"ranks must be integers (from sbc_ranks), got dtype {r.dtype}")
    if (r < 0).any() or (r > m).any():
        raise ValueError(f"ranks must lie in {{0, ..., {m}}} for m = {m} samples")
    n, d = r.shape
    if bins is None:
        bins = min(20, m + 1, n // 5)
        if bins < 2:
            raise ValueError(f"{n} ranks are too few for a χ² test (need at least 10)")
    if not 2 <= bins <= m + 1:
        raise ValueError(f"bins must be in [2, m + 1] = [2, {m + 1}], got {bins}")
    edges = _bin_edges(m, bins)
    expected = n * np.diff(edges) / (m + 1)
    if expected.min() < 5:
        raise ValueError(
            f"{n} ranks in {bins} bins leave {expected.min():.2f} < 5 expected per bin; "
            "use fewer bins or more observations")
    which = np.searchsorted(edges, r, side="right") - 1  # (n, d) bin index
    counts = np.stack([np.bincount(which[:, k], minlength=bins) for k in range(d)])
    chi2 = ((counts - expected) ** 2 / expected).sum(-1)
    return {
        "chi2": chi2,
        "p_value": stats.chi2.sf(chi2, bins - 1),
        "counts": counts,
        "expected": expected,
        "bins": int(bins),
    }
