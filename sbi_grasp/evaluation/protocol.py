"""Clutter removal: the benchmark of VGN, GIGA and the paper's Table I, one round at a time.

One round: ``n_objects`` objects of the evaluation set (VGN's packed/test, never trained on) are
placed as a packed (or pile) scene; then, repeatedly, a noisy depth image is taken from a
sampled viewpoint, the planner proposes ranked grasps for the point cloud, the first is
executed, and the grasped object is removed. The scene evolves between attempts (objects a
failed grasp pushes stay pushed; objects that leave the workspace are removed and not counted as
cleared). A round stops when the table is empty (``cleared``), the point cloud is empty
(``empty_cloud``), the planner returns nothing (``no_grasp``), after ``max_attempts`` attempts
(``max_attempts``) or after ``max_consecutive_failures`` failed attempts in a row (``failures``;
VGN uses 2). A planner that raises is recorded as an attempt with the outcome ``planner_error``
(and its message); it counts as a failed attempt, and the round goes on with a new view.

Random numbers (common random numbers across planners). The round ``r`` of seed ``s`` owns the
root ``SeedSequence(s, spawn_key=(r,))`` and four children of it, one per purpose:

* ``scene`` (child 0): the scene z ~ p(z) of the round;
* ``view`` (child 1), attempt ``k``: the camera pose;
* ``noise`` (child 2), attempt ``k``: the depth-noise draw and the cloud's resampling;
* ``planner`` (child 3), attempt ``k``: the generator handed to the planner.

Every planner of a run therefore sees the same scenes, and for the same (seed, round, attempt)
the same camera pose and the same depth noise, whatever the planners before it drew. (The
clouds differ once the scenes diverge: a planner that removed another object sees another
table.)

Dynamics (``dynamics``): ``"vgn"``, the benchmark's own contact parameters (VGN's hand and
object URDFs: finger–object lateral friction 1.0, the fingers' spinning friction 0.1, 20 N per
finger; :meth:`~sbi_grasp.sim.scene.Scene.use_dynamics`), or ``"prior"``, the scene's draw of
z ~ p(z) as in training. Contact rule (``allow_contact``): strict by default (any contact of the
hand on the approach fails the grasp); ``True`` is VGN's clutter-removal rule, where a hand that
touches something on the approach stops there and still closes.

* GSR = successful grasps / attempts, pooled over rounds;
* DR  = objects removed / objects placed, pooled over rounds (objects *placed*, not
  requested: VGN's placement budget often places fewer than asked).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sbi_grasp.sim.scene import DYNAMICS, SCENARIOS, check_dynamics, check_scenario

__all__ = ["Planner", "TrialPlanner", "FunctionPlanner", "ClutterConfig", "AttemptRecord",
           "RoundRecord", "SeedResult", "RoundStreams", "summarize_rounds", "run_round",
           "clutter_removal", "replay_run", "ReplayedAttempt", "STOP_REASONS", "SCENARIOS",
           "DYNAMICS", "PLANNER_ERROR", "execute_in_place", "observe_round_view"]

STOP_REASONS = ("cleared", "empty_cloud", "no_grasp", "failures", "max_attempts")
#: Outcome of an attempt whose planner raised.
PLANNER_ERROR = "planner_error"


@runtime_checkable
class Planner(Protocol):
    """Anything that turns a point cloud into ranked grasps."""

    name: str

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranked grasps ``(K, 7)`` (best first) for ``points (2048, 3)``; ``K = 0`` for none."""
        ...


@runtime_checkable
class TrialPlanner(Protocol):
    """A planner that may try grasps in a copy of the simulator before answering (the oracle).

    ``trial(grasps (K, 7)) -> success (K,)`` runs each grasp from the current state of the
    round's world and restores it, under the round's dynamics and contact rule.
    """

    name: str

    def plan_with_trials(self, points: np.ndarray, rng: np.random.Generator,
                         trial: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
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
    """Settings of the clutter-removal protocol.

    Args:
        n_objects: objects requested per round.
        rounds: rounds per seed.
        objects: the object set (a folder or a name, see ``object_set``).
        split: which split of the object set.
        placement_attempts: the placement budget (VGN: 12).
        max_consecutive_failures: failed attempts in a row that end a round (VGN: 2).
        max_attempts: attempts that end a round.
        depth_noise: ``"dex"`` or ``"none"``.
        scenario: ``"packed"`` or ``"pile"``.
        dynamics: ``"vgn"`` (the benchmark's contact parameters) or ``"prior"`` (z ~ p(z)).
        allow_contact: VGN's contact rule (a hand touching something on the approach still
            closes) instead of the strict one.
    """

    n_objects: int = 5
    rounds: int = 100
    objects: str | None = None
    split: str = "test"
    placement_attempts: int = 12
    max_consecutive_failures: int = 2
    max_attempts: int = 15
    depth_noise: str = "dex"
    scenario: str = "packed"
    dynamics: str = "vgn"
    allow_contact: bool = False

    def __post_init__(self) -> None:
        if self.n_objects < 1 or self.rounds < 1:
            raise ValueError("n_objects and rounds must be ≥ 1")
        if self.max_consecutive_failures < 1 or self.max_attempts < 1:
            raise ValueError("max_consecutive_failures and max_attempts must be ≥ 1")
        if self.depth_noise not in ("dex", "none"):
            raise ValueError(f"depth_noise must be 'dex' or 'none', got {self.depth_noise!r}")
        check_scenario(self.scenario)
        check_dynamics(self.dynamics)
        if not isinstance(self.allow_contact, bool):
            raise TypeError(f"allow_contact must be a bool, got {self.allow_contact!r}")

    @property
    def contact_rule(self) -> str:
        """``"allow-contact"`` (VGN's clutter-removal rule) or ``"strict"``."""
        return "allow-contact" if self.allow_contact else "strict"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClutterConfig:
        """The inverse of :meth:`to_dict` (a stored run's ``config``; keys it lacks default)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class AttemptRecord:
    """One attempt of a round.

    Attributes:
        camera_pose: ``(7,)`` the camera in F_S, position and scalar-last quaternion.
        grasp: ``(7,)`` the executed grasp, ``None`` when the planner raised.
        outcome: ``"success"``, ``"failure"`` or ``"planner_error"``.
        reason: the simulator's reason (``REASONS``) or the planner's error message.
        lifted: name of the object lifted, ``None`` if none.
        plan_seconds: wall-clock time of the planner.
        info: what the planner reports about the attempt (e.g. the oracle's trials).
        aimed: name of the object the grasp was aimed at (the one whose collision shape holds
            or lies nearest its TCP when it was executed, :meth:`Scene.nearest_object`),
            ``None`` without a grasp (and in records written before it was kept).
    """

    camera_pose: list[float]
    grasp: list[float] | None
    outcome: str
    reason: str
    lifted: str | None
    plan_seconds: float
    info: dict[str, Any] = field(default_factory=dict)
    aimed: str | None = None

    @property
    def success(self) -> bool:
        return self.outcome == "success"


@dataclass
class RoundRecord:
    """Bookkeeping of one round: the objects placed and every attempt."""

    placed: int
    attempts: list[AttemptRecord] = field(default_factory=list)
    stop: str = ""
    objects: list[str] = field(default_factory=list)

    @property
    def n_attempts(self) -> int:
        return len(self.attempts)

    @property
    def successes(self) -> int:
        return sum(a.success for a in self.attempts)

    @property
    def removed(self) -> int:
        """Objects removed by successful grasps."""
        return self.successes

    @property
    def plan_seconds(self) -> list[float]:
        return [a.plan_seconds for a in self.attempts]

    def to_dict(self) -> dict[str, Any]:
        return {"placed": self.placed, "n_attempts": self.n_attempts,
                "successes": self.successes, "removed": self.removed, "stop": self.stop,
                "objects": list(self.objects), "attempts": [asdict(a) for a in self.attempts]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RoundRecord:
        return cls(placed=int(d["placed"]), stop=str(d["stop"]),
                   objects=[str(o) for o in d.get("objects", [])],
                   attempts=[AttemptRecord(**a) for a in d["attempts"]])


@dataclass
class SeedResult:
    gsr: float
    dr: float
    rounds: list[RoundRecord]
    plan_seconds_median: float

    def to_dict(self) -> dict[str, Any]:
        return {"gsr": self.gsr, "dr": self.dr, "plan_seconds_median": self.plan_seconds_median,
                "rounds": [r.to_dict() for r in self.rounds]}


def summarize_rounds(rounds: Sequence[RoundRecord]) -> SeedResult:
    """Pooled GSR and DR of a list of rounds (see the module docstring)."""
    attempts = sum(r.n_attempts for r in rounds)
    successes = sum(r.successes for r in rounds)
    placed = sum(r.placed for r in rounds)
    removed = sum(r.removed for r in rounds)
    times = [t for r in rounds for t in r.plan_seconds]
    return SeedResult(gsr=successes / attempts if attempts else 0.0,
                      dr=removed / placed if placed else 0.0, rounds=list(rounds),
                      plan_seconds_median=float(np.median(times)) if times else float("nan"))


class RoundStreams:
    """The independent random streams of one round (see the module docstring)."""

    SCENE, VIEW, NOISE, PLANNER = range(4)

    def __init__(self, seed: int, round_index: int) -> None:
        root = np.random.SeedSequence(int(seed), spawn_key=(int(round_index),))
        self._children = root.spawn(4)

    def _child(self, which: int, *key: int) -> np.random.Generator:
        ss = self._children[which]
        return np.random.default_rng(
            np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, *key)))

    def scene(self) -> np.random.Generator:
        return self._child(self.SCENE)

    def view(self, attempt: int) -> np.random.Generator:
        return self._child(self.VIEW, attempt)

    def noise(self, attempt: int) -> np.random.Generator:
        return self._child(self.NOISE, attempt)

    def planner(self, attempt: int) -> np.random.Generator:
        return self._child(self.PLANNER, attempt)


def _build(world, objects, rng: np.random.Generator, config: ClutterConfig):
    from sbi_grasp.sim.scene import build_scene

    return build_scene(world, objects, rng, n_objects=config.n_objects,
                       placement_attempts=config.placement_attempts, scenario=config.scenario)


def run_round(world, planner: Planner, objects, streams: RoundStreams | np.random.Generator,
              config: ClutterConfig, *, execute: Callable | None = None,
              settle_steps: int = 120) -> RoundRecord:
    """One clutter-removal round on ``world`` (see the module docstring).

    Args:
        world: the world to build the round's scene in (reset first).
        planner: a :class:`Planner` or a :class:`TrialPlanner`.
        objects: the object set.
        streams: the round's random streams; a ``Generator`` seeds them from one draw.
        config: the protocol.
        execute: ``(scene, grasp (7,)) -> (success, reason, grasped_body)``; the default
            executes the grasp in the simulator and leaves the world as the grasp left it.
        settle_steps: physics steps after each attempt (the grasped object removed first).
    """
    from sbi_grasp.geometry import matrix_to_quat
    from sbi_grasp.perception import EmptyCloudError
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, NoNoise, sample_viewpoint

    if isinstance(streams, np.random.Generator):
        streams = RoundStreams(int(streams.integers(2**31 - 1)), 0)
    scene = _build(world, objects, streams.scene(), config)
    dynamics = scene.use_dynamics(config.dynamics)
    record = RoundRecord(placed=scene.latent.n_objects, objects=list(scene.latent.object_names))
    intr = CameraIntrinsics()
    noise = DexNoise() if config.depth_noise == "dex" else NoNoise()
    sim = None
    if execute is None or isinstance(planner, TrialPlanner):
        from sbi_grasp.sim.gripper import GraspSimulator

        sim = GraspSimulator(world)
    if execute is None:
        def execute(scene, grasp):
            return execute_in_place(sim, scene, grasp, dynamics, config.allow_contact)

    def trial(grasps: np.ndarray) -> np.ndarray:
        out = sim.execute(np.asarray(grasps, float).reshape(-1, 7), scene.object_ids,
                          allow_contact=config.allow_contact, **dynamics)
        return np.asarray(out.success, bool)

    consecutive = 0
    while True:
        _drop_fallen(scene)
        if not scene.object_ids:
            record.stop = "cleared"
            break
        k = record.n_attempts
        if k >= config.max_attempts:
            record.stop = "max_attempts"
            break
        T_world_cam = sample_viewpoint(streams.view(k))
        try:
            points = _observe(world, intr, noise, T_world_cam, streams.noise(k))
        except EmptyCloudError:
            record.stop = "empty_cloud"
            break
        camera_pose = [float(v) for v in (*T_world_cam[:3, 3],
                                          *matrix_to_quat(T_world_cam[:3, :3]))]
        t0 = time.perf_counter()
        try:
            if isinstance(planner, TrialPlanner):
                grasps = planner.plan_with_trials(points, streams.planner(k), trial)
            else:
                grasps = planner.plan(points, streams.planner(k))
            grasps = np.asarray(grasps, dtype=float).reshape(-1, 7)
        except Exception as err:  # noqa: BLE001 - a planner's failure is a recorded outcome
            seconds = time.perf_counter() - t0
            record.attempts.append(AttemptRecord(
                camera_pose=camera_pose, grasp=None, outcome=PLANNER_ERROR,
                reason=f"{type(err).__name__}: {err}", lifted=None, plan_seconds=seconds))
            consecutive += 1
            if consecutive >= config.max_consecutive_failures:
                record.stop = "failures"
                break
            continue
        seconds = time.perf_counter() - t0
        if len(grasps) == 0:
            record.stop = "no_grasp"
            break
        info = _planner_info(planner)
        grasp = np.asarray(grasps[0], float)
        aimed = scene.nearest_object(grasp[:3])
        aimed = None if aimed is None else scene.specs[aimed].name
        success, reason, body = execute(scene, grasp)
        lifted = scene.specs[body].name if success and body in scene.specs else None
        if success:  # the lifted object leaves before the rest settles under gravity
            scene.remove_object(body)
        world.step(settle_steps)
        record.attempts.append(AttemptRecord(
            camera_pose=camera_pose, grasp=[float(v) for v in grasp],
            outcome="success" if success else "failure", reason=str(reason), lifted=lifted,
            plan_seconds=seconds, info=info, aimed=aimed))
        if success:
            consecutive = 0
        else:
            consecutive += 1
            if consecutive >= config.max_consecutive_failures:
                record.stop = "failures"
                break
    return record


def _planner_info(planner) -> dict[str, Any]:
    """The scalar facts a planner reports about its last call (``last`` and ``last_info``)."""
    info: dict[str, Any] = {}
    for name in ("last", "last_info"):
        facts = getattr(planner, name, None)
        if isinstance(facts, dict):
            info.update({k: (v.item() if isinstance(v, np.generic) else v)
                         for k, v in facts.items()
                         if isinstance(v, bool | int | float | str | np.generic) or v is None})
    return info


def _observe(world, intr, noise, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The cloud of one view: depth rendered from ``T_world_cam``, noised, back-projected."""
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.camera import render_depth

    return point_cloud(noise.apply(render_depth(world, intr, T_world_cam), rng), intr.K,
                       T_world_cam, rng)


def observe_round_view(config: ClutterConfig, streams: RoundStreams, objects=None) -> np.ndarray:
    """The cloud ``(2048, 3)`` the first attempt of a round sees (its scene built in a world of
    its own, its viewpoint and depth noise drawn from the round's streams), as a planner in
    :func:`run_round` receives it."""
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, NoNoise, sample_viewpoint
    from sbi_grasp.sim.world import World

    if objects is None:
        objects = object_set(config.objects, split=config.split)
    noise = DexNoise() if config.depth_noise == "dex" else NoNoise()
    with World() as world:
        _build(world, objects, streams.scene(), config)
        return _observe(world, CameraIntrinsics(), noise, sample_viewpoint(streams.view(0)),
                        streams.noise(0))


def _drop_fallen(scene) -> None:
    """Remove objects that left the workspace (knocked off the table)."""
    from sbi_grasp.geometry import Workspace

    ws = Workspace()
    for body in list(scene.object_ids):
        pos, _ = scene.world.body_pose(body)
        if not ws.contains(pos, atol=0.02) or pos[2] < ws.table_height - 0.02:
            scene.remove_object(body)


def execute_in_place(sim, scene, grasp: np.ndarray, dynamics: dict[str, float],
                      allow_contact: bool) -> tuple[bool, str, int]:
    """Execute one grasp and leave the world as it left it (the caller removes and settles)."""
    from sbi_grasp.sim.gripper import REASONS

    out = sim.execute(grasp[None], scene.object_ids, keep_state=True,
                      allow_contact=allow_contact, **dynamics)
    return bool(out.success[0]), REASONS[int(out.reason[0])], int(out.grasped[0])


@dataclass
class ReplayedAttempt:
    """One attempt of a stored run, rebuilt: the world as it was when the attempt planned.

    Attributes:
        row: the run's row (variant key). seed, round, index: which attempt.
        attempt: the stored attempt (``grasp``, ``outcome``, ``reason``, ``aimed``, …).
        scene: the rebuilt scene, before the attempt's grasp.
        points: the view's cloud, rendered again from the stored camera pose with the
            round's depth-noise stream.
    """

    row: str
    seed: int
    round: int
    index: int
    attempt: dict
    scene: Any
    points: np.ndarray


def replay_run(summary: dict, objects=None, *, settle_steps: int = 120):
    """Rebuild every attempt of a stored ``evaluate`` summary, in order (a generator).

    Each round's scene is built again from its stream, and for each recorded attempt the view
    is rendered again and yielded as a :class:`ReplayedAttempt`; when the consumer asks for
    the next one, the recorded grasp is executed as the protocol executes it (the lifted object
    removed, the rest settled), so the next attempt sees the world it saw in the run. The
    replay is exact as long as the simulator is (the same build, the same machine): a replayed
    outcome that differs from the recorded one is counted in the generator's return value.

    Args:
        summary: the JSON of ``sbi-grasp evaluate --out``, loaded.
        objects: the object set (default: the run's ``config.objects`` and ``split``).
        settle_steps: physics steps after each attempt (as :func:`run_round`).
    """
    from sbi_grasp.geometry import pose_matrix
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, NoNoise
    from sbi_grasp.sim.gripper import GraspSimulator
    from sbi_grasp.sim.world import World

    config = ClutterConfig.from_dict(summary["config"])
    if objects is None:
        objects = object_set(config.objects, split=config.split)
    noise = DexNoise() if config.depth_noise == "dex" else NoNoise()
    intr, differ = CameraIntrinsics(), 0
    with World() as world:
        for row, result in summary["results"].items():
            for seed in result["seeds"]:
                for rnd in seed["rounds"]:
                    streams = RoundStreams(seed["seed"], rnd["round"])
                    scene = _build(world, objects, streams.scene(), config)
                    dynamics = scene.use_dynamics(config.dynamics)
                    sim = GraspSimulator(world)  # after the build, which resets the world
                    for k, a in enumerate(rnd["attempts"]):
                        _drop_fallen(scene)
                        if a.get("grasp") is None:
                            continue
                        cam = np.asarray(a["camera_pose"], float)
                        points = _observe(world, intr, noise, pose_matrix(cam[:3], cam[3:]),
                                          streams.noise(k))
                        yield ReplayedAttempt(row, int(seed["seed"]), int(rnd["round"]), k, a,
                                              scene, points)
                        lifted, _, body = execute_in_place(
                            sim, scene, np.asarray(a["grasp"], float), dynamics,
                            config.allow_contact)
                        differ += lifted != (a["outcome"] == "success")
                        if lifted:
                            scene.remove_object(body)
                        world.step(settle_steps)
    return differ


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
            rounds.append(run_round(world, planner, objects, RoundStreams(seed, r), config))
    return summarize_rounds(rounds)
