r"""Warm-up of :class:`~inference.hmc.GeodesicHMC`: the schedule and the per-chain adaptation.

Step size: dual averaging towards ``target_accept`` (Hoffman & Gelman 2014,
:math:`\gamma=0.05, t_0=10, \kappa=0.75`), Pyro's :class:`~pyro.ops.dual_averaging.DualAveraging`
run on ``(C,)`` tensors, so each chain averages its own acceptance statistics.

Mass matrix: Stan's windowed diagonal adaptation of the Euclidean coordinates, the windows from
Pyro's schedule builder (fast buffer 75, slow windows from 25 doubling, terminal buffer 50);
the variances accumulate in Pyro's :class:`~pyro.ops.welford.WelfordCovariance`, elementwise
on ``(C, *shape)`` tensors.

Where ours differs from Pyro's :class:`~pyro.infer.mcmc.adaptation.WarmupAdapter`, and why:

* per chain: Pyro adapts one step size and one mass matrix for one chain; here every chain has
  its own, held as tensors with a leading chain dimension, so that the chains stay independent;
* the shrinkage: at the end of a slow window the inverse mass becomes the chain's window
  variance shrunk towards the variance pooled over chains,
  :math:`\tfrac{n}{n+5}\hat\sigma^2_c + \tfrac{5}{n+5}\hat\sigma^2_{\text{pool}}`, where
  Pyro shrinks towards the constant 1e-3 (with tens of draws a chain's own variance is noisy,
  the pooled one is not);
* short warm-ups: no mass adaptation below 50 steps (a variance of fewer than ~25 draws does
  more harm than the unit mass), and below 150 steps a fast buffer of 15 % and a terminal buffer
  of 10 % *but at least 20 steps* (Pyro: 10 %), so that the step size searched anew after the
  last window has time to settle;
* after each slow window the step size is searched again by doubling or halving (the kernel's
  ``find_step_size``) before dual averaging restarts, as Stan does.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch
from pyro.infer.mcmc.adaptation import WarmupAdapter
from pyro.ops.dual_averaging import DualAveraging
from pyro.ops.welford import WelfordCovariance
from torch import Tensor

__all__ = ["mass_windows", "ChainAdaptation"]

#: Below this many warm-up steps the mass matrix is not adapted.
MIN_MASS_WARMUP = 50
#: Largest step size dual averaging may propose.
MAX_STEP_SIZE = 1e2


def mass_windows(warmup: int) -> list[tuple[int, int]]:
    """Slow adaptation windows ``[start, end)`` of the windowed mass-matrix warm-up."""
    if warmup < MIN_MASS_WARMUP:
        return []
    if warmup >= 150:
        builder = WarmupAdapter()
        builder._warmup_steps = warmup
        schedule = builder._build_adaptation_schedule()
        return [(w.start, w.end + 1) for w in schedule[1:-1]]
    init, term = int(0.15 * warmup), max(int(0.1 * warmup), 20)
    windows, start, size, end_slow = [], init, warmup - init - term, warmup - term
    while start < end_slow:
        end = start + size if 3 * size <= end_slow - start else end_slow
        windows.append((start, end))
        start, size = end, 2 * size
    return windows


class ChainAdaptation:
    """Step size and diagonal inverse mass of ``C`` chains during warm-up.

    Args:
        warmup_steps: length of the warm-up.
        step: ``(C,)`` initial step sizes (after the initial search).
        inverse_mass: name → ``(C, *shape)`` initial inverse masses of the Euclidean sites.
        target_accept: dual averaging's target acceptance probability.
        adapt_step_size: adapt the step sizes.
        adapt_mass: adapt the inverse masses (needs at least one Euclidean site).
        find_step_size: ``(z, u, g, step) → step``, the search run after each slow window.

    After each :meth:`update`, :attr:`step` and :attr:`inverse_mass` hold the values to use.
    """

    def __init__(self, warmup_steps: int, step: Tensor, inverse_mass: Mapping[str, Tensor], *,
                 target_accept: float, adapt_step_size: bool, adapt_mass: bool,
                 find_step_size: Callable) -> None:
        self.warmup_steps = warmup_steps
        self.step = step
        self.inverse_mass = dict(inverse_mass)
        self.target_accept = target_accept
        self.adapt_step_size = adapt_step_size
        self.find_step_size = find_step_size
        self.windows = mass_windows(warmup_steps) if adapt_mass and self.inverse_mass else []
        self._welford = {k: WelfordCovariance(diagonal=True) for k in self.inverse_mass}
        self._restart_step_size()

    def _restart_step_size(self) -> None:
        self._dual = DualAveraging(prox_center=torch.log(10 * self.step))

    def update(self, t: int, z: Mapping[str, Tensor], u: Tensor, g: Mapping[str, Tensor],
               accept_prob: Tensor) -> None:
        """Adapt after warm-up transition ``t`` (0-based) that ended at ``(z, u, g)``."""
        if self.adapt_step_size:
            self._dual.step(self.target_accept - accept_prob)
            log_step, _ = self._dual.get_state()
            self.step = log_step.clamp(max=math.log(MAX_STEP_SIZE)).exp()
        window = next((w for w in self.windows if w[0] <= t < w[1]), None)
        if window is not None:
            for k, acc in self._welford.items():
                acc.update(z[k])
            if t == window[1] - 1:
                self._end_window(z, u, g)
        if t == self.warmup_steps - 1 and self.adapt_step_size:
            self.step = self._dual.get_state()[1].exp()

    def _end_window(self, z, u, g) -> None:
        for k, acc in self._welford.items():
            n = acc.n_samples
            var = acc.get_covariance(regularize=False) if n > 1 else torch.ones_like(z[k])
            pooled = var.mean(0, keepdim=True).expand_as(var)
            new = (n / (n + 5.0)) * var + (5.0 / (n + 5.0)) * pooled
            self.inverse_mass[k] = new.clamp(min=torch.finfo(new.dtype).tiny ** 0.5)
            acc.reset()
        if self.adapt_step_size:
            self.step = self.find_step_size(z, u, g, self.step, self.inverse_mass)
            self._restart_step_size()
