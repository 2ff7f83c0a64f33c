"""Dataset shards: the on-disk schema of simulated grasps.

A dataset is a folder holding ``dataset.json`` (the configuration that made it) and shards
``shard-00000.h5``, ``shard-00001.h5``, ... Shard ``k`` holds the scenes with indices
``[k * scenes_per_shard, (k + 1) * scenes_per_shard)`` (the last one may be shorter), so a shard's
content is fixed by the configuration alone and a resumed run writes exactly what an
uninterrupted one writes.

Schema of one shard (``S`` scenes, ``M`` grasps per scene, ``K`` occupancy queries per scene;
every array is stacked along the scene axis):

============== ================ =========== ==================================================
name           shape            dtype       meaning
============== ================ =========== ==================================================
scene_index    (S,)             int64       global index of the scene in the dataset
points         (S, 2048, 3)     float32     observed point cloud P in the workspace frame F_S
T_world_cam    (S, 4, 4)        float64     camera pose (camera → F_S, OpenCV camera axes)
K              (S, 3, 3)        float64     camera intrinsics
grasps         (S, M, 7)        float32     h = (x, q): TCP position in F_S, scalar-last quaternion
success        (S, M)           bool        S, the grasp outcome
reason         (S, M)           int8        outcome code, index into ``reasons`` (attribute)
occ_points     (S, K, 3)        float32     occupancy query points in F_S
occ_labels     (S, K)           bool        whether each query point lies inside an object
latent         (S,)             str (JSON)  the scene latent z (``SceneLatent.to_dict``)
============== ================ =========== ==================================================

Attributes: ``schema_version``, ``reasons`` (JSON list), ``checksum`` (SHA-256 of every array, in
the order above). A shard is written to ``<name>.tmp`` and renamed, so a reader never sees half a
shard; :func:`read_shard` recomputes the checksum and refuses a corrupted file.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "FIELDS",
    "CorruptShardError",
    "shard_path",
    "write_shard",
    "read_shard",
    "shard_is_valid",
]

SCHEMA_VERSION = 1
FIELDS = ("scene_index", "points", "T_world_cam", "K", "grasps", "success", "reason",
          "occ_points", "occ_labels", "latent")
_DTYPES = {"scene_index": np.int64, "points": np.float32, "T_world_cam": np.float64,
           "K": np.float64, "grasps": np.float32, "success": np.bool_, "reason": np.int8,
           "occ_points": np.float32, "occ_labels": np.bool_}


class CorruptShardError(IOError):
    """A shard whose content does not match its checksum, or that cannot be read."""


def shard_path(root: str | Path, index: int) -> Path:
    return Path(root) / f"shard-{index:05d}.h5"


def _checksum(arrays: Mapping[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    for name in FIELDS:
        a = arrays[name]
        if name == "latent":
            for s in a:
                digest.update(s.encode() if isinstance(s, str) else bytes(s))
        else:
            digest.update(np.ascontiguousarray(a).tobytes())
    return digest.hexdigest()


def _coerce(records: Mapping[str, object]) -> dict[str, np.ndarray]:
    missing = [f for f in FIELDS if f not in records]
    if missing:
        raise ValueError(f"shard is missing fields {missing}")
    out = {name: np.asarray(records[name], dtype=dtype) for name, dtype in _DTYPES.items()}
    out["latent"] = np.asarray([str(s) for s in records["latent"]], dtype=object)
    n = len(out["scene_index"])
    for name, a in out.items():
        if len(a) != n:
            raise ValueError(f"field {name!r} holds {len(a)} scenes, scene_index holds {n}")
    return out


def write_shard(path: str | Path, records: Mapping[str, object], reasons: tuple[str, ...],
                attrs: Mapping[str, object] | None = None) -> Path:
    """Write one shard atomically (``path.tmp`` then rename). Returns the final path."""
    path = Path(path)
    arrays = _coerce(records)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        for name in FIELDS:
            if name == "latent":
                f.create_dataset(name, data=arrays[name].astype(str).tolist(),
                                 dtype=h5py.string_dtype())
            else:
                f.create_dataset(name, data=arrays[name], compression="gzip",
                                 compression_opts=1, shuffle=True)
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["reasons"] = json.dumps(list(reasons))
        f.attrs["checksum"] = _checksum(arrays)
        for k, v in (attrs or {}).items():
            f.attrs[k] = json.dumps(v)
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def read_shard(path: str | Path, verify: bool = True) -> dict[str, np.ndarray]:
    """Read a shard into arrays (see the module docstring); raises :class:`CorruptShardError`."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            version = int(f.attrs["schema_version"])
            if version != SCHEMA_VERSION:
                raise CorruptShardError(f"{path}: schema version {version}, "
                                        f"this sbi-grasp reads {SCHEMA_VERSION}")
            out = {}
            for name in FIELDS:
                if name == "latent":
                    out[name] = np.asarray([s.decode() if isinstance(s, bytes) else s
                                            for s in f[name][()]], dtype=object)
                else:
                    out[name] = f[name][()]
            stored = str(f.attrs["checksum"])
            out["reasons"] = tuple(json.loads(f.attrs["reasons"]))
    except CorruptShardError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise CorruptShardError(f"cannot read shard {path}: {err}") from err
    if verify and _checksum(out) != stored:
        raise CorruptShardError(f"shard {path} is corrupted: its checksum does not match its "
                                "content; delete it and rerun the same command to regenerate it")
    return out


def shard_is_valid(path: str | Path) -> bool:
    try:
        read_shard(path)
    except (CorruptShardError, FileNotFoundError):
        return False
    return True
