r"""A Pyro model evaluated for many parameter values at once (one per chain or candidate).

The model runs under an outer ``pyro.plate`` of size ``n`` at the dim left of the model's own
plates, so each site carries a leading batch dimension; the per-item log joint sums the trace's
log-probabilities over all other dimensions, and one autograd call gives every item's gradient
(the model must not mix items, e.g. no batch statistics). :class:`~inference.hmc.GeodesicHMC`
runs its chains this way, :func:`~inference.map.map_estimate` its candidates.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import pyro
import pyro.poutine as poutine
import torch
from pyro.distributions import constraints
from pyro.distributions.torch_distribution import TorchDistributionMixin
from pyro.distributions.transforms import biject_to
from pyro.distributions.util import scale_and_mask
from pyro.poutine.subsample_messenger import _Subsample
from torch import Tensor

__all__ = ["VectorisedModel", "SiteSpec", "per_item"]

_PLATE = "_vectorised_model_batch"

# Bases of supports whose biject_to is an elementwise bijection onto R (moved in unconstrained
# space); everything else except real and sphere is refused.
_ELEMENTWISE = (
    type(constraints.interval(0.0, 1.0)),
    type(constraints.half_open_interval(0.0, 1.0)),
    type(constraints.greater_than(0.0)),
    type(constraints.greater_than_eq(0.0)),
    type(constraints.less_than(0.0)),
)


@dataclass(frozen=True)
class SiteSpec:
    """A latent site of a vectorised model.

    Attributes:
        name: site name.
        kind: ``"euclidean"`` (real support), ``"sphere"`` (``constraints.sphere``, the sphere
            along the last dimension) or ``"constrained"`` (moved through ``transform``).
        shape: per-item value shape (without the leading batch dimension).
        support: the site's support.
        transform: ``biject_to(support)`` (unconstrained → constrained) for constrained sites.
    """

    name: str
    kind: str
    shape: torch.Size
    support: constraints.Constraint
    transform: torch.distributions.Transform | None = None


def _base_support(support: constraints.Constraint) -> constraints.Constraint:
    while isinstance(support, constraints.independent):
        support = support.base_constraint
    return support


def _classify(name: str, site: dict) -> tuple[str, torch.distributions.Transform | None]:
    fn = site["fn"]
    support = fn.support
    base = _base_support(support)
    if support.is_discrete or site["infer"].get("enumerate") or getattr(
            fn, "has_enumerate_support", False):
        raise ValueError(f"site '{name}' is discrete (support {support}); geodesic HMC moves "
                         f"only continuous sites (real, sphere, interval, half-line)")
    if base is constraints.real:
        return "euclidean", None
    if base is constraints.sphere:
        return "sphere", None
    if isinstance(base, _ELEMENTWISE):
        return "constrained", biject_to(support)
    raise ValueError(f"site '{name}' has support {support}, which geodesic HMC cannot move on; "
                     f"supported: real, sphere, interval and half-line supports")


def per_item(log_prob: Tensor | float, n: int, ndims: int) -> Tensor:
    """Reduce a log-probability of batch shape ``(n, ...)`` (or broadcastable) to ``(n,)``."""
    lp = torch.as_tensor(log_prob)
    if lp.dim() < ndims:
        lp = lp.reshape((1,) * (ndims - lp.dim()) + lp.shape)
    if lp.dim() == 0:
        return lp.expand(n)
    if lp.shape[0] != n:
        lp = lp.expand((n,) + lp.shape[1:])
    return lp.reshape(n, -1).sum(-1)


class VectorisedModel:
    """A Pyro model evaluated for a batch of ``n`` parameter values at once.

    The model runs under an outer ``pyro.plate`` of size ``n`` at dim ``-(max_plate_nesting+1)``,
    so every site's value has a leading batch dimension.

    Args:
        model: a Pyro model (callable).
        args: positional model arguments.
        kwargs: keyword model arguments.
        max_plate_nesting: number of the model's own plate dims; guessed from one trace if None.
    """

    def __init__(self, model: Callable, args: tuple = (), kwargs: Mapping | None = None,
                 max_plate_nesting: int | None = None):
        if not callable(model):
            raise TypeError(f"model must be callable, got {type(model).__name__}")
        self.model = model
        self.args = tuple(args)
        self.kwargs = dict(kwargs or {})
        if max_plate_nesting is None:
            with poutine.block(), torch.random.fork_rng(devices=[]):
                tr = poutine.trace(model).get_trace(*self.args, **self.kwargs)
            dims = [f.dim for s in tr.nodes.values() if s["type"] == "sample"
                    for f in s["cond_indep_stack"] if f.vectorized]
            max_plate_nesting = -min(dims) if dims else 0
        if max_plate_nesting < 0:
            raise ValueError(f"max_plate_nesting must be >= 0, got {max_plate_nesting}")
        self.max_plate_nesting = int(max_plate_nesting)
        self.batch_ndims = self.max_plate_nesting + 1
        self._sites: dict[str, SiteSpec] | None = None

    def _batched(self, n: int) -> Callable:
        def batched(*args, **kwargs):
            with pyro.plate(_PLATE, n, dim=-self.batch_ndims):
                return self.model(*args, **kwargs)
        return batched

    def trace(self, n: int, values: Mapping[str, Tensor] | None = None) -> poutine.Trace:
        """Trace of the model for ``n`` items, conditioned on constrained ``values: (n, *)``."""
        fn = self._batched(n)
        if values is not None:
            fn = poutine.condition(fn, data=dict(values))
        with poutine.block():
            return poutine.trace(fn).get_trace(*self.args, **self.kwargs)

    @property
    def sites(self) -> dict[str, SiteSpec]:
        """Latent sites (name → :class:`SiteSpec`), in model order."""
        if self._sites is None:
            self._sites = self._discover()
        return self._sites

    def _discover(self) -> dict[str, SiteSpec]:
        n = 2
        with torch.random.fork_rng(devices=[]):
            tr = self.trace(n)
        specs: dict[str, SiteSpec] = {}
        for name, site in tr.nodes.items():
            if site["type"] != "sample":
                continue
            fn = site["fn"]
            if isinstance(fn, _Subsample):
                if fn.subsample_size is not None and fn.subsample_size < fn.size:
                    raise ValueError(f"plate '{name}' subsamples; a vectorised model needs "
                                     f"full plates")
                continue
            if site["is_observed"]:
                continue
            kind, transform = _classify(name, site)
            batch_shape = fn.batch_shape if isinstance(fn, TorchDistributionMixin) else None
            value = site["value"]
            event_dim = len(fn.event_shape)
            if (batch_shape is None or len(batch_shape) != self.batch_ndims
                    or batch_shape[0] != n or value.dim() != self.batch_ndims + event_dim):
                raise ValueError(
                    f"site '{name}' has batch shape {tuple(fn.batch_shape)} with "
                    f"max_plate_nesting={self.max_plate_nesting}: every batch dim of a site must "
                    f"be declared by a pyro.plate (or moved to the event with .to_event())")
            if kind == "sphere" and value.shape[-1] < 2:
                raise ValueError(f"sphere site '{name}' needs at least 2 coordinates")
            specs[name] = SiteSpec(name, kind, value.shape[1:], fn.support, transform)
        if not specs:
            raise ValueError("the model has no latent sample sites")
        return specs

    def sample_prior(self, n: int) -> dict[str, Tensor]:
        """``n`` draws of every latent site from the model's own sample statements.

        Draws come from torch's global generator; callers fork and seed it.

        Returns:
            name → ``(n, *shape)`` constrained values.
        """
        tr = self.trace(n)
        out = {}
        for name in self.sites:
            if name not in tr.nodes:
                raise ValueError(f"site '{name}' did not appear in a later run of the model; "
                                 f"the model's structure must be static")
            out[name] = tr.nodes[name]["value"].detach()
        return out

    def log_joint(self, values: Mapping[str, Tensor]) -> Tensor:
        """Log joint density per item: all sample sites (latent, observed, factors).

        Args:
            values: name → ``(n, *shape)`` constrained values of every latent site.

        Returns:
            ``(n,)`` log densities (w.r.t. Lebesgue measure and the spheres' surface measure).
        """
        missing = set(self.sites) - set(values)
        if missing:
            raise ValueError(f"values for latent sites {sorted(missing)} are missing")
        n = next(iter(values.values())).shape[0]
        with pyro.validation_enabled(False):
            tr = self.trace(n, values)
            total = None
            for name, site in tr.nodes.items():
                if site["type"] != "sample" or isinstance(site["fn"], _Subsample):
                    continue
                if not site["is_observed"] and name not in self.sites:
                    raise ValueError(f"site '{name}' appeared that the model did not have at "
                                     f"setup; the model's structure must be static")
                lp = scale_and_mask(site["fn"].log_prob(site["value"]), site["scale"],
                                    site["mask"])
                lp = per_item(lp, n, self.batch_ndims)
                total = lp if total is None else total + lp
        return total


