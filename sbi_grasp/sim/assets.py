"""Object sets: the meshes a scene's objects are drawn from (the object part of z, eq. 17).

An object set is a small protocol, :class:`ObjectSet`, with one class per variant:

* :class:`UrdfFolder` — a folder of single-link URDFs in VGN's layout (``X.urdf`` next to
  ``X_collision.obj`` and ``X_visual.obj``), e.g. VGN's ``packed/train`` and ``packed/test``.
* :class:`PybulletRandomObjects` — the embedded default of a fresh install: a fixed subset of
  ``pybullet_data``'s ``random_urdfs/NNN/NNN.urdf``, each shrunk to fit the Panda hand.

:func:`object_set` resolves a name or a path to one of them.

Geometry. Every :class:`ObjectSpec` gives the collision geometry that pybullet simulates, in the
object's URDF link frame, at the size it is loaded with. Pybullet replaces each shape of a
collision OBJ (each ``o``/``g`` group) by the convex hull of its vertices, so the physical body
is the union of those hulls, whatever the mesh file itself looks like. For a URDF collision
element with mesh scale ``s_m`` and origin ``T_link_collision``, loaded with
``globalScaling = s``, a mesh vertex ``v`` sits at ``s · T_link_collision(s_m ⊙ v)`` in the link
frame (the origin's translation is scaled by ``s`` too, as pybullet does).

Pybullet's base frame is the *inertial* frame of the URDF link (``getBasePositionAndOrientation``
reports it), not the link frame; :attr:`ObjectSpec.T_link_base` converts between the two. It is
the identity for all of VGN's objects and for ``random_urdfs``.

Masses. A folder's objects keep the masses of their URDFs. :class:`UrdfFolder` warns, naming the
URDF, about an object whose mass is not positive (pybullet would make it static) or more than
``MASS_OUTLIER_FACTOR`` (≈ 316, 2.5 decades) times above or below the median mass of the set —
VGN's pile/train spans about 1/120 to 55 times its median, so such a mass is most likely a unit
mistake.

Scale conventions. ``ObjectSpec.scale`` is the fixed base ``globalScaling`` of an object (1 for
VGN's URDFs, a fit-to-the-gripper factor for ``random_urdfs``); a scene multiplies it by a factor
drawn from the set's ``scale_range`` each time it places the object. VGN's packed scenes draw
that factor from U(0.7, 0.9) (``ClutterRemovalSim.generate_packed_scene`` in VGN's
``src/vgn/simulation.py``; its pile scenes use U(0.8, 1.0)), which is :class:`UrdfFolder`'s
default.
"""

from __future__ import annotations

import functools
import math
import os
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import trimesh

from sbi_grasp.geometry import matrix_to_quat, pose_matrix

__all__ = [
    "ObjectSpec",
    "ObjectSet",
    "UrdfFolder",
    "PybulletRandomObjects",
    "object_set",
    "OBJECTS_ENV_VAR",
    "VGN_PACKED_SCALE",
    "MASS_OUTLIER_FACTOR",
]

#: Environment variable naming a default object folder for :func:`object_set`.
OBJECTS_ENV_VAR = "SBI_GRASP_OBJECTS"
#: VGN's per-placement scale factor range for packed scenes.
VGN_PACKED_SCALE = (0.7, 0.9)
#: A URDF mass this many times above or below a set's median mass gets a warning.
MASS_OUTLIER_FACTOR = 10.0**2.5

_Origin = tuple[float, float, float, float, float, float, float]
_IDENTITY: _Origin = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class ObjectSpec:
    """One rigid object: a single-link URDF and the collision mesh it refers to.

    Attributes:
        name: object name (the URDF file stem).
        urdf: absolute path of the URDF.
        collision_mesh: absolute path of the OBJ the URDF's collision element refers to.
        scale: the ``globalScaling`` to load the URDF with.
        mesh_scale: the collision element's ``<mesh scale>`` attribute.
        collision_origin: the collision element's origin in the link frame, ``(x, y, z, qx, qy,
            qz, qw)`` at unit global scaling.
        inertial_origin: the inertial frame (pybullet's base frame) in the link frame, same
            layout.
        mass: the link's ``<inertial><mass>`` in kg (``None`` when the URDF gives none).
    """

    name: str
    urdf: Path
    collision_mesh: Path
    scale: float = 1.0
    mesh_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    collision_origin: _Origin = _IDENTITY
    inertial_origin: _Origin = _IDENTITY
    mass: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, int | float) and math.isfinite(self.scale)
                and self.scale > 0):
            raise ValueError(f"object {self.name!r}: scale must be a positive number, "
                             f"got {self.scale!r}")
        if len(self.mesh_scale) != 3 or not all(s > 0 for s in self.mesh_scale):
            raise ValueError(f"object {self.name!r}: mesh scale must be 3 positive numbers, "
                             f"got {self.mesh_scale!r}")

    @classmethod
    def from_urdf(cls, urdf: str | Path, scale: float = 1.0) -> ObjectSpec:
        """Read a single-link URDF whose collision geometry is one mesh.

        Raises:
            FileNotFoundError: the URDF or its collision mesh does not exist.
            ValueError: the URDF cannot be parsed or has no (or an unsupported) collision mesh.
        """
        urdf = Path(urdf).expanduser().resolve()
        if not urdf.is_file():
            raise FileNotFoundError(f"URDF not found: {urdf}")
        try:
            root = ET.parse(urdf).getroot()
        except ET.ParseError as err:
            raise ValueError(f"cannot parse URDF {urdf}: {err}") from err
        links = root.findall("link")
        if len(links) != 1:
            raise ValueError(f"URDF {urdf} has {len(links)} links; objects must have exactly one")
        link = links[0]
        collisions = link.findall("collision")
        if len(collisions) != 1:
            raise ValueError(f"URDF {urdf} has {len(collisions)} collision elements; "
                             "objects must have exactly one")
        mesh = collisions[0].find("geometry/mesh")
        if mesh is None or not mesh.get("filename"):
            raise ValueError(f"URDF {urdf}: the collision geometry is not a mesh file")
        filename = mesh.get("filename")
        if "://" in filename:
            raise ValueError(f"URDF {urdf}: mesh {filename!r} must be a path relative to the URDF")
        mesh_path = (urdf.parent / filename).resolve()
        if not mesh_path.is_file():
            raise FileNotFoundError(f"collision mesh {mesh_path} (referenced by {urdf}) not found")
        mesh_scale = tuple(float(s) for s in mesh.get("scale", "1 1 1").split())
        if len(mesh_scale) == 1:
            mesh_scale = mesh_scale * 3
        if len(mesh_scale) != 3:
            raise ValueError(f"URDF {urdf}: mesh scale {mesh.get('scale')!r} is not 1 or 3 numbers")
        mass_element = link.find("inertial/mass")
        try:
            mass = None if mass_element is None else float(mass_element.get("value", ""))
        except ValueError as err:
            raise ValueError(f"URDF {urdf}: bad <mass value>: {err}") from err
        return cls(name=urdf.stem, urdf=urdf, collision_mesh=mesh_path, scale=float(scale),
                   mesh_scale=mesh_scale, mass=mass,
                   collision_origin=_parse_origin(collisions[0].find("origin"), urdf),
                   inertial_origin=_parse_origin(link.find("inertial/origin"), urdf))

    def with_scale(self, scale: float) -> ObjectSpec:
        """The same object loaded with another ``globalScaling``."""
        return replace(self, scale=float(scale))

    @property
    def T_link_base(self) -> np.ndarray:
        """``(4, 4)``: pybullet's base (inertial) frame in the link frame, at this scale."""
        T = _origin_matrix(self.inertial_origin)
        T[:3, 3] *= self.scale
        return T

    def load_collision_parts(self) -> tuple[trimesh.Trimesh, ...]:
        """The convex pieces pybullet collides with, in the link frame, at this scale.

        Returns fresh copies (callers may transform them).

        Raises:
            ValueError: the mesh file cannot be read or has no solid shape (names the file).
        """
        parts = [p.copy() for p in _collision_parts(self.collision_mesh, self.mesh_scale,
                                                    self.collision_origin)]
        for p in parts:
            p.apply_scale(self.scale)
        return tuple(parts)

    def load_collision_mesh(self) -> trimesh.Trimesh:
        """All convex pieces as one mesh in the link frame, at this scale.

        The pieces may overlap, so point-in-mesh tests should be done per piece
        (:meth:`load_collision_parts`); bounds, surface sampling and rendering can use this.
        """
        parts = self.load_collision_parts()
        return parts[0] if len(parts) == 1 else trimesh.util.concatenate(list(parts))


@runtime_checkable
class ObjectSet(Protocol):
    """A named, ordered collection of objects and the scale factors scenes draw for them.

    Attributes:
        name: a short label stored with datasets.
        objects: the objects, in a fixed order.
        scale_range: ``(low, high)``; a scene multiplies ``ObjectSpec.scale`` by a factor from
            U(low, high) each time it places an object (``low == high`` for a fixed scale).
    """

    name: str
    objects: tuple[ObjectSpec, ...]
    scale_range: tuple[float, float]


def _check_scale_range(scale: float | tuple[float, float]) -> tuple[float, float]:
    if isinstance(scale, int | float):
        scale = (float(scale), float(scale))
    try:
        low, high = (float(s) for s in scale)
    except (TypeError, ValueError) as err:
        raise TypeError(f"scale must be a number or a (low, high) pair, got {scale!r}") from err
    if not (0 < low <= high and math.isfinite(high)):
        raise ValueError(f"scale range must satisfy 0 < low <= high, got {(low, high)}")
    return low, high


class UrdfFolder:
    """Every ``*.urdf`` of one folder (sorted by file name), in VGN's layout.

    Args:
        path: the folder.
        scale: a fixed scale factor or the ``(low, high)`` range of the per-placement factor;
            VGN's packed-scene U(0.7, 0.9) by default.
        name: label of the set; the folder's ``parent/name`` by default.
        only: keep only the URDFs with these names (file stems), e.g. a split's list.
        exclude: leave out the URDFs with these names.

    Raises:
        FileNotFoundError: the folder, or a URDF's collision mesh, does not exist.
        ValueError: the folder holds no URDF ("empty object set"), none is left after ``only``
            and ``exclude``, or a URDF is unusable.
    """

    def __init__(self, path: str | Path, scale: float | tuple[float, float] = VGN_PACKED_SCALE,
                 name: str | None = None, *, only: Iterable[str] | None = None,
                 exclude: Iterable[str] = ()) -> None:
        path = Path(path).expanduser().resolve()
        if not path.is_dir():
            raise FileNotFoundError(f"object folder not found: {path}")
        urdfs = sorted(path.glob("*.urdf"))
        if not urdfs:
            raise ValueError(f"empty object set: no .urdf files in {path}")
        left_out, wanted = set(exclude), None if only is None else set(only)
        urdfs = [u for u in urdfs
                 if u.stem not in left_out and (wanted is None or u.stem in wanted)]
        if not urdfs:
            raise ValueError(f"empty object set: no .urdf of {path} is left by the split's "
                             "object list")
        self.path = path
        self.scale_range = _check_scale_range(scale)
        self.name = name if name is not None else f"{path.parent.name}/{path.name}"
        self.objects = tuple(ObjectSpec.from_urdf(u) for u in urdfs)
        _warn_mass_outliers(self.objects, self.name)

    def __repr__(self) -> str:
        return f"UrdfFolder({str(self.path)!r}, {len(self.objects)} objects)"


class PybulletRandomObjects:
    """A fixed subset of ``pybullet_data/random_urdfs`` (1000 small convex-decomposed blobs).

    Objects are examined in index order ``000, 001, ...``; an object is kept when its collision
    OBJ loads, every shape in it is a closed (watertight) mesh with a proper convex hull, and,
    after shrinking it to fit the gripper, it is at least ``min_height`` tall. The shrink factor
    (its ``ObjectSpec.scale``) is the largest ``s ≤ 1`` with
    ``s · min(extent_x, extent_y) ≤ max_width`` and ``s · extent_z ≤ max_height`` (extents of its
    collision geometry in the link frame). The first ``count`` kept objects form the set; the
    last ``round(test_fraction · count)`` of them are the test split, the others the train split.

    Args:
        split: ``"train"`` or ``"test"``.
        count: number of objects over both splits.
        test_fraction: share of the test split.
        scale_range: range of the per-placement scale factor.
        max_width: bound on the smaller horizontal extent (m); 6 cm fits the 8 cm opening.
        max_height: bound on the height (m).
        min_height: objects flatter than this after shrinking are skipped (m).
    """

    def __init__(self, split: str = "train", count: int = 100, test_fraction: float = 0.2,
                 scale_range: float | tuple[float, float] = (0.8, 1.0), max_width: float = 0.06,
                 max_height: float = 0.10, min_height: float = 0.02) -> None:
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if not (isinstance(count, int) and 1 <= count <= 1000):
            raise ValueError(f"count must be an int in [1, 1000], got {count!r}")
        if not 0 < test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
        if not (max_width > 0 and max_height > 0 and 0 <= min_height < max_height):
            raise ValueError("need max_width > 0 and 0 <= min_height < max_height")
        n_test = round(test_fraction * count)
        if not 0 < n_test < count:
            raise ValueError(f"test_fraction {test_fraction} leaves an empty split of {count}")
        self.split = split
        self.scale_range = _check_scale_range(scale_range)
        self.name = f"pybullet_random/{split}"
        chosen = _select_random_urdfs(count, float(max_width), float(max_height),
                                      float(min_height))
        self.objects = chosen[: count - n_test] if split == "train" else chosen[count - n_test:]

    def __repr__(self) -> str:
        return f"PybulletRandomObjects({self.split!r}, {len(self.objects)} objects)"


def object_set(name_or_path: str | Path | None = None, split: str = "train") -> ObjectSet:
    """Resolve an object set.

    Args:
        name_or_path: ``None`` → the folder in ``$SBI_GRASP_OBJECTS`` if set, else the
            pybullet default; ``"pybullet_random"`` → :class:`PybulletRandomObjects`; any other
            string or path → :class:`UrdfFolder`. A folder with a ``split`` subfolder
            (``packed/`` with ``train/`` and ``test/``) uses that subfolder; a folder of URDFs is
            used as it is for any split.
        split: ``"train"``, ``"test"`` or ``"heldout"`` (:mod:`sbi_grasp.sim.splits`):
            ``train`` leaves out the held-out objects, ``heldout`` keeps only them (and looks in
            a ``train/`` subfolder, where they live).

    Raises:
        ValueError: an unknown split, or ``heldout`` of a set that holds no held-out object.
    """
    from sbi_grasp.sim.splits import check_split, heldout_names

    check_split(split)
    if name_or_path is None:
        name_or_path = os.environ.get(OBJECTS_ENV_VAR) or "pybullet_random"
    if not isinstance(name_or_path, str | os.PathLike):
        raise TypeError(f"object set must be a name or a path, got {type(name_or_path).__name__}")
    if name_or_path == "pybullet_random":
        if split == "heldout":
            raise ValueError("the embedded pybullet_random set has no 'heldout' split (its "
                             "'test' split holds its unseen objects)")
        return PybulletRandomObjects(split)
    path = Path(name_or_path).expanduser()
    folder = "train" if split == "heldout" else split
    if (path / folder).is_dir():
        path = path / folder
    if split == "test":
        return UrdfFolder(path)
    base = f"{path.resolve().parent.name}/{path.resolve().name}"
    if split == "heldout":
        if path.is_dir() and not any(u.stem in heldout_names() for u in path.glob("*.urdf")):
            raise ValueError(f"{path} holds none of the held-out objects (the 'heldout' split "
                             "is part of VGN's pile/train)")
        return UrdfFolder(path, name=f"{base}:heldout", only=heldout_names())
    held = any(u.stem in heldout_names() for u in path.glob("*.urdf"))
    return UrdfFolder(path, name=f"{base}:train" if held else None, exclude=heldout_names())


# --------------------------------------------------------------------------- helpers


def _warn_mass_outliers(objects: tuple[ObjectSpec, ...], set_name: str) -> None:
    """Warn about masses that are not positive or far from the set's median (see the module)."""
    masses = np.array([o.mass for o in objects if o.mass is not None and o.mass > 0])
    median = float(np.median(masses)) if len(masses) else math.nan
    for o in objects:
        if o.mass is None:
            continue
        if not (math.isfinite(o.mass) and o.mass > 0):
            warnings.warn(f"object set {set_name!r}: {o.urdf} has mass {o.mass}; pybullet makes "
                          "a body without positive mass static", UserWarning, stacklevel=3)
        elif len(masses) > 1 and not (median / MASS_OUTLIER_FACTOR <= o.mass
                                      <= median * MASS_OUTLIER_FACTOR):
            warnings.warn(f"object set {set_name!r}: {o.urdf} has mass {o.mass:.4g} kg, far "
                          f"outside the set's range (median {median:.4g} kg, expected within a "
                          f"factor {MASS_OUTLIER_FACTOR:.0f} of it)", UserWarning, stacklevel=3)


def _parse_origin(element: ET.Element | None, urdf: Path) -> _Origin:
    if element is None:
        return _IDENTITY
    try:
        xyz = [float(v) for v in element.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in element.get("rpy", "0 0 0").split()]
    except ValueError as err:
        raise ValueError(f"URDF {urdf}: bad <origin>: {err}") from err
    if len(xyz) != 3 or len(rpy) != 3:
        raise ValueError(f"URDF {urdf}: <origin> needs 3 numbers in xyz and in rpy")
    quat = matrix_to_quat(_rpy_matrix(*rpy))
    return (*xyz, *(float(q) for q in quat))


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin_matrix(origin: _Origin) -> np.ndarray:
    return pose_matrix(origin[:3], origin[3:])


def _read_obj_shapes(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Vertices and triangles of each shape (``o``/``g`` group) of an OBJ file."""
    vertices: list[list[float]] = []
    shapes: list[list[list[int]]] = [[]]
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("v "):
                    vertices.append([float(t) for t in line.split()[1:4]])
                elif line.startswith(("o ", "g ")) or line.strip() in ("o", "g"):
                    if shapes[-1]:
                        shapes.append([])
                elif line.startswith("f "):
                    idx = [int(t.split("/")[0]) for t in line.split()[1:]]
                    n = len(vertices)
                    idx = [i - 1 if i > 0 else n + i for i in idx]
                    shapes[-1].extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    except (OSError, ValueError, IndexError) as err:
        raise ValueError(f"cannot read collision mesh {path}: {err}") from err
    v = np.asarray(vertices, dtype=float).reshape(-1, 3)
    out = []
    for faces in shapes:
        if not faces:
            continue
        f = np.asarray(faces, dtype=np.int64)
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"collision mesh {path}: face index out of range")
        out.append((v, f))
    return out


@functools.lru_cache(maxsize=4096)
def _collision_parts(path: Path, mesh_scale: tuple[float, float, float],
                     origin: _Origin) -> tuple[trimesh.Trimesh, ...]:
    """Convex pieces at unit global scaling (a global scaling scales them about the origin)."""
    shapes = _read_obj_shapes(path)
    if not shapes:
        raise ValueError(f"collision mesh {path} is empty (no faces)")
    T = _origin_matrix(origin)
    parts = []
    for v, f in shapes:
        pts = v[np.unique(f)] * np.asarray(mesh_scale)
        try:
            hull = trimesh.convex.convex_hull(pts)
        except Exception as err:  # qhull raises its own error types
            raise ValueError(f"collision mesh {path}: a shape has no 3-D convex hull "
                             f"({err})") from err
        if not hull.volume > 0:
            raise ValueError(f"collision mesh {path}: a shape has zero volume")
        hull.apply_transform(T)
        parts.append(hull)
    return tuple(parts)


def _random_urdfs_root() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "random_urdfs"


def _closed_surface(faces: np.ndarray) -> bool:
    """Every undirected edge of the triangles ``faces: (F, 3)`` is shared by exactly two."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


@functools.lru_cache(maxsize=8)
def _select_random_urdfs(count: int, max_width: float, max_height: float,
                         min_height: float) -> tuple[ObjectSpec, ...]:
    root = _random_urdfs_root()
    if not root.is_dir():
        raise FileNotFoundError(f"pybullet_data's random_urdfs not found at {root}")
    chosen: list[ObjectSpec] = []
    for index in range(1000):
        urdf = root / f"{index:03d}" / f"{index:03d}.urdf"
        try:
            spec = ObjectSpec.from_urdf(urdf)
            shapes = _read_obj_shapes(spec.collision_mesh)
        except (ValueError, FileNotFoundError):
            continue
        if not shapes or not all(_closed_surface(f) for _, f in shapes):
            continue
        pts = np.concatenate([v[np.unique(f)] for v, f in shapes]) * np.asarray(spec.mesh_scale)
        T = _origin_matrix(spec.collision_origin)
        pts = pts @ T[:3, :3].T + T[:3, 3]
        extents = pts.max(0) - pts.min(0)
        fit = min(1.0, max_width / min(extents[0], extents[1]), max_height / extents[2])
        if fit * extents[2] < min_height:
            continue
        chosen.append(spec.with_scale(fit))
        if len(chosen) == count:
            return tuple(chosen)
    raise ValueError(f"only {len(chosen)} of the requested {count} random_urdfs objects qualify")
