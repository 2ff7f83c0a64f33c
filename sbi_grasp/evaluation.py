"""Clutter removal in the packed scenario: the benchmark of VGN, GIGA and the paper's Table I.

One round: ``n_objects`` objects of the evaluation set (VGN's packed/test, never trained on) are
placed as a packed scene; then, repeatedly, a noisy depth image is taken from a sampled
viewpoint, the planner proposes ranked grasps for the point cloud, the first is executed, and the
grasped object is removed. The scene evolves between attempts (objects a failed grasp pushes stay
pushed; objects that leave the workspace are removed and not counted as cleared). A round stops
when the table is empty (``cleared``), the point cloud is empty (``empty_cloud``), the planner
returns nothing (``no_grasp``), or after ``max_consecutive_failures`` failed attempts in a row
(``failures``; VGN uses 2).

* GSR = successful grasps / attempts, over all rounds of a seed;
* DR  = objects removed / objects placed, over all rounds of a seed (objects *placed*, not
  requested: VGN's placement budget often places fewer than asked).

Results are reported as mean ± standard deviation over seeds, with the planning time per grasp.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Planner", "FunctionPlanner", "ClutterConfig", "RoundRecord", "SeedResult",
           "summarize_rounds", "run_round", "clutter_removal", "STOP_REASONS"]

STOP_REASONS = ("cleared", "empty_cloud", "no_grasp", "failures", "max_attempts")


@runtime_checkable
class Planner(Protocol):
    """Anything that turns a point cloud into ranked grasps."""

    name: str

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranked grasps ``(K, 7)`` (best first) for ``points (2048, 3)``; ``K = 0`` for none."""
        ...


class FunctionPlanner:
    """Wrap a callable ``(points, rng) -> grasps (K, 7)`` as a :class:`Planner`."""

    def __init__(self, name: str, fn: Callable[[np.ndarray, np.random.Generator], np.ndarray]):
        self.name = name
        self.fn = fn

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.asarray(self.fn(points, rng), dtype=float).reshape(-1, 7)


@dataclass(frozen=True)
class ClutterConfig:
    """Settings of the clutter-removal protocol."""

    n_objects: int = 5
    rounds: int = 100
    objects: str | None = None
    split: str = "test"
    placement_attempts: int = 12
    max_consecutive_failures: int = 2
    max_attempts: int = 15
    depth_noise: str = "dex"

    def __post_init__(self) -> None:
        if self.n_objects < 1 or self.rounds < 1:
            raise ValueError("n_objects and rounds must be ≥ 1")
        if self.max_consecutive_failures < 1:
            raise ValueError("max_consecutive_failures must be ≥ 1")
        if self.depth_noise not in ("dex", "none"):
            raise ValueError(f"depth_noise must be 'dex' or 'none', got {self.depth_noise!r}")


@dataclass
class RoundRecord:
    """Bookkeeping of one round."""

    placed: int
    attempts: int = 0
    successes: int = 0
    removed: int = 0
    stop: str = ""
    plan_seconds: list[float] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)


@dataclass
class SeedResult:
    gsr: float
    dr: float
    rounds: list[RoundRecord]
    plan_seconds_median: float

    def to_dict(self) -> dict[str, Any]:
        return {"gsr": self.gsr, "dr": self.dr, "plan_seconds_median": self.plan_seconds_median,
                "rounds": [asdict(r) for r in self.rounds]}


def summarize_rounds(rounds: Sequence[RoundRecord]) -> SeedResult:
    """GSR and DR of a list of rounds (see the module docstring)."""
    attempts = sum(r.attempts for r in rounds)
    successes = sum(r.successes for r in rounds)
    placed = sum(r.placed for r in rounds)
    removed = sum(r.removed for r in rounds)
    times = [t for r in rounds for t in r.plan_seconds]
    return SeedResult(gsr=successes / attempts if attempts else 0.0,
                      dr=removed / placed if placed else 0.0, rounds=list(rounds),
                      plan_seconds_median=float(np.median(times)) if times else float("nan"))


def run_round(world, planner: Planner, objects, rng: np.random.Generator,
              config: ClutterConfig, *, execute: Callable | None = None,
              settle_steps: int = 120) -> RoundRecord:
    """One clutter-removal round on ``world`` (see the module docstring).

    Args:
        execute: ``(scene, grasp (7,)) -> (success, reason, grasped_body)``; the default
            executes the grasp in the simulator and leaves the world as the grasp left it.
        settle_steps: physics steps after each attempt (the grasped object removed first).
    """
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.camera import (
        CameraIntrinsics,
        DexNoise,
        NoNoise,
        render_depth,
        sample_viewpoint,
    )
    from sbi_grasp.sim.scene import build_scene

    scene = build_scene(world, objects, rng, n_objects=config.n_objects,
                        placement_attempts=config.placement_attempts)
    record = RoundRecord(placed=scene.latent.n_objects)
    intr = CameraIntrinsics()
    noise = DexNoise() if config.depth_noise == "dex" else NoNoise()
    if execute is None:
        from sbi_grasp.sim.gripper import GraspSimulator

        execute = functools.partial(_execute_in_place, GraspSimulator(world))
    consecutive = 0
    while True:
        _drop_fallen(scene)
        if not scene.object_ids:
            record.stop = "cleared"
            break
        if record.attempts >= config.max_attempts:
            record.stop = "max_attempts"
            break
        T_world_cam = sample_viewpoint(rng)
        depth = noise.apply(render_depth(world, intr, T_world_cam), rng)
        try:
            points = point_cloud(depth, intr.K, T_world_cam, rng)
        except ValueError:
            record.stop = "empty_cloud"
            break
        t0 = time.perf_counter()
        grasps = planner.plan(points, rng)
        record.plan_seconds.append(time.perf_counter() - t0)
        if len(grasps) == 0:
            record.stop = "no_grasp"
            break
        success, reason, body = execute(scene, np.asarray(grasps[0], float))
        record.attempts += 1
        if success:  # the lifted object leaves before the rest settles under gravity
            scene.remove_object(body)
        world.step(settle_steps)
        record.reasons.append(reason)
        if success:
            record.successes += 1
            record.removed += 1
            consecutive = 0
        else:
            consecutive += 1
            if consecutive >= config.max_consecutive_failures:
                record.stop = "failures"
                break
    return record


def _drop_fallen(scene) -> None:
    """Remove objects that left the workspace (knocked off the table)."""
    from sbi_grasp.geometry import Workspace

    ws = Workspace()
    for body in list(scene.object_ids):
        pos, _ = scene.world.body_pose(body)
        if not ws.contains(pos, atol=0.02) or pos[2] < ws.table_height - 0.02:
            scene.remove_object(body)


def _execute_in_place(sim, scene, grasp: np.ndarray) -> tuple[bool, str, int]:
    """Execute one grasp and leave the world as it left it (the caller removes and settles)."""
    from sbi_grasp.sim.gripper import REASONS

    out = sim.execute(grasp[None], scene.object_ids, keep_state=True, **scene.grasp_dynamics())
    return bool(out.success[0]), REASONS[int(out.reason[0])], int(out.grasped[0])


def clutter_removal(planner: Planner, config: ClutterConfig, seed: int = 0, *,
                    progress: bool = True) -> SeedResult:
    """Run ``config.rounds`` rounds with one seed; returns GSR, DR and per-round records."""
    from tqdm.auto import tqdm

    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.world import World

    objects = object_set(config.objects, split=config.split)
    rounds = []
    with World() as world:
        for r in tqdm(range(config.rounds), desc=f"{planner.name} seed {seed}", unit="round",
                      disable=not progress):
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(r,)))
            rounds.append(run_round(world, planner, objects, rng, config))
    return summarize_rounds(rounds)
