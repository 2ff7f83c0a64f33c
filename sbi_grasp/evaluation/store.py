"""Where an evaluation keeps its finished rounds, so that a rerun resumes.

A run's rounds live in a folder (``<out>.rounds/`` beside the JSON summary): ``config.json``
fixes the configuration, and every finished round is one file
``<variant>/seed<s>/round<r>.json``, written to a temporary name and renamed, by whichever
process ran it. A rerun of the same command reads the finished rounds instead of running them;
more rounds, seeds or planners extend the folder. A different configuration is refused with
:class:`ConfigMismatchError`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["RoundStore", "ConfigMismatchError", "store_folder"]


class ConfigMismatchError(ValueError):
    """The folder holds rounds of another configuration."""


def store_folder(out: str | Path) -> Path:
    """The rounds folder of the summary file ``out`` (``eval.json`` → ``eval.rounds``)."""
    out = Path(out)
    return out.with_name(out.stem + ".rounds")


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


class RoundStore:
    """Finished rounds of one evaluation configuration.

    Args:
        root: the folder (created if missing).
        config: JSON-serialisable configuration; must equal the folder's, if it has one.

    Raises:
        ConfigMismatchError: the folder belongs to another configuration.
    """

    def __init__(self, root: str | Path, config: dict[str, Any]) -> None:
        self.root = Path(root)
        self.config = json.loads(json.dumps(config))
        stamp = self.root / "config.json"
        if stamp.is_file():
            try:
                saved = json.loads(stamp.read_text())
            except json.JSONDecodeError as err:
                raise ConfigMismatchError(f"{stamp} is not valid JSON ({err}); remove the folder "
                                          "to start afresh") from err
            if saved != self.config:
                old, new = _flat(saved), _flat(self.config)
                keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
                diffs = "; ".join(f"{k}: {old.get(k)!r} there, {new.get(k)!r} now"
                                  for k in keys)
                raise ConfigMismatchError(
                    f"{self.root} holds rounds of another evaluation configuration ({diffs}); "
                    "rerun with the same settings, or choose another --out")
        else:
            _write_atomic(stamp, json.dumps(self.config, indent=2, sort_keys=True))

    def path(self, variant: str, seed: int, round_index: int) -> Path:
        if not variant or "/" in variant or variant.startswith("."):
            raise ValueError(f"not a usable variant name for a folder: {variant!r}")
        return self.root / variant / f"seed{int(seed)}" / f"round{int(round_index):05d}.json"

    def get(self, variant: str, seed: int, round_index: int) -> dict[str, Any] | None:
        """The finished round's record, ``None`` if it has not run."""
        path = self.path(variant, seed, round_index)
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"round file {path} is not valid JSON ({err}); delete it to rerun "
                             "that round") from err

    def put(self, variant: str, seed: int, round_index: int, record: dict[str, Any]) -> None:
        _write_atomic(self.path(variant, seed, round_index), json.dumps(record))
