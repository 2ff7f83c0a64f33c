"""One-file checkpoints of trained networks.

A checkpoint is a ``torch.save`` of a dictionary of plain types only, so that it loads with
``torch.load(..., weights_only=True)``:

``{"format": "sbi_grasp.checkpoint/2", "kind": <module class name>, "config": <dataclass as a
dict>, "state_dict": <name → tensor>, "extra": <plain dict or None>, "versions": {"sbi_grasp",
"torch", "python"}, "sha256": <hex digest>}``.

``sha256`` is the SHA-256 of every other entry (:func:`payload_digest`: keys in sorted order,
each tensor by dtype, shape and bytes), checked on load: a flipped byte in the tensors or the
configuration is refused with :class:`CheckpointError`, as is a truncated file or one that is
not a checkpoint; every error names the file. Format ``sbi_grasp.checkpoint/1`` is the same
dictionary without ``sha256``: such files load unverified, and :func:`upgrade_checkpoint`
rewrites one as format 2 with its tensors unchanged.

Writes are atomic: the file is written under a temporary name in the target directory, flushed
to disk and moved into place with ``os.replace``; a reader never sees half a checkpoint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import platform
import tempfile
import typing
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig
from sbi_grasp.nets.ratio import RatioConfig, RatioEnsemble, RatioEnsembleConfig, RatioEstimator

__all__ = ["FORMAT", "LEGACY_FORMAT", "CheckpointError", "save_checkpoint", "load_checkpoint",
           "upgrade_checkpoint", "payload_digest", "config_to_dict", "config_from_dict"]

FORMAT = "sbi_grasp.checkpoint/2"
#: The format before checksums: loads unverified; :func:`upgrade_checkpoint` rewrites it.
LEGACY_FORMAT = "sbi_grasp.checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read, fails its checksum, or holds the wrong network."""

#: kind → (module class, configuration class, builder from a configuration). Builders pass a
#: seed so that building (before the stored state overwrites the parameters) leaves the global
#: RNG untouched.
_KINDS: dict[str, tuple[type[nn.Module], type, Callable[[Any], nn.Module]]] = {
    "ConvOccupancyNet": (ConvOccupancyNet, ConvONetConfig,
                         lambda c: ConvOccupancyNet(c, seed=0)),
    "RatioEstimator": (RatioEstimator, RatioConfig, lambda c: RatioEstimator(c, seed=0)),
    "RatioEnsemble": (RatioEnsemble, RatioEnsembleConfig,
                      lambda c: RatioEnsemble.from_config(c, seed=0)),
}


def _kind_of(module: nn.Module) -> str:
    for kind, (cls, _, _) in _KINDS.items():
        if type(module) is cls:
            return kind
    raise TypeError(f"cannot checkpoint a {type(module).__name__}; known kinds: {list(_KINDS)}")


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, tuple | list):
        return type(value)(_plain(v) for v in value)
    return value


def config_to_dict(config: Any) -> dict[str, Any]:
    """A configuration dataclass as a dict of plain values (nested dataclasses as dicts)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"config must be a dataclass instance, got {type(config).__name__}")
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild ``cls`` from :func:`config_to_dict`; ``ValueError`` naming unknown/missing fields."""
    if not isinstance(data, dict):
        raise ValueError(f"stored {cls.__name__} is not a dict: {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"stored {cls.__name__} has unknown fields {unknown}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        hint = hints.get(name)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = config_from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def _versions() -> dict[str, str]:
    try:
        ours = metadata.version("sbi-grasp")
    except metadata.PackageNotFoundError:
        ours = "unknown"
    return {"sbi_grasp": ours, "torch": str(torch.__version__),
            "python": platform.python_version()}


_PLAIN = (str, int, float, bool, type(None), torch.Tensor)


def _check_plain(value: Any, where: str) -> None:
    """``TypeError`` unless ``value`` is built of plain types that ``weights_only`` loads."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str | int):
                raise TypeError(f"{where} has a key {k!r} of type {type(k).__name__}; "
                                f"use str or int keys")
            _check_plain(v, f"{where}[{k!r}]")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    elif type(value) not in _PLAIN and not isinstance(value, torch.Tensor):
        raise TypeError(f"{where} is a {type(value).__name__}; checkpoints hold only str, int, "
                        f"float, bool, None, tensors, lists, tuples and dicts")


def save_checkpoint(path: str | os.PathLike, module: nn.Module, config: Any,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write ``module`` (state, configuration, kind, versions) to ``path`` atomically.

    Args:
        path: destination file; its directory must exist.
        module: a :class:`ConvOccupancyNet`, :class:`RatioEstimator` or :class:`RatioEnsemble`.
        config: the module's configuration (must equal ``module.config``).
        extra: plain values to keep alongside (numbers, strings, lists, dicts, tensors), e.g.
            training histories.

    Returns:
        The path written.
    """
    kind = _kind_of(module)
    _, config_cls, _ = _KINDS[kind]
    if not isinstance(config, config_cls):
        raise TypeError(f"a {kind} is configured by a {config_cls.__name__}, "
                        f"got {type(config).__name__}")
    if config != module.config:
        raise ValueError(f"config differs from the module's own in fields "
                         f"{_differing(config, module.config)}")
    if extra is not None and not isinstance(extra, dict):
        raise TypeError(f"extra must be a dict or None, got {type(extra).__name__}")
    if extra is not None:
        _check_plain(extra, "extra")
    payload = {
        "kind": kind,
        "config": config_to_dict(config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in module.state_dict().items()},
        "extra": extra,
        "versions": _versions(),
    }
    return _write(Path(path), payload)


def payload_digest(payload: dict[str, Any]) -> str:
    """SHA-256 (hex) of a checkpoint's entries other than ``sha256`` itself."""
    digest = hashlib.sha256()
    _feed(digest, {k: v for k, v in payload.items() if k != "sha256"})
    return digest.hexdigest()


def _feed(digest: Any, value: Any) -> None:
    """Update ``digest`` with an unambiguous encoding of a plain value (type-tagged)."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        digest.update(f"T{t.dtype}{tuple(t.shape)}:".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}:".encode())
        for k in sorted(value, key=lambda k: (type(k).__name__, str(k))):
            _feed(digest, k)
            _feed(digest, value[k])
    elif isinstance(value, list | tuple):
        digest.update(f"{type(value).__name__[0]}{len(value)}:".encode())
        for v in value:
            _feed(digest, v)
    else:
        text = repr(value).encode()
        digest.update(f"{type(value).__name__}{len(text)}:".encode() + text)


def _write(path: Path, payload: dict[str, Any]) -> Path:
    """Add format and digest to ``payload`` and write it to ``path`` atomically."""
    payload = {**{k: v for k, v in payload.items() if k not in ("format", "sha256")},
               "format": FORMAT}
    payload["sha256"] = payload_digest(payload)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp's 0o600 would hide a shared model from other users
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _differing(a: Any, b: Any) -> list[str]:
    out = []
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if va != vb:
            if dataclasses.is_dataclass(va) and dataclasses.is_dataclass(vb):
                out += [f"{f.name}.{d}" for d in _differing(va, vb)]
            else:
                out.append(f"{f.name} ({va!r} != {vb!r})")
    return out


def load_checkpoint(path: str | os.PathLike, expected_config: Any = None, *,
                    kind: str | None = None,
                    map_location: str | torch.device = "cpu") -> tuple[nn.Module, Any, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``).

    Args:
        path: the checkpoint file.
        expected_config: when given, the stored configuration must equal it (its class fixes
            the expected kind); otherwise ``ValueError`` naming the differing fields.
        kind: when given, the expected kind (``"ConvOccupancyNet"``, ``"RatioEstimator"`` or
            ``"RatioEnsemble"``).
        map_location: device of the loaded tensors.

    Returns:
        ``(module, config, extra)`` with the module in eval mode.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: a file that cannot be read, fails its SHA-256, or holds another kind
            or configuration than expected; the message names the file.
    """
    path = Path(path)
    payload = _read(path, map_location)
    stored_kind = payload.get("kind")
    if stored_kind not in _KINDS:
        raise CheckpointError(f"{path} holds an unknown kind {stored_kind!r}; known kinds: "
                              f"{list(_KINDS)}")
    _, config_cls, build = _KINDS[stored_kind]
    if kind is not None and kind != stored_kind:
        raise CheckpointError(f"{path} holds a {stored_kind}, expected a {kind}")
    if expected_config is not None and not isinstance(expected_config, config_cls):
        raise CheckpointError(f"{path} holds a {stored_kind} configured by a "
                              f"{config_cls.__name__}, but the expected configuration is a "
                              f"{type(expected_config).__name__}")
    try:
        config = config_from_dict(config_cls, payload["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: cannot rebuild its {config_cls.__name__}: {err}") from err
    if expected_config is not None and config != expected_config:
        raise CheckpointError(f"{path}: stored configuration differs from the expected one in "
                              f"{_differing(config, expected_config)}")
    module = build(config)
    try:
        module.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, RuntimeError) as err:
        raise CheckpointError(f"{path}: its tensors do not fit a {stored_kind} of the stored "
                              f"configuration: {' '.join(str(err).split())}") from err
    module.eval()
    return module, config, payload.get("extra")


def _read(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The verified payload of the checkpoint at ``path`` (``weights_only=True``)."""
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises RuntimeError, pickle and zip errors alike
        raise CheckpointError(f"cannot read checkpoint {path} (truncated or not a torch file?): "
                              f"{' '.join(str(err).split())}") from err
    if not isinstance(payload, dict) or payload.get("format") not in (FORMAT, LEGACY_FORMAT):
        raise CheckpointError(f"{path} is not an sbi_grasp checkpoint (format {FORMAT!r})")
    if payload["format"] == FORMAT:
        stored = payload.get("sha256")
        if not isinstance(stored, str) or payload_digest(payload) != stored:
            raise CheckpointError(f"checkpoint {path} is corrupted: its content does not match "
                                  "its SHA-256; restore or retrain it")
    missing = sorted({"kind", "config", "state_dict"} - set(payload))
    if missing:
        raise CheckpointError(f"{path} lacks the entries {missing}")
    return payload


def upgrade_checkpoint(path: str | os.PathLike) -> Path:
    """Rewrite a checkpoint of format ``sbi_grasp.checkpoint/1`` as the current format.

    Every entry (tensors, configuration, extra, recorded versions) is kept as it is; the file
    gains its SHA-256. A file already in the current format is left untouched.

    Returns:
        The path.
    """
    path = Path(path)
    payload = _read(path)
    if payload["format"] != FORMAT:
        _write(path, payload)
    return path
