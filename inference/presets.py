"""Planner presets: named, versioned configurations of the grasp pipeline, stored with a model.

A model folder holds ``planner.json`` beside its weights::

    {"format": "sbi_grasp.planner/1",
     "default": "default",
     "presets": {"default": {"description": "...", "proposer": "map", "vertical_copies": 25,
                             "collision_check": true, ...},
                 "map": {"description": "the bare MAP (eq. 12)", "proposer": "map"}}}

A preset lists only the keys it sets; every other key takes its value from :data:`DEFAULTS`
(a bare MAP, no check). ``"extends": NAME`` starts from another preset of the same file. A
user's own preset is a file of one preset (``sbi-grasp plan --planner-file``, ``evaluate
--planner FILE.json``)::

    {"format": "sbi_grasp.planner/1", "model": "packed_6dof", "name": "mine",
     "extends": "default", "backoff": 0.02}

whose ``model`` (a shipped model, ``heuristic``, or a run directory or model folder) and
``extends`` (a preset of that model) are optional. Every key and value is checked when the
file is read: an unknown key or a bad value is a :class:`PresetError` (a ``ValueError``) whose
one-line message names the file, the preset and the key.

Run directories of ``sbi-grasp train`` carry no ``planner.json``; they get
:data:`GENERIC_PRESETS` (the checked MAP as ``default``, and the bare ``map``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["PlannerPreset", "PresetError", "PRESET_FORMAT", "DEFAULTS", "GENERIC_PRESETS",
           "read_presets", "read_preset_file", "preset_file_model", "preset_from_dict",
           "heuristic_presets_path"]

PRESET_FORMAT = "sbi_grasp.planner/1"
PROPOSERS = ("map", "sample", "best-of-p0", "best-of-uniform", "heuristic")
FALLBACKS = ("flagged", "none")


class PresetError(ValueError):
    """A planner preset that cannot be used: unknown name or key, or a bad value."""


@dataclass(frozen=True)
class PlannerPreset:
    """One configuration of the pipeline (:mod:`inference.pipeline`); every field is a key.

    Propose:
        proposer: ``map`` (the MAP of eq. 12 and its refined runners-up), ``sample``
            (GeodesicHMC draws), ``best-of-p0`` / ``best-of-uniform`` (proposal draws ranked
            by the posterior density, no gradient steps), ``heuristic`` (the top-down heuristic
            on the cloud; needs no model).
        candidates, top_k: candidates drawn, and those refined (map) or kept (best-of).
        map_steps, map_patience, map_lr, map_proposal, map_trace_free: the MAP's refinement
            (:meth:`inference.posterior.GraspPosterior.map`).
        chains, warmup: the sampler's chains and warm-up steps (sample).
        vertical_copies: degrees; candidates approaching within it of straight down also get an
            exactly top-down copy (0: none).
    Check (each on every candidate):
        collision_check: the swept hand against the cloud and the table; occupancy_check:
            also against the occupancy network's completed shapes; backoff: how far (m) a
            flagged candidate may move back along its approach to a free pose.
        empty_check: fail candidates with no cloud point between the open fingers.
        twin_check, twin_density: fail the first 20 passed candidates that lift nothing in a
            physics twin of the view.
    Rank:
        ranker: ``null`` (the checks' order: free candidates in the proposer's order, then
            backed-off ones, the shortest move first) or a ranking ensemble's file (relative to
            the model folder); ranker_clearance: weight of ``log(1 + cloud points within 5 mm
            of the swept hand)`` subtracted from its log ratio; ranker_min_score: decline a
            view whose best passed candidate scores below it.
    Choose (in rank order; checks too costly for every candidate run here, until one passes):
        width_check: skip candidates whose object's top is wider than the open hand; decline
            the view when every passed candidate is such (packed scenes: in piles touching
            tops read as one wide top).
        reachability: the Panda arm's IK and path; the first 3 candidates only.
        fallback: when no candidate passes the checks, ``flagged`` executes the first that
            failed only by collision (the hand may still lift), ``none`` declines the view.
    """

    name: str = "custom"
    description: str = ""
    proposer: str = "map"
    candidates: int = 1800
    top_k: int = 20
    map_steps: int = 30
    map_patience: int | None = 5
    map_lr: float | dict = dataclasses.field(default_factory=lambda: {"x": 0.003, "q": 0.1})
    map_proposal: str = "grid"
    map_trace_free: bool = True
    chains: int = 16
    warmup: int = 50
    vertical_copies: float = 0.0
    collision_check: bool = False
    occupancy_check: bool = True
    backoff: float = 0.03
    empty_check: bool = False
    twin_check: bool = False
    twin_density: float = 500.0
    ranker: str | None = None
    ranker_clearance: float = 0.3
    ranker_min_score: float | None = None
    width_check: bool = False
    reachability: bool = False
    fallback: str = "flagged"

    def __post_init__(self) -> None:
        _validate(self)

    def to_dict(self) -> dict[str, Any]:
        """Every key with its value (the preset's whole configuration)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def digest(self, ranker_sha256: str | None = None) -> str:
        """A short SHA-256 of the configuration, not of its name or description: which rows
        measure the same planner. With ``ranker_sha256`` (the ranker file's bytes' digest) the
        ranker counts by its content, not by its file name."""
        body = {k: v for k, v in self.to_dict().items() if k not in ("name", "description")}
        if ranker_sha256 is not None:
            body["ranker"] = ranker_sha256
        text = json.dumps(body, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    @property
    def needs_model(self) -> bool:
        """Whether a stage reads a trained model (every proposer but the heuristic does)."""
        return self.proposer != "heuristic"


#: Every key of a preset and its value when the preset does not set it.
DEFAULTS = {f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
            for f in dataclasses.fields(PlannerPreset)}

#: The presets of a run directory (no ``planner.json``): the checked MAP and the bare MAP.
GENERIC_PRESETS = {
    "format": PRESET_FORMAT, "default": "default",
    "presets": {
        "default": {"description": "MAP candidates checked against the cloud, the table and "
                                   "the completed shapes (flagged ones backed off), and for "
                                   "closing on nothing", "collision_check": True,
                    "empty_check": True},
        "map": {"description": "the bare MAP of eq. 12, no check"},
    }}


def _fail(where: str, key: str, message: str) -> PresetError:
    return PresetError(f"{where}: key {key!r}: {message}")


def _number(where, key, value, lo=None, hi=None, *, integer=False, open_hi=False):
    kind = "an integer" if integer else "a number"
    ok = (isinstance(value, int) if integer else isinstance(value, int | float)) \
        and not isinstance(value, bool)
    if not ok or not math.isfinite(value):
        raise _fail(where, key, f"expected {kind}, got {value!r}")
    if lo is not None and value < lo or hi is not None and (value >= hi if open_hi
                                                          else value > hi):
        bounds = f"[{lo}, {hi}{')' if open_hi else ']'}" if hi is not None else f">= {lo}"
        raise _fail(where, key, f"expected {kind} in {bounds}, got {value!r}")


def _validate(p: PlannerPreset) -> None:
    where = f"preset {p.name!r}"
    for key in ("map_trace_free", "collision_check", "occupancy_check", "empty_check",
                "twin_check", "width_check", "reachability"):
        if not isinstance(getattr(p, key), bool):
            raise _fail(where, key, f"expected true or false, got {getattr(p, key)!r}")
    for key in ("name", "description"):
        if not isinstance(getattr(p, key), str):
            raise _fail(where, key, f"expected a string, got {getattr(p, key)!r}")
    choices = {"proposer": PROPOSERS, "map_proposal": ("grid", "prior"), "fallback": FALLBACKS}
    for key, allowed in choices.items():
        if getattr(p, key) not in allowed:
            raise _fail(where, key, f"expected one of {', '.join(allowed)}, got "
                                    f"{getattr(p, key)!r}")
    _number(where, "candidates", p.candidates, 1, integer=True)
    _number(where, "top_k", p.top_k, 1, integer=True)
    _number(where, "map_steps", p.map_steps, 0, integer=True)
    if p.map_patience is not None:
        _number(where, "map_patience", p.map_patience, 1, integer=True)
    if isinstance(p.map_lr, dict):
        if set(p.map_lr) != {"x", "q"}:
            raise _fail(where, "map_lr", f"expected a number or {{'x': ..., 'q': ...}}, got "
                                         f"{p.map_lr!r}")
        for v in p.map_lr.values():
            _number(where, "map_lr", v, 0)
    else:
        _number(where, "map_lr", p.map_lr, 0)
    _number(where, "chains", p.chains, 1, integer=True)
    _number(where, "warmup", p.warmup, 0, integer=True)
    _number(where, "vertical_copies", p.vertical_copies, 0, 90, open_hi=True)
    _number(where, "backoff", p.backoff, 0, 0.1)
    _number(where, "twin_density", p.twin_density, 50, 5000)
    _number(where, "ranker_clearance", p.ranker_clearance, 0, 10)
    if p.ranker is not None and (not isinstance(p.ranker, str) or not p.ranker):
        raise _fail(where, "ranker", f"expected null or a file name, got {p.ranker!r}")
    if p.ranker_min_score is not None:
        _number(where, "ranker_min_score", p.ranker_min_score)
        if p.ranker is None:
            raise _fail(where, "ranker_min_score", "is a threshold on the ranker's score, and "
                                                   "the preset has no ranker")
    if p.proposer == "heuristic":
        for key in ("ranker", "twin_check", "occupancy_check"):
            if getattr(p, key) and (key != "occupancy_check" or p.collision_check):
                raise _fail(where, key, "reads the occupancy network's planes, and the "
                                        "heuristic has no model")


def preset_from_dict(d: dict[str, Any], *, name: str, where: str,
                     base: dict[str, Any] | None = None) -> PlannerPreset:
    """A preset from its keys ``d`` over ``base`` (default :data:`DEFAULTS`); ``where`` names the
    file in messages."""
    if not isinstance(d, dict):
        raise PresetError(f"{where}: preset {name!r} is not a JSON object")
    unknown = sorted(set(d) - set(DEFAULTS) - {"extends"})
    if unknown:
        raise PresetError(f"{where}: preset {name!r}: unknown key {unknown[0]!r} (known: "
                          f"{', '.join(k for k in DEFAULTS if k != 'name')})")
    values = {**(base or DEFAULTS), **{k: v for k, v in d.items() if k != "extends"}}
    values["name"] = name
    try:
        return PlannerPreset(**values)
    except PresetError as err:
        raise PresetError(f"{where}: {err}") from None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise PresetError(f"no planner preset file {path}") from None
    except (OSError, json.JSONDecodeError) as err:
        raise PresetError(f"{path} is not a readable JSON file: {' '.join(str(err).split())}") \
            from None
    if not isinstance(data, dict):
        raise PresetError(f"{path}: expected a JSON object")
    if data.get("format") != PRESET_FORMAT:
        raise PresetError(f"{path}: 'format' must be {PRESET_FORMAT!r}, got "
                          f"{data.get('format')!r}")
    return data


def _resolve(table: dict[str, Any], name: str, where: str, seen: tuple = ()) -> PlannerPreset:
    presets = table.get("presets")
    if not isinstance(presets, dict) or not presets:
        raise PresetError(f"{where}: 'presets' must be an object of named presets")
    if name not in presets:
        raise PresetError(f"{where}: no preset {name!r} (presets: {', '.join(presets)})")
    if name in seen:
        raise PresetError(f"{where}: preset {name!r} extends itself")
    d = presets[name]
    base = None
    if isinstance(d, dict) and "extends" in d:
        base = _resolve(table, d["extends"], where, (*seen, name)).to_dict()
    return preset_from_dict(d, name=name, where=where, base=base)


def read_presets(path: str | Path | None, table: dict[str, Any] | None = None
                 ) -> tuple[str, dict[str, PlannerPreset]]:
    """Every preset of a ``planner.json`` (or of ``table``, already read): ``(default name,
    {name: preset})``, each checked."""
    where = str(path) if path is not None else "planner presets"
    data = _read_json(Path(path)) if table is None else table
    unknown = sorted(set(data) - {"format", "default", "presets"})
    if unknown:
        raise PresetError(f"{where}: unknown key {unknown[0]!r} (known: format, default, "
                          "presets)")
    presets = {name: _resolve(data, name, where) for name in data.get("presets") or {}}
    if not presets:
        raise PresetError(f"{where}: 'presets' must be an object of named presets")
    default = data.get("default", "default")
    if default not in presets:
        raise PresetError(f"{where}: the default preset {default!r} is not among the presets "
                          f"({', '.join(presets)})")
    return default, presets


def _file_model(data: dict[str, Any], where: str) -> str | None:
    model = data.get("model")
    if model is not None and not isinstance(model, str):
        raise PresetError(f"{where}: key 'model': expected a model name or folder, got "
                          f"{model!r}")
    return model


def preset_file_model(path: str | Path) -> str | None:
    """The ``model`` a file of one preset names (``None`` when it names none)."""
    return _file_model(_read_json(Path(path)), str(path))


def read_preset_file(path: str | Path, base: dict[str, PlannerPreset] | None = None
                     ) -> tuple[str | None, PlannerPreset]:
    """A user's file of one preset: ``(its model or None, the preset)``. ``extends`` names a
    preset of ``base`` (the model's presets)."""
    where = str(path)
    data = _read_json(Path(path))
    model = _file_model(data, where)
    keys = {k: v for k, v in data.items() if k not in ("format", "model", "name")}
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise PresetError(f"{where}: key 'name': expected a non-empty string, got {name!r}")
    parent = None
    if "extends" in keys:
        if base is None or keys["extends"] not in base:
            raise PresetError(f"{where}: key 'extends': no preset {keys['extends']!r} of the "
                              f"model (presets: {', '.join(base or {}) or 'none'})")
        parent = base[keys["extends"]].to_dict()
    return model, preset_from_dict(keys, name=name, where=where, base=parent)


def heuristic_presets_path() -> Path:
    """The presets of the top-down heuristic (a planner without a model)."""
    from importlib import resources

    return Path(str(resources.files("sbi_grasp") / "assets" / "planners" / "heuristic.json"))
