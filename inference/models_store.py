"""Trained models on disk: SNRE run directories and the models the package ships.

A shipped model is a folder ``sbi_grasp/assets/models/<name>/`` holding ``occupancy.pt``,
``ratio-0.pt``, ``ratio-1.pt``, ... (one checkpoint per SNRE round) and ``model.json`` (the model
file it belongs to and how it was trained). :func:`export_run` writes such a folder from a run
directory; :func:`load_trained` reads either kind.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from inference.posterior import GraspPosterior, load_model_module

__all__ = ["TrainedModel", "load_trained", "export_run", "model_networks_to_run",
           "shipped_model_dir", "SHIPPED"]

SHIPPED = ("packed_6dof", "packed_6dof_topdown", "topdown_4dof")


@dataclass
class TrainedModel:
    model: str
    occupancy: torch.nn.Module
    ratios: list[torch.nn.Module]
    info: dict[str, Any] = field(default_factory=dict)

    def posterior(self, points, rounds: int | None = None, *,
                  device: str | torch.device | None = None) -> GraspPosterior:
        """The grasp posterior of a point cloud (``device``: the networks' when ``None``)."""
        used = self.ratios if rounds is None else self.ratios[:rounds]
        return GraspPosterior(points, self.occupancy, used, model=self.model, device=device)


def shipped_model_dir(name: str = "packed_6dof") -> Path:
    """The folder of a model shipped with the package."""
    if name not in SHIPPED:
        raise ValueError(f"no shipped model {name!r}; shipped: {list(SHIPPED)}")
    return Path(str(resources.files("sbi_grasp") / "assets" / "models" / name))


def load_trained(path: str | Path | None = None, model: str = "packed_6dof", *,
                 device: str | torch.device | None = None) -> TrainedModel:
    """Load a run directory, an exported model folder, or (``None``) the shipped ``model``.

    The networks are loaded onto ``device`` (default: ``$SBI_GRASP_DEVICE``, else the CPU;
    ``sbi-grasp --device`` sets it).
    """
    from sbi_grasp.nets.checkpoint import load_checkpoint

    device = torch.device(device if device is not None
                          else os.environ.get("SBI_GRASP_DEVICE", "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r}: CUDA is not available on this machine")

    root = Path(path) if path is not None else shipped_model_dir(model)
    if (root / "config.json").exists() and (root / "occupancy").is_dir():
        from inference.snre import load_run

        run = load_run(root)
        return TrainedModel(run.config.model, run.occupancy.to(device),
                            [e.to(device) for e in run.estimators],
                            {"run_dir": str(root), "metrics": run.metrics})
    info_path = root / "model.json"
    if not info_path.exists():
        raise FileNotFoundError(
            f"{root} holds no trained model (neither an SNRE run directory nor a model folder "
            "with model.json); train one with `sbi-grasp train`")
    info = json.loads(info_path.read_text())
    occ, _, _ = load_checkpoint(root / "occupancy.pt", kind="ConvOccupancyNet",
                                map_location=device)
    dof = load_model_module(info["model"]).DOF
    ratios = []
    t = 0
    while (root / f"ratio-{t}.pt").exists():
        ens = load_checkpoint(root / f"ratio-{t}.pt", kind="RatioEnsemble",
                              map_location=device)[0]
        if ens.config.member.dof != dof:
            raise ValueError(f"{root / 'model.json'} names the {dof}-DoF model file "
                             f"{info['model']!r} but {root / f'ratio-{t}.pt'} holds a "
                             f"{ens.config.member.dof}-DoF ratio ensemble")
        ratios.append(ens)
        t += 1
    return TrainedModel(info["model"], occ, ratios, info)


def _portable_input(value: str | None, run_dir: Path) -> str | None:
    """An input path as a name that means the same on another machine.

    A VGN object set (``.../vgn/packed``) becomes ``vgn/packed``; a path inside the run
    directory becomes ``<run>/...``, one elsewhere in the repository a path relative to its
    root (``runs/models/...``, ``sbi_grasp/assets/...``); anything else is kept as given.
    """
    if value is None:
        return None
    path = Path(value)
    parts = path.parts
    if "vgn" in parts:
        return "/".join(parts[parts.index("vgn"):])
    for root, prefix in ((run_dir, "<run>/"), (Path(__file__).resolve().parents[1], "")):
        try:
            return prefix + str(path.resolve().relative_to(root.resolve()))
        except ValueError:
            continue
    return value


def model_networks_to_run(model_dir: str | Path, run_dir: str | Path, rounds: int) -> Path:
    """The inverse of :func:`export_run` for the networks: lay out a model folder's occupancy
    network and first ``rounds`` ratio ensembles as a run directory (``occupancy/net.pt``,
    ``round-<t>/ratio.pt``), which is what :class:`inference.snre.RunProposal` reads."""
    src, root = Path(model_dir), Path(run_dir)
    (root / "occupancy").mkdir(parents=True)
    shutil.copy(src / "occupancy.pt", root / "occupancy" / "net.pt")
    for t in range(rounds):
        (root / f"round-{t}").mkdir()
        shutil.copy(src / f"ratio-{t}.pt", root / f"round-{t}" / "ratio.pt")
    return root


def export_run(run_dir: str | Path, dest: str | Path, info: dict[str, Any] | None = None) -> Path:
    """Copy a run's checkpoints into a model folder (written beside ``dest``, then renamed)."""
    from inference.snre import load_run

    run = load_run(run_dir)
    dest = Path(dest)
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    shutil.copy2(Path(run_dir) / "occupancy" / "net.pt", tmp / "occupancy.pt")
    for t in range(len(run.estimators)):
        shutil.copy2(Path(run_dir) / f"round-{t}" / "ratio.pt", tmp / f"ratio-{t}.pt")
    config = run.config.to_dict()
    for key in ("objects", "occupancy_from"):  # no machine paths: named data sets / repo paths
        config[key] = _portable_input(config.get(key), Path(run_dir))
    record = {"model": run.config.model, "config": config,
              "networks": {"occupancy": dataclasses.asdict(run.occupancy.config),
                           "ratios": [dataclasses.asdict(e.config) for e in run.estimators]},
              "table_ii": run.table_ii, **(info or {})}
    (tmp / "model.json").write_text(json.dumps(record, indent=2, default=str))
    if dest.exists():
        old = dest.with_name(dest.name + ".old")
        os.replace(dest, old)
        os.replace(tmp, dest)
        shutil.rmtree(old)
    else:
        os.replace(tmp, dest)
    return dest
