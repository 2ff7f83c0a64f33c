"""Grasp planners built on a trained run, for ``sbi-grasp plan`` and the clutter-removal harness.

Every planner has ``plan(points, rng) -> grasps (K, 7)`` ranked best first (the protocol of
:mod:`sbi_grasp.evaluation`), and records its last result in ``last``.

* :class:`MapPlanner` — the paper's planner: the MAP of p̂(h | S=1, o=1, P) by Riemannian
  gradient ascent from the best prior candidates (eqs. 12-16); the refined candidates follow
  the MAP in the ranking, so a caller that must skip one (unreachable, say) walks down the list.
* :class:`PosteriorSamplePlanner` — a grasp drawn from the posterior by GeodesicHMC.
* :class:`BestOfProposalPlanner` — no gradient steps: the candidates of a proposal (uniform, or
  p_0) ranked by the posterior density; a baseline.
* :class:`HeuristicPlanner` — the top-down heuristic on the point cloud, no learning at all.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from inference.posterior import (
    MAP_LR,
    MAP_PATIENCE,
    MAP_STEPS,
    GraspPosterior,
    module_on_device,
    sites_to_grasps,
)
from sbi_grasp.data.proposals import uniform_positions
from sbi_grasp.geometry import random_quat, vertical_copies

__all__ = ["MapPlanner", "PosteriorSamplePlanner", "BestOfProposalPlanner", "HeuristicPlanner"]


class _PosteriorPlanner:
    def __init__(self, occupancy, ratios: Sequence[torch.nn.Module], model: str,
                 device: str | torch.device | None = None) -> None:
        # Networks on another device are copied there once, not at every plan.
        self.device = None if device is None else torch.device(device)
        self.occupancy = occupancy if device is None else module_on_device(occupancy, self.device)
        self.ratios = [r if device is None else module_on_device(r, self.device) for r in ratios]
        self.model = model
        self.last: dict = {}

    def posterior(self, points: np.ndarray) -> GraspPosterior:
        post = GraspPosterior(points, self.occupancy, self.ratios, model=self.model,
                              device=self.device)
        self._encoded = (np.array(points, dtype=np.float32), post)
        return post

    def encoded(self, points: np.ndarray) -> GraspPosterior:
        """The posterior of the scene seen as ``points``: the one the last :meth:`posterior`
        encoded when ``points`` are the same (its planes are not computed again), else a new
        one."""
        cloud = np.asarray(points, dtype=np.float32)
        cached = getattr(self, "_encoded", None)
        if cached is not None and np.array_equal(cached[0], cloud):
            return cached[1]
        return self.posterior(cloud)

    def occupancy_probability(self, points: np.ndarray, queries: np.ndarray) -> np.ndarray:
        """Occupancy probabilities ``(Q,)`` at ``queries: (Q, 3)`` (F_S) of the scene seen as
        ``points``: the query :class:`sbi_grasp.collision.CollisionCheckedPlanner` takes. The
        scene encoded by the last :meth:`posterior` is reused when ``points`` are the same."""
        post = self.encoded(points)
        q = torch.as_tensor(np.asarray(queries), dtype=torch.float32, device=post.device)
        with torch.no_grad():
            out = [torch.sigmoid(post.context.occupancy_logits(chunk)) for chunk in q.split(65536)]
        return torch.cat(out).cpu().double().numpy() if out else np.zeros(0)


class MapPlanner(_PosteriorPlanner):
    """MAP grasp and its refined runners-up (the settings of :meth:`GraspPosterior.map`).

    ``MapPlanner(..., proposal="prior", num_steps=100, patience=None, lr=0.01,
    trace_free=False)`` plans with the paper's settings (exact p_0 candidates, 100 steps).

    ``vertical_copies`` (degrees, default 0: none) appends, after the ``top_k`` candidates, an
    exactly top-down copy of every candidate that approaches within that angle of straight down
    (:func:`sbi_grasp.geometry.vertical_copies`: same TCP, closing axis made horizontal). They
    come last in the list; a planner that reorders the candidates
    (:class:`inference.ranker.RankedCheckedPlanner`) chooses between a candidate and its copy.
    """

    def __init__(self, occupancy, ratios, model: str = "packed_6dof", *,
                 num_candidates: int = 1800, top_k: int = 20, num_steps: int = MAP_STEPS,
                 proposal: str = "grid", patience: int | None = MAP_PATIENCE,
                 lr: float | dict = MAP_LR, trace_free: bool = True,
                 device: str | torch.device | None = None, name: str | None = None,
                 vertical_copies: float = 0.0) -> None:
        super().__init__(occupancy, ratios, model, device)
        if not 0 <= vertical_copies < 90:
            raise ValueError(f"vertical_copies is an angle in [0, 90) degrees, got "
                             f"{vertical_copies}")
        self.vertical_copies = float(vertical_copies)
        self.num_candidates, self.top_k, self.num_steps = num_candidates, top_k, num_steps
        self.settings = {"proposal": proposal, "patience": patience, "lr": lr,
                         "trace_free": trace_free}
        self.name = name or f"MAP ({model})"

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        post = self.posterior(points)
        res = post.map(num_candidates=self.num_candidates, top_k=self.top_k,
                       num_steps=self.num_steps, seed=int(rng.integers(2**31 - 1)),
                       return_all=True, **self.settings)
        self.last = res
        grasps = res["grasps"].double().cpu().numpy()
        if self.vertical_copies > 0:
            copies, _ = vertical_copies(grasps, np.radians(self.vertical_copies))
            res["vertical_copies"] = len(copies)
            grasps = np.concatenate([grasps, copies])
        return grasps


class PosteriorSamplePlanner(_PosteriorPlanner):
    """One grasp drawn from the posterior (GeodesicHMC, several chains, last draw of one)."""

    def __init__(self, occupancy, ratios, model: str = "packed_6dof", *, num_chains: int = 16,
                 warmup_steps: int = 50, device: str | torch.device | None = None,
                 name: str | None = None) -> None:
        super().__init__(occupancy, ratios, model, device)
        self.num_chains, self.warmup_steps = num_chains, warmup_steps
        self.name = name or f"posterior sample ({model})"

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        post = self.posterior(points)
        sites = post.sample(1, num_chains=self.num_chains, warmup_steps=self.warmup_steps,
                            seed=int(rng.integers(2**31 - 1)))
        grasps = sites_to_grasps(sites["x"], sites["q"])
        self.last = sites
        return grasps[rng.permutation(len(grasps))].double().cpu().numpy()


class BestOfProposalPlanner(_PosteriorPlanner):
    """Candidates from ``proposal`` ranked by the posterior density: ``p0`` (the model's prior) or
    ``uniform`` (positions above the table and orientations uniform, as
    :func:`sbi_grasp.data.proposals.uniform_positions` and the data's uniform proposal)."""

    def __init__(self, occupancy, ratios, model: str = "packed_6dof", *,
                 proposal: str = "p0", num_candidates: int = 1800, top_k: int = 20,
                 device: str | torch.device | None = None, name: str | None = None) -> None:
        if proposal not in ("uniform", "p0"):
            raise ValueError(f"proposal must be 'uniform' or 'p0', got {proposal!r}")
        super().__init__(occupancy, ratios, model, device)
        self.proposal, self.num_candidates, self.top_k = proposal, num_candidates, top_k
        self.name = name or f"best of {proposal} ({model})"

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        post = self.posterior(points)
        n = self.num_candidates
        if self.proposal == "p0":
            sites = post.sample_prior(n, seed=int(rng.integers(2**31 - 1)))
        else:
            x = torch.as_tensor(uniform_positions(n, rng), dtype=torch.float32,
                                device=post.device)
            if post.dof == 6:
                q = torch.as_tensor(random_quat(n, rng), dtype=torch.float32,
                                    device=post.device)
            else:
                th = rng.uniform(0, 2 * np.pi, n)
                q = torch.as_tensor(np.stack([np.cos(th), np.sin(th)], -1),
                                    dtype=torch.float32, device=post.device)
            sites = {"x": x, "q": q}
        with torch.no_grad():
            lp = post.log_prob(sites["x"], sites["q"])
        order = torch.argsort(lp, descending=True)[: self.top_k]
        order = order[torch.isfinite(lp[order])]
        self.last = {"log_probs": lp[order]}
        return sites_to_grasps(sites["x"][order], sites["q"][order]).double().cpu().numpy()


class HeuristicPlanner:
    """The top-down heuristic of :mod:`sbi_grasp.heuristic` (tallest cluster first)."""

    name = "top-down heuristic"

    def __init__(self) -> None:
        self.last: dict = {}

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        from sbi_grasp.heuristic import top_down_candidates

        return top_down_candidates(points)

