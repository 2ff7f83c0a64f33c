"""The grasp posterior of one observation: the calls a grasp planner makes.

For a point cloud P, a model file (``models.packed_6dof`` or ``models.topdown_4dof``), the
occupancy network and the ratio ensembles of SNRE's rounds,

    log p̂_t(h | S=1, o=1, P) = log p_0(h | o=1, P) + Σ_{k<t} log r̂_k(S=1 | h, P) + const,

:class:`GraspPosterior` draws samples with :class:`~inference.hmc.GeodesicHMC`, computes the MAP
with :func:`~inference.map.map_estimate` (eqs. 12-16), evaluates the density, and draws exact
samples of the prior p_0 (rejection sampling of the occupancy prior, :mod:`models.priors`).
With no ratios it is the prior p_0 itself.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType

import numpy as np
import pyro
import torch
from pyro import poutine

from models.context import GraspContext, learned_likelihood
from sbi_grasp.geometry import quat_to_matrix, yaw_to_quat
from sbi_grasp.nets.ratio import BoundRatios, RatioEnsemble, RatioEstimator

__all__ = ["GraspPosterior", "load_model_module", "sites_to_grasps", "grasps_to_sites"]


def load_model_module(model: str | ModuleType) -> ModuleType:
    """A model file by module name (``"models.packed_6dof"``, or just ``"packed_6dof"``)."""
    if isinstance(model, ModuleType):
        return model
    name = model if "." in model else f"models.{model}"
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as err:
        raise ValueError(f"no model file {name!r}: {err}") from err
    if not hasattr(module, "model") or not hasattr(module, "DOF"):
        raise ValueError(f"{name} is not a grasp model file (needs `model` and `DOF`)")
    return module


def sites_to_grasps(x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Site values → simulator grasps ``(*, 7)``; ``q`` is a quaternion (4) or a yaw (2)."""
    if q.shape[-1] == 2:
        q = yaw_to_quat(q / q.norm(dim=-1, keepdim=True))
    return torch.cat([x, q], -1)


def grasps_to_sites(h: torch.Tensor | np.ndarray, dof: int) -> torch.Tensor:
    """Simulator grasps ``(*, 7)`` → the ratio input of a ``dof``-DoF model, ``(*, 7)``/``(*, 5)``.

    For 4-DoF the yaw u is read off the first column of the rotation (top-down grasps only).
    """
    h = torch.as_tensor(np.asarray(h), dtype=torch.float32)
    if dof == 6:
        return h
    R = quat_to_matrix(h[..., 3:])
    u = R[..., :2, 0]
    return torch.cat([h[..., :3], u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12)], -1)


class GraspPosterior:
    """p̂(h | S=1, o=1, P) for one observed point cloud.

    Args:
        points: the point cloud ``(2048, 3)`` in F_S.
        occupancy: a trained :class:`~sbi_grasp.nets.convonet.ConvOccupancyNet`.
        ratios: ratio ensembles of the rounds used (empty: the prior p_0); a single
            :class:`~sbi_grasp.nets.ratio.RatioEstimator` counts as an ensemble of one.
        model: the model file (module or name).
    """

    def __init__(self, points, occupancy, ratios: Sequence[torch.nn.Module] = (),
                 model: str | ModuleType = "packed_6dof") -> None:
        self.module = load_model_module(model)
        self.dof = self.module.DOF
        self.occupancy = occupancy.eval()
        self.ratios = [r.eval() for r in ratios]
        for p in self.occupancy.parameters():
            p.requires_grad_(False)
        for r in self.ratios:
            for p in r.parameters():
                p.requires_grad_(False)
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        if pts.ndim != 2 or pts.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {tuple(pts.shape)}")
        if len(pts) == 0:
            raise ValueError("the point cloud has no points: nothing to grasp")
        with torch.no_grad():
            self.planes = self.occupancy.encode(pts[None])
        self.context = GraspContext(planes=self.planes, occupancy=self.occupancy)
        self.S = torch.tensor(1.0)
        # The rounds' ensembles bound to this scene, those of one member configuration together.
        # A lone estimator (an ensemble member) is an ensemble of one: log r̂ = log r.
        groups: list[list[RatioEnsemble]] = []
        for r in self.ratios:
            if isinstance(r, RatioEstimator):
                r = RatioEnsemble([r])
            if groups and groups[-1][0].config.member == r.config.member:
                groups[-1].append(r)
            else:
                groups.append([r])
        self._bound = [BoundRatios(g, self.planes) for g in groups]

    # ----------------------------------------------------------------------------- densities
    def _ratio_fns(self):
        return [self._bound_ratio(b) for b in self._bound]

    @staticmethod
    def _bound_ratio(bound: BoundRatios, validate: bool = False):
        # Inside the model h is made of the sites' own values (x in its support, q on the
        # sphere): the per-call input checks are skipped there, and kept for callers.
        def log_ratio(h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            flat = h.reshape(-1, h.shape[-1])
            out = bound(flat, s.reshape(-1).expand(len(flat)), validate=validate)
            return out.reshape(h.shape[:-1])
        return log_ratio

    def log_ratio(self, h: torch.Tensor) -> torch.Tensor:
        """``Σ_k log r̂_k(S=1 | h, P)`` of the rounds used, ``h (*, 7|5)`` → ``(*)``."""
        return sum(self._bound_ratio(b, validate=True)(h, self.S) for b in self._bound)

    def conditioned_model(self):
        """The model conditioned on S=1 with the learned likelihood: ``fn()`` for Pyro."""
        def conditioned():
            if not self.ratios:
                return _prior_only(self.module, self.context)
            with learned_likelihood(self._ratio_fns()):
                return self.module.model(self.context, S=self.S)
        return conditioned

    def log_prob(self, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Unnormalised log posterior at site values ``x (N, 3)``, ``q (N, 4|2)`` → ``(N,)``."""
        cond = poutine.condition(self.conditioned_model(), {"x": x, "q": q})
        with pyro.plate("grasps", len(x)):
            tr = poutine.trace(cond).get_trace()
        total = 0.0
        for site in tr.nodes.values():
            if site["type"] == "sample" and site["name"] in ("x", "q", "S"):
                total = total + site["fn"].log_prob(site["value"])
        return total

    # ------------------------------------------------------------------------------ samplers
    def sample_prior(self, n: int, seed: int | None = None) -> dict[str, torch.Tensor]:
        """Exact samples of the prior p_0(x, q | o=1, P): ``{"x": (n, 3), "q": (n, 4|2)}``."""
        with torch.random.fork_rng(), torch.no_grad():
            if seed is not None:
                torch.manual_seed(seed)
            with pyro.plate("grasps", n):
                tr = poutine.trace(_prior_only).get_trace(self.module, self.context)
        return {"x": tr.nodes["x"]["value"], "q": tr.nodes["q"]["value"]}

    def sample(self, num_samples: int, *, num_chains: int = 64, warmup_steps: int = 100,
               num_steps: int = 8, step_size: float = 0.05, seed: int | None = None,
               init_from_prior: int | None = None, return_mcmc: bool = False):
        """Posterior samples by GeodesicHMC, ``num_chains`` chains run together.

        Chains start from ``num_chains`` points resampled, by their learned-ratio weights, from
        ``init_from_prior`` (default 32 × chains) exact prior samples, so warm-up starts close
        to the typical set of the posterior.

        Returns ``{"x": (num_samples * num_chains, 3), "q": (..., 4|2)}`` (draws then chains
        flattened), plus the ``pyro.infer.MCMC`` object when ``return_mcmc``.
        """
        from pyro.infer import MCMC

        from inference.hmc import GeodesicHMC, chains

        init = self._initial_points(num_chains, init_from_prior or 32 * num_chains, seed)
        kernel = GeodesicHMC(self.conditioned_model(), step_size=step_size, num_steps=num_steps,
                             num_chains=num_chains, init_params=init, seed=seed)
        mcmc = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup_steps,
                    disable_progbar=True)
        mcmc.run()
        grouped = chains(mcmc)
        out = {k: v.reshape(-1, *v.shape[2:]).detach() for k, v in grouped.items()
               if k in ("x", "q")}
        return (out, mcmc) if return_mcmc else out

    def _initial_points(self, num_chains: int, pool: int, seed: int | None) -> dict:
        """Sampling-importance-resampling from exact prior draws: chains start near p̂.

        The pool is drawn from p_0 itself, so the importance weights are the learned ratios
        alone, Σ_k log r̂_k; ``num_chains`` points are resampled with those weights.
        """
        prior = self.sample_prior(pool, seed=seed)
        if not self.ratios:
            return {k: v[:num_chains] for k, v in prior.items()}
        with torch.no_grad():
            h = self.module.to_grasp(prior["x"], prior["q"])
            logw = self.log_ratio(h)
        gen = torch.Generator().manual_seed(0 if seed is None else seed)
        idx = torch.multinomial(torch.softmax(logw, 0), num_chains, replacement=True,
                                generator=gen)
        return {k: v[idx] for k, v in prior.items()}

    def map(self, *, num_candidates: int = 1800, top_k: int = 20, num_steps: int = 100,
            seed: int | None = None, return_all: bool = False) -> dict:
        """MAP grasp (eqs. 12-16) from ``num_candidates`` exact prior samples.

        Returns ``{"grasp": (7,), "x", "q", "log_prob"}`` and with ``return_all`` the refined
        candidates (best first) as ``"grasps": (top_k, 7)``, ``"log_probs": (top_k,)``.
        """
        from inference.map import map_estimate

        cands = self.sample_prior(num_candidates, seed=seed)
        res = map_estimate(self.conditioned_model(), candidates=cands, top_k=top_k,
                           num_steps=num_steps, return_all=return_all, seed=seed)
        out = {"x": res["x"].detach(), "q": res["q"].detach(),
               "log_prob": res["log_prob"].detach()}
        out["grasp"] = sites_to_grasps(out["x"], out["q"])
        if return_all:
            ref = res["refined"]
            out["grasps"] = sites_to_grasps(ref["x"].detach(), ref["q"].detach())
            out["log_probs"] = ref["log_prob"].detach()
        return out


def _prior_only(module: ModuleType, context: GraspContext):
    """Run a model's prior sites only (the outcome site observed and never scored)."""
    with poutine.block(hide=["S"]):
        return module.model(context, S=torch.tensor(0.0))

