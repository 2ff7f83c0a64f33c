r"""The grasp planner: one pipeline of stages, propose → check → rank → choose.

What ``sbi-grasp plan``, ``sbi-grasp demo``, ``sbi-grasp evaluate`` and the Python API run::

    from inference import load_planner

    planner = load_planner("packed_6dof", preset="default")   # both optional
    result = planner.plan(points, seed=0)                       # or plan_depth(...)
    result.grasp                                                # (7,), or None: declined

One :class:`Candidates` record flows through the stages; each stage reads the record and the
:class:`View` (the cloud, its encoded posterior, the occupancy query) and writes its own
columns, nothing else:

* **propose** (:class:`MapProposer`, :class:`SampleProposer`, :class:`BestOfProposer`,
  :class:`HeuristicProposer`, then :class:`VerticalCopies`): candidate poses ``(N, 7)``, the
  stage that made each and the proposer's log density where it has one.
* **check** (:class:`CollisionCheck`, :class:`EmptyCheck`, :class:`TwinCheck`): a verdict and
  a reason per candidate; the collision check may move a flagged candidate back along its
  approach to a free pose (``backoff``, the distance). A candidate keeps the first reason it
  failed by.
* **rank** (:class:`RankerScore`): a score per passed candidate (NaN elsewhere); without a
  ranker the order of the checks stands (free candidates in the proposer's order, then the
  backed-off ones, the shortest move first).
* **choose** (:class:`Chooser`): the best-ranked passed candidate that the checks too costly
  for every candidate (:class:`WidthCheck`, :class:`ReachCheck`) also pass, examined in rank
  order until one does. When no candidate passes the checks, ``fallback="flagged"`` takes the
  first that failed by collision only (the hand may still lift), ``"none"`` declines the view.

The chosen grasp is therefore always the best-scored candidate that passed every check it
met. A :class:`GraspPlanner` holds its networks and stages and plans many views without
loading anything again; its configuration is a named preset (:mod:`inference.presets`)
stored beside the model's weights.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from inference.presets import (
    GENERIC_PRESETS,
    PlannerPreset,
    PresetError,
    heuristic_presets_path,
    preset_file_model,
    read_preset_file,
    read_presets,
)

__all__ = ["Candidates", "View", "PlanResult", "GraspPlanner", "load_planner", "planner_spec",
           "resolve_planner", "ResolvedPlanner", "ProtocolPlanner", "EvaluationPlanners",
           "MapProposer", "SampleProposer", "BestOfProposer", "HeuristicProposer",
           "VerticalCopies", "CollisionCheck", "EmptyCheck", "TwinCheck", "RankerScore",
           "WidthCheck", "ReachCheck", "Chooser", "PASSED", "PlannerDeclined"]

#: The reason of a candidate that passed every check it met.
PASSED = "passed"
#: Reasons of the collision check, in the order they are tested.
COLLIDES_TABLE, COLLIDES_CLOUD = "collides with the table", "collides with the cloud"
COLLIDES_SHAPES = "collides with the completed shapes"
EMPTY = "closes on nothing"
TOO_WIDE, OVER_WIDE = "object wider than the hand", "over an object wider than the hand"
NO_TWIN_LIFT = "lifts nothing in the twin"


class PlannerDeclined(RuntimeError):
    """Raised by :meth:`PlanResult.require` when the planner declined the view."""


@dataclass
class Candidates:
    """The candidates of one view and every stage's verdict on them (one row per candidate).

    Attributes:
        poses: ``(N, 7)`` grasps ``(x, q)`` in F_S as they would be executed (after back-off).
        proposed: ``(N, 7)`` as proposed.
        stage: ``(N,)`` the stage that made each (``"map"``, ``"vertical_copy"``, ...).
        log_prob: ``(N,)`` the proposer's log density (the MAP's log posterior), NaN where none.
        passed: ``(N,)`` whether it passed every check it met so far.
        reason: ``(N,)`` :data:`PASSED` or the first check it failed, in words.
        score: ``(N,)`` the ranker's score, NaN where unranked.
        backoff: ``(N,)`` how far (m) the collision check moved it back (0: not moved; NaN: no
            free pose found).
        flags: per check name, ``(N,)`` bools: where that check failed (whatever came before).
    """

    poses: np.ndarray
    proposed: np.ndarray
    stage: np.ndarray
    log_prob: np.ndarray
    passed: np.ndarray
    reason: np.ndarray
    score: np.ndarray
    backoff: np.ndarray
    flags: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def empty(cls) -> Candidates:
        return cls.of(np.zeros((0, 7)), "none")

    @classmethod
    def of(cls, poses: np.ndarray, stage: str, log_prob: np.ndarray | None = None
           ) -> Candidates:
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 7)
        n = len(poses)
        lp = np.full(n, np.nan) if log_prob is None else np.asarray(log_prob, np.float64)
        return cls(poses=poses, proposed=poses.copy(), stage=np.full(n, stage, dtype=object),
                   log_prob=lp, passed=np.ones(n, dtype=bool),
                   reason=np.full(n, PASSED, dtype=object), score=np.full(n, np.nan),
                   backoff=np.zeros(n))

    def __len__(self) -> int:
        return len(self.poses)

    def extend(self, other: Candidates) -> Candidates:
        """These candidates followed by ``other``'s (checks have not run yet)."""
        if self.flags or other.flags:
            raise ValueError("candidates are proposed before any check runs")
        return Candidates(*(np.concatenate([getattr(self, f), getattr(other, f)])
                            for f in ("poses", "proposed", "stage", "log_prob", "passed",
                                      "reason", "score", "backoff")))

    def fail(self, check: str, mask: np.ndarray, reason: str | np.ndarray) -> None:
        """Record check ``check``'s failures ``mask (N,)``; a candidate keeps its first reason."""
        mask = np.asarray(mask, dtype=bool)
        self.flags[check] = self.flags.get(check, np.zeros(len(self), bool)) | mask
        newly = mask & self.passed
        self.reason[newly] = reason if isinstance(reason, str) else np.asarray(reason)[newly]
        self.passed &= ~mask

    def check_order(self) -> np.ndarray:
        """The order the checks leave: passed candidates not moved (in the proposer's order),
        then the backed-off ones (the shortest move first), then those that failed by collision
        only, then the rest (e.g. closing on nothing), each in the proposer's order."""
        moved = self.passed & (self.backoff > 0)
        free = np.flatnonzero(self.passed & ~moved)
        rep = np.flatnonzero(moved)
        rep = rep[np.argsort(self.backoff[rep], kind="stable")]
        others = [f for name, f in self.flags.items() if name != "collision"]
        soft = ~self.passed & ~np.any(others, axis=0) if others else ~self.passed
        return np.concatenate([free, rep, np.flatnonzero(soft),
                               np.flatnonzero(~self.passed & ~soft)]).astype(int)


class View:
    """One observation being planned: the cloud and what the stages share about it.

    The posterior (its encoded occupancy planes) is built once, by the first stage that needs
    it, and the occupancy query, the ranker and the proposers all read the same planes.
    """

    def __init__(self, points: np.ndarray, model=None) -> None:
        self.points = np.asarray(points)
        self.model = model

    @cached_property
    def posterior(self):
        if self.model is None:
            raise ValueError("this planner has no trained model: a stage that reads one "
                             "(MAP, sampler, occupancy check, ranker, twin) cannot run")
        from inference.posterior import GraspPosterior

        return GraspPosterior(self.points, self.model.occupancy, self.model.ratios,
                              model=self.model.model)

    def occupancy_probability(self, cloud: np.ndarray, queries: np.ndarray) -> np.ndarray:
        """Occupancy probabilities ``(Q,)`` at ``queries (Q, 3)`` of this view: the query of
        :func:`sbi_grasp.collision.occupancy_collisions`, which hands it the view's own cloud
        as ``cloud`` (the planes encoded from it are read, not encoded again)."""
        import torch

        post = self.posterior
        q = torch.as_tensor(np.asarray(queries), dtype=torch.float32, device=post.device)
        with torch.no_grad():
            out = [torch.sigmoid(post.context.occupancy_logits(c)) for c in q.split(65536)]
        return torch.cat(out).cpu().double().numpy() if out else np.zeros(0)


def _seed_from(rng: np.random.Generator) -> int:
    return int(rng.integers(2**31 - 1))


# --------------------------------------------------------------------------- propose

class MapProposer:
    """The MAP grasp and its refined runners-up (:meth:`GraspPosterior.map`), best first."""

    name = "map"

    def __init__(self, preset: PlannerPreset) -> None:
        self.kwargs = {"num_candidates": preset.candidates, "top_k": preset.top_k,
                       "num_steps": preset.map_steps, "proposal": preset.map_proposal,
                       "patience": preset.map_patience, "lr": preset.map_lr,
                       "trace_free": preset.map_trace_free}

    def __call__(self, view: View, rng: np.random.Generator, cands: Candidates) -> Candidates:
        res = view.posterior.map(seed=_seed_from(rng), return_all=True, **self.kwargs)
        return cands.extend(Candidates.of(res["grasps"].double().cpu().numpy(), self.name,
                                          res["log_probs"].double().cpu().numpy()))


class SampleProposer:
    """Grasps drawn from the posterior by GeodesicHMC (the last draw of every chain)."""

    name = "sample"

    def __init__(self, preset: PlannerPreset) -> None:
        self.chains, self.warmup = preset.chains, preset.warmup

    def __call__(self, view: View, rng: np.random.Generator, cands: Candidates) -> Candidates:
        from inference.posterior import sites_to_grasps

        sites = view.posterior.sample(1, num_chains=self.chains, warmup_steps=self.warmup,
                                      seed=_seed_from(rng))
        grasps = sites_to_grasps(sites["x"], sites["q"]).double().cpu().numpy()
        return cands.extend(Candidates.of(grasps[rng.permutation(len(grasps))], self.name))


class BestOfProposer:
    """Draws of a proposal (``p0``, the prior; or ``uniform``) ranked by the posterior density,
    the best ``top_k`` kept: no gradient steps."""

    def __init__(self, preset: PlannerPreset) -> None:
        self.proposal = preset.proposer.removeprefix("best-of-")
        self.name = preset.proposer
        self.n, self.top_k = preset.candidates, preset.top_k

    def __call__(self, view: View, rng: np.random.Generator, cands: Candidates) -> Candidates:
        import torch

        from inference.posterior import sites_to_grasps
        from sbi_grasp.data.proposals import uniform_positions
        from sbi_grasp.geometry import random_quat

        post = view.posterior
        if self.proposal == "p0":
            sites = post.sample_prior(self.n, seed=_seed_from(rng))
        else:
            x = torch.as_tensor(uniform_positions(self.n, rng), dtype=torch.float32,
                                device=post.device)
            if post.dof == 6:
                q = random_quat(self.n, rng)
            else:
                th = rng.uniform(0, 2 * np.pi, self.n)
                q = np.stack([np.cos(th), np.sin(th)], -1)
            sites = {"x": x, "q": torch.as_tensor(q, dtype=torch.float32, device=post.device)}
        with torch.no_grad():
            lp = post.log_prob(sites["x"], sites["q"])
        order = torch.argsort(lp, descending=True)[: self.top_k]
        order = order[torch.isfinite(lp[order])]
        grasps = sites_to_grasps(sites["x"][order], sites["q"][order]).double().cpu().numpy()
        return cands.extend(Candidates.of(grasps, self.name, lp[order].double().cpu().numpy()))


class HeuristicProposer:
    """The top-down heuristic's grasps on the cloud (tallest cluster first); no model."""

    name = "heuristic"

    def __init__(self, preset: PlannerPreset | None = None) -> None:
        pass

    def __call__(self, view: View, rng: np.random.Generator, cands: Candidates) -> Candidates:
        from sbi_grasp.heuristic import top_down_candidates

        return cands.extend(Candidates.of(top_down_candidates(view.points), self.name))


class VerticalCopies:
    """An exactly top-down copy (same TCP, closing axis made horizontal) of every candidate
    that approaches within ``angle`` degrees of straight down, after all candidates
    (:func:`sbi_grasp.geometry.vertical_copies`)."""

    name = "vertical_copy"

    def __init__(self, angle: float) -> None:
        self.angle = float(angle)

    def __call__(self, view: View, rng: np.random.Generator, cands: Candidates) -> Candidates:
        from sbi_grasp.geometry import vertical_copies

        copies, _ = vertical_copies(cands.poses, np.radians(self.angle))
        return cands.extend(Candidates.of(copies, self.name))


# --------------------------------------------------------------------------- check

class CollisionCheck:
    """The swept hand against the cloud, the table and the completed shapes
    (:mod:`sbi_grasp.collision`); a flagged candidate is moved back along its approach to the
    nearest free pose within ``backoff`` in steps of ``backoff_step`` (it then passes, its
    ``backoff`` the move).

    Args:
        occupancy: ``True`` queries the view's occupancy network, ``False`` checks the cloud
            and the table only; a callable ``(cloud, queries) -> probabilities`` is queried
            instead (e.g. known shapes).
        backoff, backoff_step: the longest move and its step (m); ``backoff=0`` moves nothing.
        min_points: cloud points in a swept box that make a collision.
    """

    name = "collision"

    def __init__(self, *, occupancy=True, backoff: float = 0.03, backoff_step: float = 0.0025,
                 min_points: int = 3) -> None:
        from sbi_grasp.collision import hand_boxes

        if not (isinstance(occupancy, bool) or callable(occupancy)):
            raise TypeError(f"occupancy must be True, False or a callable, got "
                            f"{type(occupancy).__name__}")
        if not (np.isfinite(backoff) and backoff >= 0):
            raise ValueError(f"backoff must be a non-negative distance, got {backoff}")
        if not (np.isfinite(backoff_step) and backoff_step > 0):
            raise ValueError(f"backoff_step must be a positive distance, got {backoff_step}")
        self.occupancy, self.backoff = occupancy, float(backoff)
        self.backoff_step, self.min_points = float(backoff_step), min_points
        self.boxes = hand_boxes()

    def __call__(self, view: View, cands: Candidates) -> None:
        from sbi_grasp.collision import back_off_to_free, occupancy_collisions, swept_collisions

        if not len(cands):
            return
        points, poses = view.points, cands.poses
        query = (view.occupancy_probability if self.occupancy is True
                 else self.occupancy or None)
        cloud, table = swept_collisions(points, poses, self.boxes, min_points=self.min_points)
        shapes = (occupancy_collisions(query, points, poses, self.boxes) if query is not None
                  else np.zeros(len(poses), bool))
        hits = cloud | table | shapes
        moved = np.where(hits, np.nan, 0.0)
        if hits.any() and self.backoff > 0:
            flagged = np.flatnonzero(hits)
            fixed, dist = back_off_to_free(points, poses[flagged], self.boxes, occupancy=query,
                                           backoff=self.backoff, backoff_step=self.backoff_step,
                                           min_points=self.min_points)
            found = np.isfinite(dist)
            cands.poses[flagged[found]] = fixed[found]
            moved[flagged] = dist
        cands.backoff = np.where(cands.passed, moved, cands.backoff)
        still = hits & ~np.isfinite(moved)
        reason = np.where(table, COLLIDES_TABLE, np.where(cloud, COLLIDES_CLOUD, COLLIDES_SHAPES))
        cands.fail(self.name, still, reason.astype(object))


class EmptyCheck:
    """Candidates with fewer than ``min_points`` cloud points between the open fingers (as
    executed, after any back-off) close, as far as the camera shows, on nothing: they fail."""

    name = "empty"

    def __init__(self, min_points: int = 1) -> None:
        from sbi_grasp.collision import hand_boxes

        self.min_points, self.boxes = int(min_points), hand_boxes()

    def __call__(self, view: View, cands: Candidates) -> None:
        from sbi_grasp.collision import closing_counts

        if len(cands):
            cands.fail(self.name, closing_counts(view.points, cands.poses, self.boxes)
                       < self.min_points, EMPTY)


class TwinCheck:
    """The first ``max_candidates`` passed candidates (in the checks' order) executed in a
    physics twin of the view (:func:`sbi_grasp.twin.twin_scene`, the benchmark's hand
    dynamics, strict contact); those that lift nothing there fail. The twin's shapes are the
    view's occupancy network's (or those of ``occupancy``, a query ``(cloud, queries) ->
    probabilities``)."""

    name = "twin"

    def __init__(self, density: float = 500.0, max_candidates: int = 20, *,
                 occupancy=None) -> None:
        if isinstance(max_candidates, bool) or not isinstance(max_candidates, int) \
                or max_candidates < 1:
            raise ValueError(f"max_candidates must be a positive int, got {max_candidates!r}")
        if not (np.isfinite(density) and density > 0):
            raise ValueError(f"density must be positive, got {density}")
        if occupancy is not None and not callable(occupancy):
            raise TypeError("occupancy must be a callable (cloud, queries) -> probabilities")
        self.density, self.max_candidates = float(density), max_candidates
        self.occupancy = occupancy

    def __call__(self, view: View, cands: Candidates) -> None:
        from sbi_grasp.sim.gripper import GraspSimulator
        from sbi_grasp.sim.scene import VGN_GRASP_DYNAMICS
        from sbi_grasp.sim.world import World
        from sbi_grasp.twin import TWIN_SETTLE_STEPS, twin_scene

        tried = [i for i in cands.check_order() if cands.passed[i]][:self.max_candidates]
        if not tried:
            return
        with World() as world:
            bodies = twin_scene(world, self.occupancy or view.occupancy_probability,
                                view.points, density=self.density)
            lifted = np.zeros(len(tried), bool)
            if bodies:
                world.step(TWIN_SETTLE_STEPS)
                lifted = GraspSimulator(world).execute(
                    cands.poses[tried], bodies, allow_contact=False,
                    **VGN_GRASP_DYNAMICS).success.astype(bool)
        mask = np.zeros(len(cands), bool)
        mask[np.asarray(tried)[~lifted]] = True
        cands.fail(self.name, mask, NO_TWIN_LIFT)


# --------------------------------------------------------------------------- rank

class RankerScore:
    """The ranking ensemble's log ratio (:mod:`inference.ranker`) less ``clearance`` ×
    ``log(1 + cloud points within 5 mm of the swept hand)``, for the passed candidates."""

    name = "ranker"

    def __init__(self, ensemble, *, clearance: float = 0.3) -> None:
        from inference.ranker import CLEARANCE_MARGIN
        from sbi_grasp.collision import hand_boxes
        from sbi_grasp.nets.ratio import RatioEnsemble

        self.ensemble = ensemble if isinstance(ensemble, RatioEnsemble) \
            else RatioEnsemble([ensemble])
        self.clearance, self.margin = float(clearance), CLEARANCE_MARGIN
        self.boxes = hand_boxes()

    def log_ratios(self, view: View, poses: np.ndarray) -> np.ndarray:
        """The ensemble's log ratio ``(K,)`` of grasps ``poses (K, 7)`` in the view (its
        encoded planes)."""
        import torch

        from inference.posterior import module_on_device
        from sbi_grasp.nets.ratio import BoundRatios

        post = view.posterior
        ranker = module_on_device(self.ensemble, post.device)
        h = torch.as_tensor(np.asarray(poses), dtype=torch.float32, device=post.device)
        with torch.no_grad():
            return BoundRatios([ranker], post.planes)(
                h, torch.ones(len(h), device=post.device), validate=True).cpu().numpy()

    def near(self, view: View, poses: np.ndarray) -> np.ndarray:
        """Cloud points within the clearance margin of each grasp's swept boxes ``(K,)``."""
        from sbi_grasp.collision import cloud_counts

        return cloud_counts(view.points, poses, self.boxes, margin=self.margin)

    def __call__(self, view: View, cands: Candidates) -> None:
        if not cands.passed.any():
            return
        # Every candidate, in the checks' order, is scored in one batch.
        order = cands.check_order()
        poses = cands.poses[order]
        score = np.full(len(cands), np.nan)
        score[order] = (self.log_ratios(view, poses)
                        - self.clearance * np.log1p(self.near(view, poses)))
        cands.score = np.where(cands.passed, score, np.nan)


# --------------------------------------------------------------------------- choose

class WidthCheck:
    """Examined in rank order by the chooser: a candidate whose object's top, as the cloud
    shows it (:func:`sbi_grasp.perception.top_width`), is wider than ``max_width`` in every
    direction fails; one whose TCP lies over a top already found too wide (within ``link``)
    fails without measuring again; closings more than ``max_tilt`` degrees off the horizontal
    (across a lying object's thickness) pass."""

    name = "width"

    def __init__(self, max_width: float | None = None, max_tilt: float | None = None,
                 link: float = 0.006) -> None:
        from sbi_grasp.collision import MAX_CLOSING_TILT, MAX_TOP_WIDTH

        self.max_width = MAX_TOP_WIDTH if max_width is None else float(max_width)
        self.max_tilt = MAX_CLOSING_TILT if max_tilt is None else float(max_tilt)
        self.link = float(link)

    def start(self, view: View) -> dict:
        return {"wide": []}

    def admits(self, view: View, cands: Candidates, i: int, state: dict) -> str | None:
        from sbi_grasp.geometry import quat_to_matrix
        from sbi_grasp.perception import top_width

        h = cands.poses[i]
        if abs(quat_to_matrix(h[None, 3:])[0, 2, 1]) > np.sin(np.radians(self.max_tilt)):
            return None
        if any(np.min(np.linalg.norm(top[:, :2] - h[:2], axis=1)) <= self.link
               for top in state["wide"]):
            return OVER_WIDE
        width, top = top_width(view.points, h[:3], link=self.link, return_top=True)
        if not width > self.max_width:
            return None
        state["wide"].append(top)
        return TOO_WIDE


class ReachCheck:
    """Examined in rank order by the chooser: the Panda arm's verified IK, approach and path
    (:func:`sbi_grasp.reach.grasp_motion`), for the first ``budget`` candidates only (the
    paper counts three unreachable candidates in a row as a failure: the view is declined)."""

    name = "reach"

    def __init__(self, budget: int = 3) -> None:
        self.budget = int(budget)
        self._arm = None

    def start(self, view: View) -> dict:
        from sbi_grasp.reach import ArmWorld, panda_arm

        if self._arm is None:
            self._arm = ArmWorld(panda_arm())
        self._arm.set_points(np.asarray(view.points, float))
        return {"examined": 0}

    def admits(self, view: View, cands: Candidates, i: int, state: dict) -> str | None:
        from sbi_grasp.reach import grasp_motion

        if state["examined"] >= self.budget:
            return f"not examined: {self.budget} unreachable candidates before it"
        state["examined"] += 1
        motion = grasp_motion(self._arm, cands.poses[i], seed=state["rng"])
        return None if motion.reachable else f"unreachable: {motion.reason}"

    def close(self) -> None:
        if self._arm is not None:
            self._arm.close()
            self._arm = None


class Chooser:
    """The best-ranked passed candidate that the deferred checks admit (module notes)."""

    name = "choose"

    def __init__(self, deferred=(), *, ranked: bool = False, min_score: float | None = None,
                 fallback: str = "flagged") -> None:
        self.deferred, self.ranked = list(deferred), bool(ranked)
        self.min_score, self.fallback = min_score, fallback

    def __call__(self, view: View, cands: Candidates, rng: np.random.Generator
                 ) -> tuple[int | None, str | None, np.ndarray]:
        """``(chosen index or None, why declined or None, preference order)``."""
        checks_order = cands.check_order()
        good = checks_order[cands.passed[checks_order]]
        if self.ranked and len(good):
            good = good[np.argsort(-cands.score[good], kind="stable")]
        if self.min_score is not None:
            if not len(good):
                return None, "no candidate passed the checks", checks_order
            if cands.score[good[0]] < self.min_score:
                return None, (f"the best candidate scores {cands.score[good[0]]:.2f}, below "
                              f"the preset's ranker_min_score {self.min_score}"), good
        if not len(good):
            if self.fallback == "none" or not len(cands):
                return None, ("no candidate proposed" if not len(cands)
                              else "no candidate passed the checks"), checks_order
            return int(checks_order[0]), None, checks_order
        states = {}
        for check in self.deferred:
            states[check.name] = check.start(view)
            states[check.name]["rng"] = np.random.default_rng(_seed_from(rng))
        for i in good:
            for check in self.deferred:
                why = check.admits(view, cands, int(i), states[check.name])
                if why is not None:
                    mask = np.zeros(len(cands), bool)
                    mask[i] = True
                    cands.fail(check.name, mask, why)
                    break
            else:
                rest = [j for j in good if j != i and cands.passed[j]]
                return int(i), None, np.array([i, *rest, *(j for j in checks_order
                                                           if not cands.passed[j])], int)
        reasons = sorted({str(cands.reason[j]) for j in good})
        return None, f"every passed candidate failed: {'; '.join(reasons)}", checks_order


# --------------------------------------------------------------------------- the planner

@dataclass
class PlanResult:
    """What a plan returns (:meth:`GraspPlanner.plan`).

    Attributes:
        grasp: ``(7,)`` the chosen grasp ``(x, q)`` in F_S, or ``None`` when declined.
        declined: why no grasp was chosen (``None`` when one was).
        record: the view's :class:`Candidates`; its columns read as ``candidates`` (its
            ``poses``), ``proposed``, ``stage``, ``log_prob``, ``passed``, ``reason``,
            ``score``, ``backoff``, one row per candidate.
        order: indices of the candidates in the planner's preference, the chosen one first
            (the passed ones by rank, then the failed in the checks' order).
        chosen: index of the chosen candidate (``None`` when declined).
        preset: the preset's name; preset_json: its whole configuration, as JSON.
        seconds: wall-clock seconds of each stage, and ``total``.
        points: the cloud planned on.
    """

    grasp: np.ndarray | None
    declined: str | None
    record: Candidates
    order: np.ndarray
    chosen: int | None
    preset: str
    preset_json: str
    seconds: dict[str, float]
    points: np.ndarray

    candidates = property(lambda self: self.record.poses)
    proposed = property(lambda self: self.record.proposed)
    stage = property(lambda self: self.record.stage)
    log_prob = property(lambda self: self.record.log_prob)
    passed = property(lambda self: self.record.passed)
    reason = property(lambda self: self.record.reason)
    score = property(lambda self: self.record.score)
    backoff = property(lambda self: self.record.backoff)

    def ranked(self) -> np.ndarray:
        """The candidates ``(K, 7)`` in preference order, the chosen first; none if declined."""
        return self.candidates[self.order] if self.grasp is not None else np.zeros((0, 7))

    def require(self) -> np.ndarray:
        """The grasp, or :class:`PlannerDeclined` naming why there is none."""
        if self.grasp is None:
            raise PlannerDeclined(f"the planner declined the view: {self.declined}")
        return self.grasp

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every field as NumPy arrays (strings as unicode arrays), for ``np.savez``."""
        return {"grasp": (np.full(7, np.nan) if self.grasp is None else self.grasp),
                "declined": np.array(self.declined or ""),
                "candidates": self.candidates, "proposed": self.proposed,
                "stage": self.stage.astype(str), "log_prob": self.log_prob,
                "passed": self.passed, "reason": self.reason.astype(str), "score": self.score,
                "backoff": self.backoff, "order": self.order,
                "chosen": np.array(-1 if self.chosen is None else self.chosen),
                "preset": np.array(self.preset), "preset_json": np.array(self.preset_json),
                "seconds": np.array([self.seconds.get(k, np.nan) for k in self.seconds]),
                "seconds_stages": np.array(list(self.seconds)), "points": self.points}


class GraspPlanner:
    """A planner pipeline built from a preset and a trained model (module notes).

    Build one with :func:`load_planner`. ``plan(points, seed)`` and ``plan_depth(depth,
    intrinsics, camera_pose, seed)`` return a :class:`PlanResult`; ``seed`` is an int or a
    ``numpy.random.Generator`` (the clutter-removal harness hands its stream). The planner
    keeps its networks between calls; ``close()`` frees the arm world of a reachability check.
    """

    def __init__(self, preset: PlannerPreset, model=None, *, ranker=None,
                 label: str | None = None) -> None:
        if preset.needs_model and model is None:
            raise PresetError(f"preset {preset.name!r} needs a trained model (its proposer "
                              f"{preset.proposer!r} reads one)")
        self.preset, self.model = preset, model
        self.preset_json = json.dumps(preset.to_dict())
        self.label = label or preset.name
        self.proposers = [{"map": MapProposer, "sample": SampleProposer,
                           "heuristic": HeuristicProposer}.get(preset.proposer, BestOfProposer)
                          (preset)]
        if preset.vertical_copies > 0:
            self.proposers.append(VerticalCopies(preset.vertical_copies))
        self.checks: list = []
        if preset.collision_check:
            self.checks.append(CollisionCheck(occupancy=preset.occupancy_check,
                                              backoff=preset.backoff))
        if preset.empty_check:
            self.checks.append(EmptyCheck())
        if preset.twin_check:
            self.checks.append(TwinCheck(preset.twin_density))
        self.ranker = None
        if preset.ranker is not None:
            if ranker is None:
                raise PresetError(f"preset {preset.name!r} names the ranker {preset.ranker!r}, "
                                  "which was not loaded")
            self.ranker = RankerScore(ranker, clearance=preset.ranker_clearance)
        deferred = ([WidthCheck()] if preset.width_check else []) + \
            ([ReachCheck()] if preset.reachability else [])
        self.chooser = Chooser(deferred, ranked=self.ranker is not None,
                               min_score=preset.ranker_min_score, fallback=preset.fallback)

    @property
    def name(self) -> str:
        return self.label

    def stages(self) -> list[str]:
        """The stages in the order they run."""
        return ([p.name for p in self.proposers] + [c.name for c in self.checks]
                + ([self.ranker.name] if self.ranker else [])
                + [c.name for c in self.chooser.deferred] + [self.chooser.name])

    def plan_cloud(self, points: np.ndarray, rng: np.random.Generator) -> PlanResult:
        """The pipeline on a cloud made ready for planning (2,048 object points, as the
        package's perception makes them), with the generator ``rng``."""
        seconds: dict[str, float] = {}
        t_all = time.perf_counter()
        view = View(points, self.model)
        cands = Candidates.empty()
        for stage in self.proposers:
            t0 = time.perf_counter()
            cands = stage(view, rng, cands)
            seconds[stage.name] = time.perf_counter() - t0
        for stage in self.checks + ([self.ranker] if self.ranker else []):
            t0 = time.perf_counter()
            stage(view, cands)
            seconds[stage.name] = time.perf_counter() - t0
        t0 = time.perf_counter()
        chosen, declined, order = self.chooser(view, cands, rng)
        seconds["choose"] = time.perf_counter() - t0
        seconds["total"] = time.perf_counter() - t_all
        return PlanResult(
            grasp=None if chosen is None else cands.poses[chosen].copy(), declined=declined,
            record=cands, order=order, chosen=chosen, preset=self.preset.name,
            preset_json=self.preset_json, seconds=seconds, points=np.asarray(points))

    def plan(self, points: np.ndarray, seed: int | np.random.Generator | None = 0
             ) -> PlanResult:
        """Plan on a cloud ``(N, 3)`` in F_S: points outside the workspace and on the table are
        dropped and the rest resampled to 2,048 (kept as they are when they are exactly that)."""
        from sbi_grasp.perception import prepare_cloud

        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        return self.plan_cloud(prepare_cloud(points, rng), rng)

    def plan_depth(self, depth: np.ndarray, intrinsics, camera_pose,
                   seed: int | np.random.Generator | None = 0) -> PlanResult:
        """Plan on a depth image in metres (:func:`sbi_grasp.perception.cloud_from_depth`:
        ``intrinsics`` ``(fx, fy, cx, cy)`` or ``K``, ``camera_pose`` the camera in F_S as
        ``(x, y, z, qx, qy, qz, qw)`` or ``(4, 4)``, OpenCV axes)."""
        from sbi_grasp.perception import cloud_from_depth

        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        return self.plan_cloud(cloud_from_depth(depth, intrinsics, camera_pose, rng=rng), rng)

    def close(self) -> None:
        for check in self.chooser.deferred:
            close = getattr(check, "close", None)
            if close is not None:
                close()


def planner_spec(spec: str) -> tuple[str | None, str | None, str | None]:
    """``"MODEL[:PRESET]"`` or a preset file → ``(model, preset, preset_file)``."""
    if spec.endswith(".json"):
        return None, None, spec
    if ":" not in spec:
        return spec, None, None
    model, _, preset = spec.rpartition(":")
    return model, preset or None, None


@dataclass(frozen=True)
class ResolvedPlanner:
    """What a planner spec names, read without loading a network: its row label (``MODEL:
    PRESET``), the preset, the model folder (``None`` for the heuristic) and the ranker file."""

    label: str
    preset: PlannerPreset
    root: Path | None
    ranker: Path | None

    def digest(self) -> str:
        """:meth:`PlannerPreset.digest`, the ranker counted by its file's bytes."""
        import hashlib

        if self.ranker is None:
            return self.preset.digest()
        return self.preset.digest(hashlib.sha256(self.ranker.read_bytes()).hexdigest())


def model_presets(model: str | Path | None) -> tuple[str, dict[str, PlannerPreset], Path | None]:
    """``(default name, presets, model folder or None)`` of a model name or folder."""
    from inference.models_store import SHIPPED, shipped_model_dir

    if model == "heuristic":
        default, presets = read_presets(heuristic_presets_path())
        return default, presets, None
    name = "packed_6dof" if model is None else os.fspath(model)
    root = shipped_model_dir(name) if name in SHIPPED else Path(name)
    if not root.is_dir():
        raise FileNotFoundError(f"no model {name!r}: neither a shipped model ({', '.join(SHIPPED)}"
                                f", heuristic) nor a folder")
    table = root / "planner.json"
    if table.is_file():
        default, presets = read_presets(table)
    else:
        default, presets = read_presets(None, GENERIC_PRESETS)
    return default, presets, root


def resolve_planner(model: str | Path | None = "packed_6dof", preset: str | None = None, *,
                    preset_file: str | Path | None = None) -> ResolvedPlanner:
    """The preset a model and preset name (or a preset file) name, checked (:func:`load_planner`
    takes the same arguments); nothing is loaded but JSON."""
    if preset_file is not None:
        if preset is not None:
            raise PresetError("give a preset name or a preset file, not both")
        model = preset_file_model(preset_file) or model
        _, presets, root = model_presets(model)
        _, chosen = read_preset_file(preset_file, presets)
    else:
        default, presets, root = model_presets(model)
        name = default if preset is None else preset
        if name not in presets:
            raise PresetError(f"no preset {name!r} of {model or 'packed_6dof'} (presets: "
                              f"{', '.join(presets)})")
        chosen = presets[name]
    if root is None and chosen.needs_model:
        raise PresetError(f"preset {chosen.name!r}: the proposer {chosen.proposer!r} reads a "
                          "trained model, and the heuristic has none (its proposer is "
                          "'heuristic')")
    ranker = None
    if chosen.ranker is not None:
        ranker = Path(chosen.ranker)
        if not ranker.is_absolute() and root is not None:
            ranker = root / ranker
        if not ranker.is_file():
            raise PresetError(f"preset {chosen.name!r}: no ranker file {ranker}")
    label = f"{'packed_6dof' if model is None else os.fspath(model)}:{chosen.name}"
    return ResolvedPlanner(label, chosen, root, ranker)


def load_planner(model: str | Path | None = "packed_6dof", preset: str | None = None, *,
                 preset_file: str | Path | None = None, device=None) -> GraspPlanner:
    """A :class:`GraspPlanner` of a model and one of its presets.

    Args:
        model: a shipped model (``packed_6dof``, ``packed_6dof_topdown``, ``topdown_4dof``),
            ``heuristic`` (no model), or a run directory or model folder; ``None`` and the
            default: ``packed_6dof``.
        preset: the preset's name (default: the model's default preset; ``planner.json``).
        preset_file: a file of one preset (:mod:`inference.presets`) instead of ``preset``;
            its ``model`` key, when there is one, names the model.
        device: where networks and candidates live (default: ``$SBI_GRASP_DEVICE`` or cpu).

    Raises:
        PresetError: an unknown preset, or a preset file with an unknown key or a bad value.
    """
    r = resolve_planner(model, preset, preset_file=preset_file)
    trained = ranker = None
    if r.preset.needs_model:
        from inference.models_store import load_trained

        trained = load_trained(r.root, device=device)
    if r.ranker is not None:
        from inference.ranker import check_ranker_model, load_ranker

        ranker = load_ranker(r.ranker)
        check_ranker_model(ranker, trained.occupancy)
        ranker = ranker.to(next(trained.occupancy.parameters()).device)
    return GraspPlanner(r.preset, trained, ranker=ranker, label=r.label)


class ProtocolPlanner:
    """A :class:`GraspPlanner` as the clutter-removal harness calls it (:mod:`sbi_grasp.
    evaluation`): ``plan(points, rng)`` returns the candidates in preference order (none when
    the view is declined), and ``last`` the scalar facts of that plan."""

    def __init__(self, planner: GraspPlanner) -> None:
        self.planner, self.name = planner, planner.name
        self.last: dict[str, Any] = {}

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        res = self.planner.plan_cloud(points, rng)
        c = res.chosen
        scored = np.isfinite(res.score)
        self.last = {"candidates": int(len(res.candidates)), "passed": int(res.passed.sum()),
                     "declined": res.declined, "ranked": int(scored.sum()),
                     "top_score": float(res.score[scored].max()) if scored.any() else None,
                     **{f"seconds_{k}": float(v) for k, v in res.seconds.items()}}
        if c is not None:
            self.last.update(chosen_stage=str(res.stage[c]), chosen_reason=str(res.reason[c]),
                             chosen_backoff=float(res.backoff[c]), chosen_index=int(c),
                             chosen_score=(float(res.score[c]) if np.isfinite(res.score[c])
                                           else None))
        return res.ranked()

    def close(self) -> None:
        self.planner.close()


class EvaluationPlanners:
    """The planners of an evaluation's rows by spec (``MODEL[:PRESET]``, a preset file, or
    ``oracle``): picklable, so worker processes build their own.

    Args:
        oracle_candidates: candidates the oracle tries per view.
        oracle_from: a planner spec whose ranked candidates the oracle tries first.
    """

    def __init__(self, oracle_candidates: int = 50, oracle_from: str | None = None) -> None:
        self.oracle_candidates, self.oracle_from = int(oracle_candidates), oracle_from

    def build(self, spec: str):
        if spec == "oracle":
            from sbi_grasp.evaluation import OraclePlanner

            first = None if self.oracle_from is None else self.build(self.oracle_from)
            return OraclePlanner(self.oracle_candidates, planner=first)
        model, preset, preset_file = planner_spec(spec)
        return ProtocolPlanner(load_planner(model, preset, preset_file=preset_file))

    def __call__(self, variant):
        return self.build(variant.planner)

    def variants(self, specs) -> list:
        """The rows of ``specs`` (repeats dropped), each with its preset and digest; a spec
        that names no planner is refused here, before anything runs."""
        from sbi_grasp.evaluation import Variant

        rows = []
        for spec in dict.fromkeys(specs):
            if spec == "oracle":
                digest = None
                if self.oracle_from is not None:
                    model, preset, preset_file = planner_spec(self.oracle_from)
                    digest = resolve_planner(model, preset, preset_file=preset_file).digest()
                rows.append(Variant("oracle", "oracle", None, digest))
                continue
            model, preset, preset_file = planner_spec(spec)
            r = resolve_planner(model, preset, preset_file=preset_file)
            rows.append(Variant(r.label, spec, r.preset.to_dict(), r.digest()))
        keys = [v.key for v in rows]
        for k in keys:
            if keys.count(k) > 1:
                raise PresetError(f"two --planner specs name the same row {k!r}")
        return rows
