"""The latent variables z of a scene, their prior p(z) (eq. 17), and packed and pile scenes.

One draw ``z ~ p(z)`` (paper, section IV-A), in the order the random numbers are consumed:

* number of objects ``N ~ Pois(4) + 1`` (or a fixed N; the evaluation protocol uses 5);
* table pose T_ST relative to its nominal pose (centre of the workspace, top at z = 0.05):
  offset ``(x, y) ~ N(0, 0.008²)`` (std 0.008 m) and yaw ``θ_T ~ U(−5°, 5°)`` about z of F_S;
* lateral friction ``μ ~ U(a, b)`` and spinning friction ``γ = ημ``, ``η ~ N(0.002, 0.0001²)``,
  applied to every object with ``changeDynamics`` (the gripper code applies them to the fingers);
  ``(a, b)`` is the friction prior's range (:data:`FRICTION_PRIORS`): the paper's U(1, 2)
  (``"paper"``, :func:`build_scene`'s default) or U(0.5, 2) (``"robust"``, the training
  default, which covers the benchmark's finger–object friction of 1.0 with margin below it; see
  DESIGN.md). Both draw μ with one uniform number, so the two priors give the same scenes and
  differ only in μ and γ;
* finger force ``f ~ U(17.5, 20)`` N per finger (see below);
* ``noise_seed``, the seed of the depth-noise draw, consumed by the camera code;
* then up to ``placement_attempts`` placements, VGN's *packed* procedure
  (``ClutterRemovalSim.generate_packed_scene``): each attempt draws a mesh uniformly from the
  object set, a scale factor from the set's ``scale_range`` (VGN's U(0.7, 0.9)), a position
  ``(u, v) ~ U(−0.07, 0.07)²`` in the table frame F_T (VGN's 0.08..0.22 square of F_S when the
  table is at its nominal pose; the paper's T_TO) and a yaw ``θ_O ~ U(0, 2π)`` about z of F_T.
  The object is put upright with its lowest point 2 mm above the table top and rejected (removed)
  when it is closer than ``clearance`` to an object already placed (a geometric test with
  ``getClosestPoints``, no physics step). Attempts stop when N objects stand or the budget is
  spent. The scene is then settled once: physics is stepped until every object rests (bounded by
  ``settle_max_steps``), and objects whose base lies outside the workspace cube are removed, not
  counted, and the rest settled again. (VGN settles after every placement; objects placed 2 mm
  above the table move by millimetres, so settling once gives the same scenes at a third of the
  cost.) VGN uses 12 attempts, which places about 3.4 of 5 requested
  objects on VGN's packed sets (about 4.9 with 200 attempts); ``n_requested`` and ``n_objects``
  record both.

Pile scenes (``scenario="pile"``, VGN's second benchmark, ``ClutterRemovalSim.
generate_pile_scene``). After the same draws of N, the table pose, μ, γ, f and the noise seed, an
open box without a floor (four walls of 3.9 mm, inner width ``PILE_BOX_INNER_WIDTH`` = 0.252 m,
height 0.13 m: VGN's ``setup/box.urdf`` at its scale 1.3, built here from box primitives) stands
centred on the table, aligned with the table frame. N objects are then dropped one after the
other, each with a mesh drawn uniformly from the set, a scale factor (see below), a uniformly
random orientation and a position ``(u, v) ~ U(−0.05, 0.05)²`` in F_T (VGN's middle third of the
workspace), 0.2 m above the table top; after each drop physics runs until the objects rest
(at most ``PILE_DROP_STEPS`` steps, VGN's 1 s). Then the box is removed, the heap settles and
objects outside the workspace are removed, as for packed scenes. VGN draws the scale factor of
pile objects from U(0.8, 1.0) (``VGN_PILE_SCALE``) instead of the packed U(0.7, 0.9): a set whose
``scale_range`` is that packed default (a :class:`~sbi_grasp.sim.assets.UrdfFolder` as created by
default) is scaled by U(0.8, 1.0) in pile scenes; a set with another range keeps its own. An
object whose largest extent at the largest scale exceeds the box's inner width cannot be dropped
into it and raises ``ValueError`` naming it.

The settled object poses are part of the record, so a scene is rebuilt exactly from its latent
(:meth:`Scene.from_latent`) without re-running the placement.

Finger force. The paper draws the final torque of its 3-finger Robotiq hand from U(35, 40) N·m.
This project uses VGN's free-floating Panda hand, whose two prismatic fingers VGN drives with
position control at the URDF's effort limit, 20 N per finger. We keep the paper's spread (the
bottom of the range at 87.5 % of the top) and VGN's 20 N at the top: ``f ~ U(17.5, 20)`` N per
finger, i.e. a total squeeze of U(35, 40) N between the two fingers, well inside the real Panda
hand's 70 N continuous force. The gripper code passes ``finger_force`` as the motor force limit
of each finger joint.

Friction. Pybullet combines the coefficients of two touching bodies by multiplication; the table
keeps VGN's plane friction ``TABLE_LATERAL_FRICTION = 0.5``, the objects get μ and γ.

Frames. Object poses are the poses of the objects' URDF link frames in F_S, ``(x, y, z, qx, qy,
qz, qw)``; pybullet's base frame is the inertial frame, converted with ``ObjectSpec.T_link_base``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import trimesh

from sbi_grasp.geometry import (
    TABLE_HEIGHT,
    WORKSPACE_SIZE,
    matrix_to_quat,
    pose_inverse,
    pose_matrix,
)
from sbi_grasp.sim.assets import VGN_PACKED_SCALE, ObjectSet, ObjectSpec
from sbi_grasp.sim.world import World

__all__ = [
    "SceneLatent",
    "Scene",
    "build_scene",
    "add_table",
    "TABLE_HALF_EXTENTS",
    "TABLE_LATERAL_FRICTION",
    "PLACEMENT_HALF_WIDTH",
    "DEFAULT_PLACEMENT_ATTEMPTS",
    "SCENARIOS",
    "VGN_PILE_SCALE",
    "PILE_BOX_INNER_WIDTH",
    "PILE_DROP_STEPS",
    "check_scenario",
    "DATA_SCENARIOS",
    "check_data_scenario",
    "scene_scenario",
    "pile_scale_range",
    "DYNAMICS",
    "VGN_DYNAMICS",
    "VGN_GRASP_DYNAMICS",
    "check_dynamics",
    "FRICTION_PRIORS",
    "check_friction_prior",
]

#: Grasp dynamics a scene can be executed under (:meth:`Scene.use_dynamics`).
DYNAMICS = ("vgn", "prior")
#: Ranges ``(a, b)`` of the objects' lateral friction ``μ ~ U(a, b)``, by prior name.
FRICTION_PRIORS = {"paper": (1.0, 2.0), "robust": (0.5, 2.0)}
#: The clutter-removal benchmark's contact parameters, as VGN's URDFs set them: its Panda hand's
#: fingers (``panda/hand.urdf``: lateral friction 1.0, spinning friction 0.1, finger joints'
#: effort limit 20 N) and its objects (``packed/*/X.urdf``: lateral friction 1.0, no spinning
#: friction, i.e. pybullet's 0).
VGN_DYNAMICS = {"finger_force": 20.0, "finger_lateral_friction": 1.0,
                "finger_spinning_friction": 0.1, "object_lateral_friction": 1.0,
                "object_spinning_friction": 0.0}
#: ``GraspSimulator.execute``'s hand keywords under VGN's dynamics (see ``Scene.grasp_dynamics``).
VGN_GRASP_DYNAMICS = {"finger_force": VGN_DYNAMICS["finger_force"],
                      "lateral_friction": VGN_DYNAMICS["finger_lateral_friction"],
                      "spinning_friction": VGN_DYNAMICS["finger_spinning_friction"]}
#: Half-extents (m) of the table box; its top is at z = TABLE_HEIGHT and its bottom at z = 0.
TABLE_HALF_EXTENTS = (0.25, 0.25, TABLE_HEIGHT / 2)
#: Lateral friction of the table (VGN's plane).
TABLE_LATERAL_FRICTION = 0.5
#: Objects are placed with (u, v) ~ U(-w, w)^2 in the table frame (VGN: 0.08..0.22 in F_S).
PLACEMENT_HALF_WIDTH = 0.07
#: VGN's placement budget for packed scenes.
DEFAULT_PLACEMENT_ATTEMPTS = 12
#: The scene layouts :func:`build_scene` can draw.
SCENARIOS = ("packed", "pile")
#: The layouts of a simulated dataset: one of :data:`SCENARIOS` for every scene, or ``mixed``
#: (:func:`scene_scenario`: packed and pile scenes alternate by scene index).
DATA_SCENARIOS = SCENARIOS + ("mixed",)
#: VGN's per-placement scale factor range for pile scenes.
VGN_PILE_SCALE = (0.8, 1.0)
#: Inner width (m) of the open box pile objects are dropped into (VGN's box at scale 1.3).
PILE_BOX_INNER_WIDTH = 0.252
_PILE_WALL = 0.0039
_PILE_BOX_HEIGHT = 0.13
_PILE_DROP_HEIGHT = 0.2
_PILE_DROP_HALF_WIDTH = 0.05
#: Bound on the physics steps after each pile drop (1 s at 240 Hz, VGN's timeout).
PILE_DROP_STEPS = 240
_DROP_GAP = 0.002
_SETTLE_CHECK_STEPS = 10
_TABLE_XY_STD = 0.008
_TABLE_YAW_MAX = math.radians(5.0)
_WORKSPACE_CENTRE = (WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2)


@dataclass(frozen=True)
class SceneLatent:
    """The latent z of one scene, as stored with every sample (JSON-serialisable).

    Attributes:
        object_names: names of the placed objects, ``(n,)``.
        urdf_paths: their URDF paths, ``(n,)``.
        scales: the ``globalScaling`` each was loaded with, ``(n,)``.
        object_poses: settled link-frame poses in F_S, ``(n, 7)`` = ``(x, y, z, qx, qy, qz, qw)``.
        table_pose: ``(x, y, yaw)``, the table frame's offset (m) from the workspace centre and
            its yaw (rad) about z of F_S.
        finger_force: motor force limit of each finger (N).
        lateral_friction: μ of the objects.
        spinning_friction: γ of the objects.
        noise_seed: seed of the depth-noise draw.
        n_requested: number of objects asked for.
        placement_attempts: the placement budget used.
        scenario: the layout, one of :data:`SCENARIOS`.
    """

    object_names: tuple[str, ...]
    urdf_paths: tuple[str, ...]
    scales: tuple[float, ...]
    object_poses: tuple[tuple[float, ...], ...]
    table_pose: tuple[float, float, float]
    finger_force: float
    lateral_friction: float
    spinning_friction: float
    noise_seed: int
    n_requested: int
    placement_attempts: int = DEFAULT_PLACEMENT_ATTEMPTS
    scenario: str = "packed"

    def __post_init__(self) -> None:
        check_scenario(self.scenario)
        n = len(self.object_names)
        for name in ("urdf_paths", "scales", "object_poses"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"SceneLatent: {name} has {len(getattr(self, name))} entries, "
                                 f"object_names has {n}")
        poses = np.asarray(self.object_poses, dtype=float).reshape(n, -1)
        if poses.shape != (n, 7) or not np.isfinite(poses).all():
            raise ValueError(f"SceneLatent: object_poses must be finite with shape (n, 7), got "
                             f"{np.asarray(self.object_poses, dtype=object).shape}")
        if n and np.abs(np.linalg.norm(poses[:, 3:], axis=1) - 1).max() > 1e-6:
            raise ValueError("SceneLatent: object_poses hold non-unit quaternions")
        if any(not s > 0 for s in self.scales):
            raise ValueError(f"SceneLatent: scales must be positive, got {self.scales}")
        if len(self.table_pose) != 3:
            raise ValueError(f"SceneLatent: table_pose must be (x, y, yaw), got {self.table_pose}")
        if not self.finger_force > 0:
            raise ValueError(f"SceneLatent: finger_force must be positive, got {self.finger_force}")
        if self.lateral_friction < 0 or self.spinning_friction < 0:
            raise ValueError("SceneLatent: friction coefficients must be non-negative")
        if not isinstance(self.noise_seed, int | np.integer) or self.noise_seed < 0:
            raise ValueError(f"SceneLatent: noise_seed must be a non-negative int, "
                             f"got {self.noise_seed!r}")
        if self.n_requested < n:
            raise ValueError(f"SceneLatent: {n} objects placed but only {self.n_requested} "
                             "requested")

    @property
    def n_objects(self) -> int:
        """Number of objects actually placed (and still in the workspace after settling)."""
        return len(self.object_names)

    @property
    def T_ws_table(self) -> np.ndarray:
        """``(4, 4)``: pose of the table frame (origin at the centre of its top) in F_S."""
        return _table_matrix(self.table_pose)

    def poses_array(self) -> np.ndarray:
        """The object poses as an array ``(n, 7)``."""
        return np.asarray(self.object_poses, dtype=float).reshape(self.n_objects, 7)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only (lists, floats, ints, strings)."""
        d = asdict(self)
        d["object_names"] = list(self.object_names)
        d["urdf_paths"] = list(self.urdf_paths)
        d["scales"] = [float(s) for s in self.scales]
        d["object_poses"] = [[float(v) for v in p] for p in self.object_poses]
        d["table_pose"] = [float(v) for v in self.table_pose]
        for key in ("finger_force", "lateral_friction", "spinning_friction"):
            d[key] = float(d[key])
        for key in ("noise_seed", "n_requested", "placement_attempts"):
            d[key] = int(d[key])
        d["n_objects"] = self.n_objects
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SceneLatent:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on missing or unknown keys."""
        if not isinstance(d, Mapping):
            raise TypeError(f"SceneLatent.from_dict expects a mapping, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names - {"n_objects"}
        if unknown:
            raise ValueError(f"SceneLatent.from_dict: unknown keys {sorted(unknown)}")
        optional = {"placement_attempts", "scenario"}
        missing = {f.name for f in fields(cls) if f.name not in optional} - set(d)
        if missing:
            raise ValueError(f"SceneLatent.from_dict: missing keys {sorted(missing)}")
        kwargs = {k: d[k] for k in names if k in d}
        latent = cls(
            object_names=tuple(str(s) for s in kwargs.pop("object_names")),
            urdf_paths=tuple(str(s) for s in kwargs.pop("urdf_paths")),
            scales=tuple(float(s) for s in kwargs.pop("scales")),
            object_poses=tuple(tuple(float(v) for v in p) for p in kwargs.pop("object_poses")),
            table_pose=tuple(float(v) for v in kwargs.pop("table_pose")),
            finger_force=float(kwargs.pop("finger_force")),
            lateral_friction=float(kwargs.pop("lateral_friction")),
            spinning_friction=float(kwargs.pop("spinning_friction")),
            noise_seed=int(kwargs.pop("noise_seed")),
            n_requested=int(kwargs.pop("n_requested")),
            scenario=str(kwargs.pop("scenario", "packed")),
            **{k: int(v) for k, v in kwargs.items()},
        )
        if "n_objects" in d and int(d["n_objects"]) != latent.n_objects:
            raise ValueError(f"SceneLatent.from_dict: n_objects = {d['n_objects']} but "
                             f"{latent.n_objects} objects are listed")
        return latent


class Scene:
    """A settled packed or pile scene living in a :class:`World`.

    Attributes:
        world: the world holding the bodies.
        latent: the latent z the scene was built from (not updated by :meth:`remove_object`).
        object_ids: pybullet body ids of the objects still in the scene, in latent order.
        table_id: body id of the table.
        specs: the object of each body id, at the scale it was loaded with.
    """

    def __init__(self, world: World, latent: SceneLatent, object_ids: Sequence[int],
                 table_id: int, specs: Mapping[int, ObjectSpec]) -> None:
        self.world = world
        self.latent = latent
        self.object_ids = list(object_ids)
        self.table_id = table_id
        self.specs = dict(specs)

    @classmethod
    def from_latent(cls, world: World, latent: SceneLatent) -> Scene:
        """Recreate the settled scene of ``latent`` in ``world`` (cleared first), no sampling."""
        if not isinstance(latent, SceneLatent):
            raise TypeError(f"expected a SceneLatent, got {type(latent).__name__}")
        world.reset()
        table_id = add_table(world, latent.table_pose)
        ids, specs = [], {}
        for urdf, scale, pose in zip(latent.urdf_paths, latent.scales, latent.object_poses,
                                     strict=True):
            spec = ObjectSpec.from_urdf(urdf, scale)
            body = _load_object(world, spec, np.asarray(pose, dtype=float),
                                latent.lateral_friction, latent.spinning_friction)
            ids.append(body)
            specs[body] = spec
        return cls(world, latent, ids, table_id, specs)

    rebuild = from_latent

    def object_poses(self) -> np.ndarray:
        """Current link-frame poses of the objects in F_S, ``(n, 7)``."""
        return np.stack([_link_pose(self.world, b, self.specs[b]) for b in self.object_ids]
                        ) if self.object_ids else np.zeros((0, 7))

    def nearest_object(self, point) -> int | None:
        """The body whose collision shape holds ``point`` (F_S) or lies nearest it; ``None``
        when no object is left.

        Per convex piece the point's largest signed distance from the piece's face planes
        (negative inside, its depth; outside a lower bound of the distance), the smallest over
        the pieces and then over the bodies: for a grasp's TCP, the object it is aimed at.
        """
        x = np.asarray(point, dtype=float).reshape(3)
        best, best_d = None, np.inf
        for body in self.object_ids:
            pose = _link_pose(self.world, body, self.specs[body])
            T = pose_matrix(pose[:3], pose[3:])
            local = T[:3, :3].T @ (x - T[:3, 3])
            d = min(float(np.max(np.einsum("fj,fj->f", local - part.triangles[:, 0],
                                           part.face_normals)))
                    for part in self.specs[body].load_collision_parts())
            if d < best_d:
                best, best_d = body, d
        return best

    def posed_parts(self) -> list[list[trimesh.Trimesh]]:
        """Convex collision pieces of each object in F_S at its current pose."""
        out = []
        for body in self.object_ids:
            pose = _link_pose(self.world, body, self.specs[body])
            T = pose_matrix(pose[:3], pose[3:])
            parts = list(self.specs[body].load_collision_parts())
            for p in parts:
                p.apply_transform(T)
            out.append(parts)
        return out

    def posed_meshes(self) -> list[trimesh.Trimesh]:
        """Collision mesh of each object in F_S at its current pose, in ``object_ids`` order.

        Each mesh is the union of the object's convex pieces (they may overlap; test point
        containment per piece with :meth:`posed_parts`).
        """
        return [parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
                for parts in self.posed_parts()]

    def grasp_dynamics(self, dynamics: str = "prior") -> dict[str, float]:
        """Keyword arguments of ``GraspSimulator.execute`` for this scene.

        pybullet combines the two bodies of a contact as μ_pair = μ_a μ_b and
        γ_pair = γ_a μ_b + γ_b μ_a. ``"prior"``: the objects carry the latent's μ and γ and the
        finger pads 1 and 1, so a finger–object pair gets the latent's μ (and γ_pair = μ + γ).
        ``"vgn"``: the pads get VGN's 1.0 and 0.1 (:data:`VGN_DYNAMICS`) and the fingers VGN's
        20 N; with the objects' 1.0 and 0 (:meth:`use_dynamics`) the pair has μ = 1.0 and
        γ = 0.1.
        """
        check_dynamics(dynamics)
        if dynamics == "vgn":
            return dict(VGN_GRASP_DYNAMICS)
        return {"finger_force": self.latent.finger_force, "lateral_friction": 1.0,
                "spinning_friction": 1.0}

    def use_dynamics(self, dynamics: str) -> dict[str, float]:
        """Give the objects the friction of ``dynamics`` (see :meth:`grasp_dynamics`).

        ``"prior"`` sets the latent's μ and γ (as the scene was built), ``"vgn"`` VGN's object
        coefficients. Returns :meth:`grasp_dynamics` ``(dynamics)``.
        """
        check_dynamics(dynamics)
        if dynamics == "vgn":
            mu = VGN_DYNAMICS["object_lateral_friction"]
            gamma = VGN_DYNAMICS["object_spinning_friction"]
        else:
            mu, gamma = self.latent.lateral_friction, self.latent.spinning_friction
        for body in self.object_ids:
            self.world.p.changeDynamics(body, -1, lateralFriction=mu, spinningFriction=gamma)
        return self.grasp_dynamics(dynamics)

    def remove_object(self, body_id: int) -> None:
        """Remove an object (e.g. one that was grasped) from the world and the scene."""
        if body_id not in self.object_ids:
            raise ValueError(f"body {body_id} is not an object of this scene "
                             f"(objects: {self.object_ids})")
        self.world.remove_body(body_id)
        self.object_ids.remove(body_id)
        del self.specs[body_id]

    def __repr__(self) -> str:
        return (f"Scene({len(self.object_ids)} objects of {self.latent.n_requested} requested, "
                f"table {self.table_id})")


def build_scene(world: World, object_set: ObjectSet, rng: np.random.Generator,
                n_objects: int | None = None,
                placement_attempts: int = DEFAULT_PLACEMENT_ATTEMPTS, *,
                scenario: str = "packed", friction_prior: str = "paper",
                clearance: float = 0.001,
                settle_max_steps: int = 480, settle_tolerance: float = 0.01) -> Scene:
    """Draw z ~ p(z) and build its settled packed or pile scene in ``world`` (cleared first).

    Args:
        world: the world to build in.
        object_set: where meshes are drawn from.
        rng: the only source of randomness.
        n_objects: fixed number of objects, or ``None`` for ``N ~ Pois(4) + 1``.
        placement_attempts: the placement budget of packed scenes (VGN: 12); pile scenes drop
            all N objects.
        scenario: ``"packed"`` (objects stood upright side by side) or ``"pile"`` (dropped into
            a box that is then removed); see the module docstring.
        friction_prior: the range of μ, a name of :data:`FRICTION_PRIORS`.
        clearance: a placed object must be at least this far (m) from those already placed.
        settle_max_steps: bound on the physics steps of one settling phase.
        settle_tolerance: objects rest when every base speed (m/s, and rad/s for the angular
            speed) is below this.

    Returns:
        the scene; ``scene.latent`` holds z with the settled poses.

    Raises:
        ValueError: an unknown ``scenario`` or ``friction_prior``; in pile scenes, an object
            too large for the box.
    """
    check_scenario(scenario)
    check_friction_prior(friction_prior)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not isinstance(object_set, ObjectSet):
        raise TypeError(f"object_set must be an ObjectSet, got {type(object_set).__name__}")
    if not object_set.objects:
        raise ValueError(f"empty object set {object_set.name!r}")
    if n_objects is not None and not (isinstance(n_objects, int | np.integer) and n_objects >= 1):
        raise ValueError(f"n_objects must be a positive int or None, got {n_objects!r}")
    if not (isinstance(placement_attempts, int | np.integer) and placement_attempts >= 1):
        raise ValueError(f"placement_attempts must be a positive int, got {placement_attempts!r}")
    if settle_max_steps < 0 or clearance < 0 or settle_tolerance <= 0:
        raise ValueError("need settle_max_steps >= 0, clearance >= 0 and settle_tolerance > 0")

    n_requested = int(n_objects) if n_objects is not None else int(rng.poisson(4.0)) + 1
    table_pose = (float(rng.normal(0.0, _TABLE_XY_STD)), float(rng.normal(0.0, _TABLE_XY_STD)),
                  float(rng.uniform(-_TABLE_YAW_MAX, _TABLE_YAW_MAX)))
    mu = float(rng.uniform(*FRICTION_PRIORS[friction_prior]))
    gamma = float(rng.normal(0.002, 0.0001)) * mu
    finger_force = float(rng.uniform(17.5, 20.0))
    noise_seed = int(rng.integers(0, 2**31 - 1))

    world.reset()
    table_id = add_table(world, table_pose)
    T_ws_table = _table_matrix(table_pose)
    ids: list[int] = []
    specs: dict[int, ObjectSpec] = {}
    if scenario == "pile":
        _drop_pile(world, object_set, rng, n_requested, T_ws_table, mu, gamma, ids, specs,
                   settle_tolerance)
    else:
        _place_packed(world, object_set, rng, n_requested, placement_attempts, T_ws_table,
                      table_pose, mu, gamma, clearance, ids, specs)
    _settle_and_prune(world, ids, specs, settle_max_steps, settle_tolerance)

    poses = [_link_pose(world, b, specs[b]) for b in ids]
    latent = SceneLatent(
        object_names=tuple(specs[b].name for b in ids),
        urdf_paths=tuple(str(specs[b].urdf) for b in ids),
        scales=tuple(float(specs[b].scale) for b in ids),
        object_poses=tuple(tuple(float(x) for x in p) for p in poses),
        table_pose=table_pose, finger_force=finger_force, lateral_friction=mu,
        spinning_friction=gamma, noise_seed=noise_seed, n_requested=n_requested,
        placement_attempts=int(placement_attempts), scenario=scenario)
    return Scene(world, latent, ids, table_id, specs)


def check_dynamics(dynamics: object) -> str:
    """``dynamics`` if it names one of :data:`DYNAMICS`, else a ``ValueError``."""
    if not isinstance(dynamics, str) or dynamics not in DYNAMICS:
        raise ValueError(f"unknown dynamics {dynamics!r}; choose one of {', '.join(DYNAMICS)}")
    return dynamics


def check_friction_prior(name: object) -> str:
    """``name`` if it names one of :data:`FRICTION_PRIORS`, else a ``ValueError``."""
    if not isinstance(name, str) or name not in FRICTION_PRIORS:
        raise ValueError(f"unknown friction prior {name!r}; choose one of "
                         f"{', '.join(FRICTION_PRIORS)}")
    return name


def check_data_scenario(scenario: object) -> str:
    """``scenario`` if it names a dataset layout (:data:`DATA_SCENARIOS`), else a ValueError."""
    if not isinstance(scenario, str) or scenario not in DATA_SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of "
                         f"{', '.join(DATA_SCENARIOS)}")
    return scenario


def scene_scenario(scenario: str, index: int) -> str:
    """The layout of scene ``index`` of a dataset of layout ``scenario``.

    ``mixed`` makes even-indexed scenes packed and odd-indexed ones pile scenes, so any run of
    consecutive scenes (a shard, a round) holds both in equal shares, and the choice does not draw
    from the scene's random stream (scene ``i`` of a mixed dataset is scene ``i`` of the packed or
    the pile dataset with the same seed).
    """
    check_data_scenario(scenario)
    if scenario != "mixed":
        return scenario
    return "pile" if int(index) % 2 else "packed"


def check_scenario(scenario: object) -> str:
    """``scenario`` if it names a layout of :data:`SCENARIOS`, else a ``ValueError``."""
    if not isinstance(scenario, str) or scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return scenario


def _place_packed(world: World, object_set: ObjectSet, rng: np.random.Generator,
                  n_requested: int, placement_attempts: int, T_ws_table: np.ndarray,
                  table_pose: Sequence[float], mu: float, gamma: float, clearance: float,
                  ids: list[int], specs: dict[int, ObjectSpec]) -> None:
    """VGN's packed placement: upright objects, rejected when too close to placed ones."""
    low, high = object_set.scale_range
    for _ in range(placement_attempts):
        if len(ids) >= n_requested:
            break
        base = object_set.objects[int(rng.integers(len(object_set.objects)))]
        spec = base.with_scale(base.scale * float(rng.uniform(low, high)))
        u, v = rng.uniform(-PLACEMENT_HALF_WIDTH, PLACEMENT_HALF_WIDTH, 2)
        yaw = float(rng.uniform(0.0, 2.0 * math.pi))
        xy = T_ws_table[:2, :3] @ np.array([u, v, 0.0]) + T_ws_table[:2, 3]
        z = TABLE_HEIGHT + _DROP_GAP - spec.load_collision_mesh().bounds[0, 2]
        total_yaw = yaw + table_pose[2]
        pose = np.array([xy[0], xy[1], z, 0.0, 0.0, math.sin(total_yaw / 2),
                         math.cos(total_yaw / 2)])
        body = _load_object(world, spec, pose, mu, gamma)
        if any(_closer_than(world, body, other, clearance) for other in ids):
            world.remove_body(body)
            continue
        ids.append(body)
        specs[body] = spec


def pile_scale_range(object_set: ObjectSet) -> tuple[float, float]:
    """The per-placement scale factor range of ``object_set`` in pile scenes."""
    rng_ = tuple(float(v) for v in object_set.scale_range)
    return VGN_PILE_SCALE if rng_ == tuple(VGN_PACKED_SCALE) else rng_


def _drop_pile(world: World, object_set: ObjectSet, rng: np.random.Generator,
               n_requested: int, T_ws_table: np.ndarray, mu: float, gamma: float,
               ids: list[int], specs: dict[int, ObjectSpec], tolerance: float) -> None:
    """VGN's pile: drop objects into an open box on the table, then take the box away."""
    low, high = pile_scale_range(object_set)
    walls = _add_pile_box(world, T_ws_table)
    for _ in range(n_requested):
        base = object_set.objects[int(rng.integers(len(object_set.objects)))]
        _check_fits_box(base, high)
        spec = base.with_scale(base.scale * float(rng.uniform(low, high)))
        u, v = rng.uniform(-_PILE_DROP_HALF_WIDTH, _PILE_DROP_HALF_WIDTH, 2)
        quat = _random_quaternion(rng)
        position = T_ws_table[:3, :3] @ np.array([u, v, _PILE_DROP_HEIGHT]) + T_ws_table[:3, 3]
        body = _load_object(world, spec, np.concatenate([position, quat]), mu, gamma)
        ids.append(body)
        specs[body] = spec
        for _ in range(0, PILE_DROP_STEPS, _SETTLE_CHECK_STEPS):
            world.step(_SETTLE_CHECK_STEPS)
            if all(_resting(world, b, tolerance) for b in ids):
                break
    for wall in walls:
        world.remove_body(wall)


def _check_fits_box(spec: ObjectSpec, largest_factor: float) -> None:
    """Refuse an object that cannot lie on the pile box's floor at its largest scale: its
    middle extent must fit the box's width and its longest the floor's diagonal (a long, thin
    object lies across the box, as a table leg does)."""
    extents = np.sort(spec.load_collision_mesh().extents * largest_factor)
    diagonal = PILE_BOX_INNER_WIDTH * math.sqrt(2.0)
    if extents[1] > PILE_BOX_INNER_WIDTH or extents[2] > diagonal:
        raise ValueError(
            f"object {spec.name!r} ({spec.urdf}) is too large for the pile box: at scale "
            f"{spec.scale * largest_factor:.3g} its extents are "
            f"{', '.join(f'{e:.3f}' for e in extents[::-1])} m, the box is "
            f"{PILE_BOX_INNER_WIDTH} m wide inside ({diagonal:.3f} m across its floor)")


def _random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed unit quaternion (scalar last)."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _add_pile_box(world: World, T_ws_table: np.ndarray) -> list[int]:
    """Four static walls of an open box centred on the table top, in the table frame."""
    p = world.p
    half_in = PILE_BOX_INNER_WIDTH / 2
    t, h = _PILE_WALL / 2, _PILE_BOX_HEIGHT / 2
    quat = matrix_to_quat(T_ws_table[:3, :3]).tolist()
    walls = []
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            half = [half_in + _PILE_WALL, half_in + _PILE_WALL, h]
            half[axis] = t
            centre = np.zeros(3)
            centre[axis] = sign * (half_in + t)
            centre[2] = h
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half,
                                         rgbaColor=[1.0, 1.0, 1.0, 0.5])
            position = T_ws_table[:3, :3] @ centre + T_ws_table[:3, 3]
            walls.append(p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                           baseVisualShapeIndex=visual,
                                           basePosition=position.tolist(),
                                           baseOrientation=quat))
    return walls


# --------------------------------------------------------------------------- helpers


def _table_matrix(table_pose: Sequence[float]) -> np.ndarray:
    x, y, yaw = table_pose
    return pose_matrix([_WORKSPACE_CENTRE[0] + x, _WORKSPACE_CENTRE[1] + y, TABLE_HEIGHT],
                       [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def add_table(world: World, table_pose: Sequence[float]) -> int:
    """Add the scenes' table (a box whose top is the table plane of ``table_pose``) to
    ``world``; returns its body id."""
    p = world.p
    T = _table_matrix(table_pose)
    centre = T[:3, 3] - np.array([0.0, 0.0, TABLE_HALF_EXTENTS[2]])
    quat = matrix_to_quat(T[:3, :3])
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(TABLE_HALF_EXTENTS))
    visual = p.createVisualShape(p.GEOM_BOX, halfExtents=list(TABLE_HALF_EXTENTS),
                                 rgbaColor=[0.8, 0.8, 0.8, 1.0])
    table = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                              baseVisualShapeIndex=visual, basePosition=centre.tolist(),
                              baseOrientation=quat.tolist())
    p.changeDynamics(table, -1, lateralFriction=TABLE_LATERAL_FRICTION)
    return table


def _load_object(world: World, spec: ObjectSpec, link_pose: np.ndarray, mu: float,
                 gamma: float) -> int:
    body = world.load_urdf(spec.urdf, scale=spec.scale)
    T_ws_base = pose_matrix(link_pose[:3], link_pose[3:]) @ spec.T_link_base
    world.p.resetBasePositionAndOrientation(body, T_ws_base[:3, 3].tolist(),
                                            matrix_to_quat(T_ws_base[:3, :3]).tolist())
    world.p.changeDynamics(body, -1, lateralFriction=mu, spinningFriction=gamma)
    return body


def _link_pose(world: World, body: int, spec: ObjectSpec) -> np.ndarray:
    pos, quat = world.body_pose(body)
    T = pose_matrix(pos, quat) @ pose_inverse(spec.T_link_base)
    return np.concatenate([T[:3, 3], _canonical(matrix_to_quat(T[:3, :3]), quat)])


def _canonical(q: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``q`` with the sign that agrees with ``reference`` (and exactly unit)."""
    q = q / np.linalg.norm(q)
    return -q if np.dot(q, reference) < 0 else q


def _closer_than(world: World, a: int, b: int, distance: float) -> bool:
    points = world.p.getClosestPoints(bodyA=a, bodyB=b, distance=distance)
    return any(pt[8] < distance for pt in points)


def _settle_and_prune(world: World, ids: list[int], specs: dict[int, ObjectSpec],
                      max_steps: int, tolerance: float) -> None:
    """Step until the objects rest (bounded), dropping those that leave the workspace."""
    while True:
        steps = 0
        while steps < max_steps:
            world.step(_SETTLE_CHECK_STEPS)
            steps += _SETTLE_CHECK_STEPS
            if all(_resting(world, b, tolerance) for b in ids):
                break
        outside = [b for b in ids if not _in_workspace(world.body_pose(b)[0])]
        if not outside:
            return
        for b in outside:
            world.remove_body(b)
            ids.remove(b)
            del specs[b]


def _resting(world: World, body: int, tolerance: float) -> bool:
    linear, angular = world.p.getBaseVelocity(body)
    return max(np.linalg.norm(linear), np.linalg.norm(angular)) < tolerance


def _in_workspace(position: np.ndarray) -> bool:
    return bool(np.all(position >= 0.0) and np.all(position <= WORKSPACE_SIZE))

