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

import contextlib
import copy
import importlib
import numbers
from collections.abc import Sequence
from types import ModuleType

import numpy as np
import pyro
import torch
from pyro import poutine

from models.context import GraspContext, learned_likelihood
from models.priors import GridProposal, OccupancyPrior
from sbi_grasp.geometry import quat_to_matrix, yaw_to_quat
from sbi_grasp.nets.ratio import BoundRatios, RatioEnsemble, RatioEstimator

__all__ = ["GraspPosterior", "load_model_module", "sites_to_grasps", "grasps_to_sites"]

#: The MAP's default step rule: at most this many Riemannian Adam steps with these learning
#: rates, stopped once the refined candidates stop improving for ``MAP_PATIENCE`` steps.
MAP_STEPS = 30
MAP_PATIENCE: int | None = 5
MAP_LR: float | dict = {"x": 0.003, "q": 0.1}
#: Cells per axis of the grid proposal (:class:`~models.priors.GridProposal`).
GRID_RESOLUTION = 24
#: An occupancy probability below this everywhere means the network sees nothing to grasp.
EMPTY_OCCUPANCY = 1e-3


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
                 model: str | ModuleType = "packed_6dof", *,
                 device: str | torch.device | None = None) -> None:
        self.module = load_model_module(model)
        self.dof = self.module.DOF
        ratios = list(ratios)
        for t, r in enumerate(ratios):
            cfg = r.config.member if isinstance(r, RatioEnsemble) else getattr(r, "config", None)
            if getattr(cfg, "dof", self.dof) != self.dof:
                raise ValueError(
                    f"the model file {self.module.__name__} is {self.dof}-DoF but ratio "
                    f"estimator {t} (round {t}) is {cfg.dof}-DoF: use the checkpoints trained "
                    f"with this model file, or the {cfg.dof}-DoF model file")
        self.device = torch.device(device) if device is not None else _module_device(occupancy)
        # The caller's networks are left as they are: copies where they live elsewhere, and
        # evaluation mode only while the scene is encoded and bound.
        self.occupancy = module_on_device(occupancy, self.device)
        self.ratios = [module_on_device(r, self.device) for r in ratios]
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        if pts.ndim != 2 or pts.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {tuple(pts.shape)}")
        if len(pts) == 0:
            raise ValueError("the point cloud has no points: nothing to grasp")
        if not bool(torch.isfinite(pts).all()):
            raise ValueError("the point cloud holds NaN or infinite coordinates")
        self.points = pts.to(self.device)
        with _eval_mode([self.occupancy, *self.ratios]), torch.no_grad():
            self.planes = self.occupancy.encode(self.points[None])
            self.context = GraspContext(planes=self.planes, occupancy=self.occupancy)
            self.S = torch.tensor(1.0, device=self.device)
            # The rounds' ensembles bound to this scene, those of one member configuration
            # together. A lone estimator (an ensemble member) is an ensemble of one.
            groups: list[list[RatioEnsemble]] = []
            for r in self.ratios:
                if isinstance(r, RatioEstimator):
                    r = RatioEnsemble([r])
                if groups and groups[-1][0].config.member == r.config.member:
                    groups[-1].append(r)
                else:
                    groups.append([r])
            self._bound = [BoundRatios(g, self.planes) for g in groups]
        self._grid: GridProposal | None = None

    def _device_scope(self):
        # Tensors made inside the model (priors' draws and constants) land on the posterior's
        # device; on the CPU, torch's default, no mode is needed (it would cost time per op).
        return contextlib.nullcontext() if self.device.type == "cpu" else self.device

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
        """Unnormalised log posterior at site values ``x (N, 3)``, ``q (N, 4|2)`` → ``(N,)``.

        One grasp may be given unbatched, ``x (3,)``, ``q (4|2,)`` → ``()``. NaN or infinite
        values are refused.
        """
        qd = 4 if self.dof == 6 else 2
        x = torch.as_tensor(x, dtype=torch.float32, device=self.device)
        q = torch.as_tensor(q, dtype=torch.float32, device=self.device)
        single = x.ndim == 1 and q.ndim == 1
        if single:
            x, q = x[None], q[None]
        if (x.ndim != 2 or x.shape[-1] != 3 or q.ndim != 2 or q.shape[-1] != qd
                or len(x) != len(q)):
            raise ValueError(f"log_prob takes x of shape (N, 3) and q of shape (N, {qd}) (or "
                             f"one grasp: (3,) and ({qd},)); got {tuple(x.shape)} and "
                             f"{tuple(q.shape)}")
        if not (bool(torch.isfinite(x).all()) and bool(torch.isfinite(q).all())):
            raise ValueError("log_prob: x and q must be finite (NaN or infinite values given)")
        cond = poutine.condition(self.conditioned_model(), {"x": x, "q": q})
        with self._device_scope(), pyro.plate("grasps", len(x)):
            tr = poutine.trace(cond).get_trace()
        total = 0.0
        for site in tr.nodes.values():
            if site["type"] == "sample" and site["name"] in ("x", "q", "S"):
                total = total + site["fn"].log_prob(site["value"])
        return total[0] if single else total

    def _site_dists(self) -> tuple:
        """The distributions of the prior sites ``x`` and ``q`` (from one conditioned trace)."""
        if getattr(self, "_dists", None) is None:
            qd = 4 if self.dof == 6 else 2
            ws = self.context.workspace
            x0 = torch.full((3,), ws.size / 2, device=self.device)
            q0 = torch.zeros(qd, device=self.device)
            q0[-1] = 1.0
            cond = poutine.condition(_prior_only, {"x": x0, "q": q0})
            with self._device_scope(), pyro.validation_enabled(False), torch.no_grad():
                tr = poutine.trace(cond).get_trace(self.module, self.context)
            self._dists = (tr.nodes["x"]["fn"], tr.nodes["q"]["fn"])
        return self._dists

    def log_density(self, values: dict[str, torch.Tensor]) -> torch.Tensor:
        """The log joint of the conditioned model at ``{"x": (N, 3), "q": (N, 4|2)}``, unchecked.

        ``log p(x) + log p(q) + Σ_k log r̂_k(to_grasp(x, q))`` written out without a Pyro
        trace (the prior sites' distributions are taken from one trace of the model); it is
        what :meth:`map`'s steps evaluate, after :func:`~inference.map.map_estimate` checked it
        against the model's trace.
        """
        dx, dq = self._site_dists()
        x, q = values["x"], values["q"]
        lp = dx.log_prob(x) + dq.log_prob(q)
        if self._bound:
            h = self.module.to_grasp(x, q)
            for fn in self._ratio_fns():
                lp = lp + fn(h, self.S)
        return lp

    def grid_proposal(self) -> GridProposal:
        """The scene's :class:`~models.priors.GridProposal` (built once, then reused).

        Raises ``ValueError`` when the model's position prior is the occupancy prior and the
        occupancy network finds nothing occupied, neither at the cells' centres nor at the
        cloud's points (an empty or degenerate cloud): nothing to grasp.
        """
        if self._grid is None:
            with self._device_scope():
                grid = GridProposal(self.context.occupancy_logits, self.context.workspace,
                                    resolution=GRID_RESOLUTION)
            if isinstance(self._site_dists()[0], OccupancyPrior):
                ws = self.context.workspace
                with torch.no_grad():
                    at_points = torch.sigmoid(self.context.occupancy_logits(
                        self.points.clamp(0.0, ws.size)))
                top = max(grid.max_occupancy, float(at_points.max()))
                if top < EMPTY_OCCUPANCY:
                    raise ValueError(
                        f"the occupancy network finds nothing occupied in this point cloud "
                        f"(largest occupancy probability {top:.2g} at {GRID_RESOLUTION}³ cell "
                        f"centres and the cloud's {len(self.points)} points): nothing to grasp")
            self._grid = grid
        return self._grid

    # ------------------------------------------------------------------------------ samplers
    def sample_prior(self, n: int, seed: int | None = None) -> dict[str, torch.Tensor]:
        """Exact samples of the prior p_0(x, q | o=1, P): ``{"x": (n, 3), "q": (n, 4|2)}``.

        ``seed=None`` draws fresh randomness; the caller's generators are never advanced.
        """
        n = _check_count("n", n)
        if isinstance(self._site_dists()[0], OccupancyPrior):
            self.grid_proposal()  # an empty occupancy fails here, before a long rejection loop
        with self._forked_rng(seed), torch.no_grad(), self._device_scope():
            with pyro.plate("grasps", n):
                tr = poutine.trace(_prior_only).get_trace(self.module, self.context)
        return {"x": tr.nodes["x"]["value"], "q": tr.nodes["q"]["value"]}

    def sample_proposal(self, n: int, seed: int | None = None) -> dict[str, torch.Tensor]:
        """``n`` candidates from the grid proposal: positions from :meth:`grid_proposal`,
        orientations from the model's own orientation prior given them (exact draws).

        Returns ``{"x": (n, 3), "q": (n, 4|2), "log_q": (n,)}``, ``log_q`` the proposal's log
        density of the positions.
        """
        n = _check_count("n", n)
        grid = self.grid_proposal()
        with self._forked_rng(seed), torch.no_grad(), self._device_scope():
            x = grid.sample(n)
            cond = poutine.condition(_prior_only, {"x": x})
            with pyro.plate("grasps", n):
                tr = poutine.trace(cond).get_trace(self.module, self.context)
        return {"x": x, "q": tr.nodes["q"]["value"], "log_q": grid.log_prob(x)}

    def _forked_rng(self, seed: int | None):
        devices = [] if self.device.type == "cpu" else [self.device]
        stack = contextlib.ExitStack()
        stack.enter_context(torch.random.fork_rng(devices=devices))
        if seed is not None:
            torch.manual_seed(seed)
        else:
            torch.seed()
        return stack

    def sample(self, num_samples: int, *, num_chains: int = 64, warmup_steps: int = 100,
               num_steps: int = 8, step_size: float = 0.05, seed: int | None = None,
               init_from_prior: int | None = None, return_mcmc: bool = False):
        """Posterior samples by GeodesicHMC, ``num_chains`` chains run together.

        Chains start from ``num_chains`` distinct points resampled, by their learned-ratio
        weights and without replacement, from ``init_from_prior`` (default 32 × chains) exact
        prior samples, so warm-up starts close to the typical set of the posterior
        (:meth:`initial_points`; the health of a run: :func:`inference.health.sampler_health`
        with ``self.last_init``).

        Returns ``{"x": (num_samples * num_chains, 3), "q": (..., 4|2)}`` (draws then chains
        flattened), plus the ``pyro.infer.MCMC`` object when ``return_mcmc``.
        """
        from pyro.infer import MCMC

        from inference.hmc import GeodesicHMC, chains

        num_samples = _check_count("num_samples", num_samples)
        num_chains = _check_count("num_chains", num_chains)
        warmup_steps = _check_count("warmup_steps", warmup_steps, 0)
        num_steps = _check_count("num_steps", num_steps)
        if init_from_prior is not None:
            init_from_prior = _check_count("init_from_prior", init_from_prior)
        init = self.initial_points(num_chains, init_from_prior or 32 * num_chains, seed)
        kernel = GeodesicHMC(self.conditioned_model(), step_size=step_size, num_steps=num_steps,
                             num_chains=num_chains, init_params=init, seed=seed)
        mcmc = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup_steps,
                    disable_progbar=True)
        with self._device_scope():
            mcmc.run()
        grouped = chains(mcmc)
        out = {k: v.reshape(-1, *v.shape[2:]).detach() for k, v in grouped.items()
               if k in ("x", "q")}
        return (out, mcmc) if return_mcmc else out

    def initial_points(self, num_chains: int, pool: int, seed: int | None) -> dict:
        """Sampling-importance-resampling from exact prior draws: chains start near p̂.

        The pool is drawn from p_0 itself, so the importance weights are the learned ratios
        alone, Σ_k log r̂_k; ``num_chains`` points are resampled with those weights *without
        replacement* (Gumbel top-k), so every chain starts from a different point and R-hat can
        see chains that disagree. ``self.last_init`` records the pool size, the weights'
        effective sample size (``sir_ess``) and the number of distinct starting points.
        """
        prior = self.sample_prior(pool, seed=seed)
        if not self.ratios:
            self.last_init = {"pool": pool, "sir_ess": float(pool),
                              "distinct_starts": min(num_chains, pool)}
            return {k: v[:num_chains] for k, v in prior.items()}
        with torch.no_grad():
            h = self.module.to_grasp(prior["x"], prior["q"])
            logw = self.log_ratio(h)
        gen = torch.Generator(device=self.device)
        if seed is None:
            gen.seed()
        else:
            gen.manual_seed(seed)
        u = torch.rand(logw.shape, generator=gen, dtype=torch.float64).clamp_min(1e-300)
        keys = logw.double() - torch.log(-torch.log(u))
        idx = torch.topk(keys, min(num_chains, pool)).indices
        if len(idx) < num_chains:  # a pool smaller than the chains: reuse its points in turn
            idx = idx.repeat(-(-num_chains // len(idx)))[:num_chains]
        w = torch.softmax(logw.double(), 0)
        self.last_init = {"pool": pool, "sir_ess": float(1.0 / (w * w).sum()),
                          "distinct_starts": int(torch.unique(idx).numel())}
        return {k: v[idx] for k, v in prior.items()}

    def map(self, *, num_candidates: int = 1800, top_k: int = 20, num_steps: int = MAP_STEPS,
            seed: int | None = None, return_all: bool = False, proposal: str = "grid",
            patience: int | None = MAP_PATIENCE, lr: float | dict = MAP_LR,
            trace_free: bool = True) -> dict:
        """MAP grasp (eqs. 12-16) from ``num_candidates`` candidates ranked by the density.

        Args:
            num_candidates: candidates drawn and ranked by the exact log posterior.
            top_k: the best candidates refined by Riemannian Adam.
            num_steps: most steps (their cosine learning-rate decay spans ``num_steps``).
            seed: seeds the candidates (``None``: fresh randomness).
            return_all: also return the refined candidates.
            proposal: ``"grid"``, candidates from :meth:`sample_proposal` (positions from the
                grid proposal with its exact density, orientations from the prior), or
                ``"prior"``, exact p_0 draws (:meth:`sample_prior`, rejection sampling).
            patience: stop once no refined candidate rose by 1e-3 over this many steps
                (``None``: always ``num_steps``).
            lr: the steps' learning rate, one float or ``{"x": ..., "q": ...}``.
            trace_free: the steps evaluate :meth:`log_density` (checked against the model's
                trace first) instead of tracing the model at every step.

        ``map(proposal="prior", num_steps=100, patience=None, lr=0.01, trace_free=False)``
        is the paper's procedure (Sec. IV: the 20 best of 1800 prior draws, 100 steps).

        Returns ``{"grasp": (7,), "x", "q", "log_prob", "steps"}`` (steps: the steps taken)
        and with ``return_all`` the refined candidates (best first) as ``"grasps": (top_k, 7)``,
        ``"log_probs": (top_k,)``.
        """
        from inference.map import map_estimate

        num_candidates = _check_count("num_candidates", num_candidates)
        top_k = _check_count("top_k", top_k)
        num_steps = _check_count("num_steps", num_steps, 0)
        if proposal == "grid":
            cands = self.sample_proposal(num_candidates, seed=seed)
            cands = {"x": cands["x"], "q": cands["q"]}
        elif proposal == "prior":
            cands = self.sample_prior(num_candidates, seed=seed)
        else:
            raise ValueError(f"proposal must be 'grid' or 'prior', got {proposal!r}")
        with self._device_scope():
            # No plates of its own: the model runs under one "grasps" plate (see log_prob).
            res = map_estimate(self.conditioned_model(), candidates=cands, top_k=top_k,
                               num_steps=num_steps, return_all=True, seed=seed,
                               max_plate_nesting=0,
                               patience=patience, lr=lr,
                               log_density=self.log_density if trace_free else None)
        out = {"x": res["x"].detach(), "q": res["q"].detach(),
               "log_prob": res["log_prob"].detach(), "steps": res["steps"]}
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



def _module_device(module: torch.nn.Module) -> torch.device:
    p = next(iter(module.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


def module_on_device(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """The caller's module where it already lives on ``device``, else a copy moved there."""
    if all(p.device == device for p in module.parameters()) and all(
            b.device == device for b in module.buffers()):
        return module
    return copy.deepcopy(module).to(device)


@contextlib.contextmanager
def _eval_mode(modules: Sequence[torch.nn.Module]):
    """Every (sub)module in evaluation mode inside, each one's own mode restored afterwards."""
    saved = [(m, m.training) for top in modules for m in top.modules()]
    try:
        for top in modules:
            top.eval()
        yield
    finally:
        for m, training in saved:
            m.training = training


def _check_count(name: str, value, minimum: int = 1) -> int:
    if (isinstance(value, bool) or not isinstance(value, numbers.Integral)
            or value < minimum):
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)
