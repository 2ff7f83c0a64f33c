"""Sequential neural ratio estimation for grasping (paper section III-C and V-B).

``run_snre(rounds=2)`` is a short loop over public pieces:

1. simulate scenes with occupancy labels and train the occupancy network (the prior's eq. 4);
2. round t = 0, 1, ...: draw grasps from the proposal p_t (p_0 = occupancy prior × uniform
   orientation, sampled exactly; p_t for t ≥ 1 ∝ p_0 Π_{k<t} r̂_k, sampled with GeodesicHMC
   and, with ``hmc_candidates`` > 1, global i-SIR moves), simulate their outcomes, and train the
   ratio ensemble r̂_t on them;
3. measure each proposal's grasp success rate on held-out scenes (the paper's Table II: uniform,
   p_0, p_1, ..., p_rounds).

p_t is a tempered posterior ∝ p_0 · p(S=1 | h)^t (each r̂_k estimates p(S=1 | h) / p_k(S=1)):
the proposal and the planner's target. The calibrated posterior of round t is p̂_t ∝ p_t · r̂_t;
``sbi-grasp calibrate`` tests its coverage.

Everything lands in a run directory; every step is skipped when its output already exists, and
dataset generation resumes shard by shard, so a killed run restarted with the same call goes on
from its last finished step. Users who outgrow the loop copy it.

Run directory::

    config.json                the SNREConfig
    occupancy/data/            scenes with occupancy labels;  occupancy/net.pt
    round-<t>/data/            grasps from p_t and outcomes;   round-<t>/ratio.pt (+ history)
    heldout/<proposal>/        held-out scenes for Table II
    metrics.json               per-step metrics (IoU, losses, GSR per proposal, and the
                               sampler health of every HMC-drawn proposal: "round-<t>" and
                               "heldout" → <proposal> → "sampler")
    round-<t>/sampler.jsonl    per-scene health records behind it (also heldout/p<t>.sampler.jsonl)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from inference.posterior import GraspPosterior, grasps_to_sites, load_model_module, sites_to_grasps

__all__ = ["SNREConfig", "PRESETS", "RunProposal", "SNREResult", "run_snre", "load_run"]


@dataclass(frozen=True)
class SNREConfig:
    """Sizes of an SNRE run. See :data:`PRESETS` for the three standard sizes."""

    model: str = "packed_6dof"
    objects: str | None = None
    seed: int = 0
    n_objects: int | None = None
    occupancy_scenes: int = 8
    occupancy_epochs: int = 5
    occupancy_batch: int = 8
    occupancy_lr: float = 1e-3
    occupancy_from: str | None = None
    scenes_per_round: int = 8
    grasps_per_scene: int = 64
    members: int = 2
    epochs: int = 3
    batch_size: int = 512
    patience: int = 5
    loss: str = "nre"
    heldout_scenes: int = 4
    heldout_grasps: int = 64
    hmc_chains: int = 32
    hmc_warmup: int = 30
    hmc_steps: int = 6
    hmc_candidates: int = 1
    hmc_proposal: str = "mixture"
    scenes_per_shard: int = 4
    workers: int = 1
    ray_address: str | None = None
    scenario: str = "packed"
    friction_prior: str = "robust"
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("occupancy_scenes", "scenes_per_round", "grasps_per_scene", "members",
                     "epochs", "heldout_scenes", "heldout_grasps", "hmc_chains", "hmc_candidates",
                     "occupancy_epochs", "scenes_per_shard", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        from inference.isir import PROPOSALS

        if self.hmc_proposal not in PROPOSALS:
            raise ValueError(f"hmc_proposal must be one of {', '.join(PROPOSALS)}, "
                             f"got {self.hmc_proposal!r}")
        if self.loss not in ("nre", "bnre"):
            raise ValueError(f"loss must be 'nre' or 'bnre', got {self.loss!r}")
        from sbi_grasp.sim.scene import check_data_scenario, check_friction_prior

        check_friction_prior(self.friction_prior)
        check_data_scenario(self.scenario)
        load_model_module(self.model)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PRESETS: dict[str, dict[str, Any]] = {
    # Tests and CI: a couple of minutes on 2 cores.
    "smoke": dict(occupancy_scenes=6, occupancy_epochs=3, scenes_per_round=6,
                  grasps_per_scene=48, members=2, epochs=2, heldout_scenes=3,
                  heldout_grasps=48, hmc_chains=16, hmc_warmup=10, hmc_steps=4),
    # One workstation: under an hour on 2 cores for two rounds (BENCHMARKS.md).
    "default": dict(occupancy_scenes=480, occupancy_epochs=30, scenes_per_round=240,
                    grasps_per_scene=200, members=5, epochs=15, heldout_scenes=30,
                    heldout_grasps=150, hmc_chains=10, hmc_warmup=20, hmc_steps=4,
                    hmc_candidates=64,
                    scenes_per_shard=8, workers=2, friction_prior="robust"),
    # The paper's budget (7500 scenes × 4000 grasps per round, 5 members, 80 epochs): a cluster.
    "paper": dict(occupancy_scenes=7500, occupancy_epochs=80, scenes_per_round=7500,
                  grasps_per_scene=4000, members=5, epochs=80, heldout_scenes=2000,
                  heldout_grasps=2000, hmc_chains=500, hmc_warmup=200, hmc_steps=10,
                  scenes_per_shard=25, workers=64, ray_address="auto", friction_prior="robust"),
}


class RunProposal:
    """The proposal p_t of a run: p_0 with no ratios, else p_0 Π_{k<t} r̂_k by GeodesicHMC.

    With ``config.hmc_candidates`` K > 1 every HMC transition is followed by a global i-SIR
    move among K points (:mod:`inference.isir`), so the chains cross between modes; the
    candidates come from ``config.hmc_proposal``: ``mixture`` (a kernel mixture fitted to the
    target before the chains run, the default) or ``prior`` (exact p_0 draws). With
    ``health_log`` set, the health of every scene's chains
    (:func:`~inference.health.sampler_health`) is appended to that file as one JSON line.
    Picklable (it holds paths; networks are loaded lazily in each worker).
    """

    def __init__(self, run_dir: str | Path, rounds_used: int, config: SNREConfig,
                 health_log: str | Path | None = None) -> None:
        self.run_dir = str(run_dir)
        self.rounds_used = rounds_used
        self.config = config
        self.name = f"p{rounds_used}"
        self.health_log = None if health_log is None else str(health_log)
        self._nets = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_nets"] = None
        return state

    def _load(self):
        if self._nets is None:
            from sbi_grasp.nets.checkpoint import load_checkpoint

            root = Path(self.run_dir)
            occ, _, _ = load_checkpoint(root / "occupancy" / "net.pt", kind="ConvOccupancyNet")
            ratios = [load_checkpoint(root / f"round-{k}" / "ratio.pt", kind="RatioEnsemble")[0]
                      for k in range(self.rounds_used)]
            self._nets = (occ, ratios)
        return self._nets

    def posterior(self, points: np.ndarray) -> GraspPosterior:
        occ, ratios = self._load()
        return GraspPosterior(points, occ, ratios, model=self.config.model)

    def sample(self, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        post = self.posterior(points)
        seed = int(rng.integers(2**31 - 1))
        if self.rounds_used == 0:
            sites = post.sample_prior(n, seed=seed)
        else:
            sites = self._sample_chains(post, points, n, seed)
            keep = torch.as_tensor(rng.permutation(len(sites["x"]))[:n])
            sites = {k: v[keep] for k, v in sites.items()}
        return sites_to_grasps(sites["x"], sites["q"]).double().numpy()

    def _sample_chains(self, post: GraspPosterior, points, n: int, seed: int) -> dict:
        from inference.health import sampler_health
        from inference.isir import sample_with_global_moves

        cfg = self.config
        chains = min(cfg.hmc_chains, n)
        draws = math.ceil(n / chains)
        if cfg.hmc_candidates > 1:
            grouped, info = sample_with_global_moves(
                post, draws, num_chains=chains, warmup_steps=cfg.hmc_warmup,
                num_steps=cfg.hmc_steps, candidates=cfg.hmc_candidates, seed=seed,
                proposal=cfg.hmc_proposal)
            health = sampler_health((info["kernel"], grouped, cfg.hmc_warmup), info["init"])
            health["global_moves_accepted"] = info["moved"]
            sites = {k: v.reshape(-1, *v.shape[2:]) for k, v in grouped.items()}
        else:
            sites, mcmc = post.sample(draws, num_chains=chains, warmup_steps=cfg.hmc_warmup,
                                      num_steps=cfg.hmc_steps, seed=seed, return_mcmc=True)
            health = sampler_health(mcmc, post.last_init)
        if self.health_log is not None:
            key = hashlib.sha1(np.ascontiguousarray(points, np.float32).tobytes()).hexdigest()
            with open(self.health_log, "a") as fh:  # one short line: an atomic append
                fh.write(json.dumps({"scene": key[:16], **health}) + "\n")
        return sites


@dataclass
class SNREResult:
    """What :func:`run_snre` returns: every round's estimators, datasets and metrics."""

    run_dir: Path
    config: SNREConfig
    occupancy: torch.nn.Module
    estimators: list[torch.nn.Module]
    datasets: dict[str, Path]
    metrics: dict[str, Any]

    def posterior(self, points, rounds: int | None = None) -> GraspPosterior:
        """p_0 Π_{k<rounds} r̂_k for a new point cloud (all rounds by default): the planner's
        (tempered) posterior; see the module docstring for the calibrated one."""
        used = self.estimators if rounds is None else self.estimators[:rounds]
        return GraspPosterior(points, self.occupancy, used, model=self.config.model)

    @property
    def table_ii(self) -> dict[str, float]:
        """Grasp success rate (%) of each proposal on held-out scenes."""
        return {k: v["gsr"] * 100 for k, v in self.metrics.get("heldout", {}).items()}


def _atomic_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


def _simulate(config: SNREConfig, out: Path, *, scenes: int, grasps: int, proposal, seed: int,
              split: str, progress: bool) -> Path:
    from sbi_grasp.data.executors import executor_from_options
    from sbi_grasp.data.generate import SimulationConfig, simulate

    sim_cfg = SimulationConfig(scenes=scenes, grasps_per_scene=grasps, seed=seed,
                               objects=config.objects, split=split, n_objects=config.n_objects,
                               scenes_per_shard=config.scenes_per_shard,
                               proposal=getattr(proposal, "name", "custom"),
                               scenario=config.scenario, friction_prior=config.friction_prior)
    return simulate(sim_cfg, out, proposal=proposal, progress=progress,
                    executor=executor_from_options(config.workers, config.ray_address))


def _heldout_split(objects: str | None) -> str:
    """The split of Table II's held-out scenes: a folder's ``test/`` objects (VGN's packed),
    else the committed held-out objects it holds (VGN's pile, whose only subfolder is
    ``train/``), else the folder itself (the ``test`` split of a plain folder)."""
    import os

    from sbi_grasp.sim.assets import object_set

    objects = objects or os.environ.get("SBI_GRASP_OBJECTS")
    if not objects or (Path(objects).expanduser() / "test").is_dir():
        return "test"
    try:
        object_set(objects, split="heldout")
    except ValueError:  # no held-out object in it
        return "test"
    return "heldout"


def _record_health(table: dict, key: str, log: Path, metrics_path: Path,
                   metrics: dict | None = None) -> None:
    """``table[key]["sampler"]``: the merged health of the scenes logged in ``log``."""
    from inference.health import merge_health

    if not log.exists():
        return
    per_scene = {}
    for line in log.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a kill
            continue
        per_scene[rec.pop("scene")] = rec  # a scene simulated again (resume) counts once
    if per_scene:
        table.setdefault(key, {})["sampler"] = merge_health(list(per_scene.values()))
        _atomic_json(metrics_path, table if metrics is None else metrics)


def _network_changed(root: Path, what: str, stored: Any, expected: Any) -> str:
    a, b = dataclasses.asdict(stored), dataclasses.asdict(expected)
    diffs = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return (f"{root}: {what} was trained with another network configuration than this code "
            f"builds (differs in {diffs}: stored {[a.get(k) for k in diffs]}, now "
            f"{[b.get(k) for k in diffs]}); resume it with the code that made it, or start "
            f"another run_dir")


def _tensors(data: dict[str, np.ndarray], dof: int):
    points = torch.as_tensor(data["points"], dtype=torch.float32)
    grasps = grasps_to_sites(data["grasps"], dof)
    success = torch.as_tensor(data["success"])
    return points, grasps, success


def run_snre(rounds: int = 2, *, preset: str = "default", run_dir: str | Path = "runs/snre",
             progress: bool = True, device: str | None = None,
             **overrides: Any) -> SNREResult:
    """Run (or resume) SNRE for ``rounds`` rounds; returns an :class:`SNREResult`.

    Args:
        rounds: ratio ensembles to train (the paper stops at 2 and plans with p_2).
        preset: ``smoke``, ``default`` or ``paper`` (:data:`PRESETS`).
        run_dir: the run directory (created; reused to resume).
        progress: progress bars.
        device: where the networks train (``"cpu"``, ``"cuda"``; ``None``: the CPU); the
            simulator stays on the CPU.
        **overrides: any :class:`SNREConfig` field (``model``, ``objects``, ``seed``, sizes).
    """
    from inference.nre import train_ensemble
    from inference.occupancy import occupancy_iou, train_occupancy
    from sbi_grasp.data.generate import SimulationConfig, check_objects, load_dataset
    from sbi_grasp.data.proposals import UniformProposal
    from sbi_grasp.nets.checkpoint import load_checkpoint, save_checkpoint
    from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig
    from sbi_grasp.nets.ratio import RatioConfig, RatioEnsembleConfig

    if rounds < 0:
        raise ValueError(f"rounds must be ≥ 0, got {rounds}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(SNREConfig)}
    if unknown:
        raise TypeError(f"run_snre got unknown settings {sorted(unknown)}")
    config = SNREConfig(**{**PRESETS[preset], **overrides})
    module = load_model_module(config.model)
    # refuse training objects reserved for evaluation (or unusable) before anything is written
    check_objects(SimulationConfig(objects=config.objects, split="train"))
    root = Path(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    cfg_path = root / "config.json"
    if cfg_path.exists():
        stored = json.loads(cfg_path.read_text())
        stored.setdefault("scenario", "packed")  # a run recorded without it is packed
        stored.setdefault("friction_prior", "paper")  # ... and drew μ from the paper's U(1, 2)
        stored.setdefault("hmc_candidates", 1)  # a run recorded without it had no global moves
        stored.setdefault("hmc_proposal", "prior")  # ... or drew their candidates from p_0
        if stored != json.loads(json.dumps(config.to_dict())):
            diffs = sorted(k for k in stored if stored[k] != config.to_dict().get(k))
            raise ValueError(f"{root} holds a run with another configuration (differs in "
                             f"{diffs}); pass the same settings or another run_dir")
    else:
        _atomic_json(cfg_path, config.to_dict())
    metrics_path = root / "metrics.json"
    metrics: dict[str, Any] = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    datasets: dict[str, Path] = {}
    seeds = np.random.SeedSequence(config.seed).generate_state(8)

    # 1. The occupancy network (the position prior, eq. 4).
    occ_dir = root / "occupancy"
    occ_path = occ_dir / "net.pt"
    if config.occupancy_from is not None and not occ_path.exists():
        occ_dir.mkdir(parents=True, exist_ok=True)
        load_checkpoint(config.occupancy_from, kind="ConvOccupancyNet")  # refuse a bad file
        tmp = occ_path.with_name("net.pt.tmp")
        shutil.copyfile(config.occupancy_from, tmp)
        os.replace(tmp, occ_path)
        metrics["occupancy"] = {"copied_from": config.occupancy_from}
    if not occ_path.exists():
        datasets["occupancy"] = _simulate(
            config, occ_dir / "data", scenes=config.occupancy_scenes, grasps=1,
            proposal=UniformProposal(), seed=int(seeds[0]), split="train", progress=progress)
        data = load_dataset(datasets["occupancy"])
        with torch.random.fork_rng(devices=[]):  # the caller's global stream is left alone
            torch.manual_seed(int(seeds[1]))
            occ = ConvOccupancyNet(ConvONetConfig())
        t0 = time.perf_counter()
        history = train_occupancy(
            occ, torch.as_tensor(data["points"]), torch.as_tensor(data["occ_points"]),
            torch.as_tensor(data["occ_labels"]), epochs=config.occupancy_epochs,
            batch_size=config.occupancy_batch, lr=config.occupancy_lr, seed=int(seeds[1]),
            progress=progress, device=device)
        metrics["occupancy"] = {"history": history, "seconds": time.perf_counter() - t0}
        save_checkpoint(occ_path, occ, occ.config, extra={"run": str(root)})
        _atomic_json(metrics_path, metrics)
    occ, occ_config, _ = load_checkpoint(occ_path, kind="ConvOccupancyNet")
    if config.occupancy_from is None and occ_config != ConvONetConfig():
        raise ValueError(_network_changed(root, "the occupancy network (occupancy/net.pt)",
                                          occ_config, ConvONetConfig()))

    # 2. Rounds: simulate from p_t, train r̂_t.
    estimators = []
    ratio_config = RatioConfig.for_occupancy(occ.config, dof=module.DOF)
    for t in range(rounds):
        rdir = root / f"round-{t}"
        rdir.mkdir(parents=True, exist_ok=True)
        proposal = RunProposal(root, t, config, health_log=rdir / "sampler.jsonl")
        datasets[f"round-{t}"] = _simulate(
            config, rdir / "data", scenes=config.scenes_per_round, grasps=config.grasps_per_scene,
            proposal=proposal, seed=int(seeds[2]) + t, split="train", progress=progress)
        _record_health(metrics, f"round-{t}", rdir / "sampler.jsonl", metrics_path)
        ratio_path = rdir / "ratio.pt"
        if not ratio_path.exists():
            data = load_dataset(datasets[f"round-{t}"])
            points, grasps, success = _tensors(data, module.DOF)
            t0 = time.perf_counter()
            ensemble = train_ensemble(
                ratio_config, occ, points, grasps, success, n_members=config.members,
                seed=int(seeds[3]) + t, progress=progress, device=device, epochs=config.epochs,
                batch_size=config.batch_size, patience=config.patience, loss=config.loss)
            metrics.setdefault(f"round-{t}", {}).update({
                "grasps": int(success.numel()), "positives": int(success.sum()),
                "success_rate": float(success.float().mean()),
                "seconds": time.perf_counter() - t0,
                "histories": getattr(ensemble, "training_histories", None)})
            save_checkpoint(ratio_path, ensemble, ensemble.config, extra={"round": t})
            _atomic_json(metrics_path, metrics)
        ensemble, ens_config, _ = load_checkpoint(ratio_path, kind="RatioEnsemble")
        expected = RatioEnsembleConfig(member=ratio_config, n_members=config.members)
        if ens_config != expected:
            raise ValueError(_network_changed(root, f"the ratio ensemble of round {t} "
                                              f"(round-{t}/ratio.pt)", ens_config, expected))
        estimators.append(ensemble)

    # 3. Table II: the success rate of grasps drawn from each proposal on held-out scenes.
    heldout = metrics.setdefault("heldout", {})
    (root / "heldout").mkdir(parents=True, exist_ok=True)
    proposals = [("uniform", UniformProposal())] + [
        (f"p{t}", RunProposal(root, t, config, health_log=root / "heldout" / f"p{t}.sampler.jsonl"))
        for t in range(rounds + 1)]
    heldout_split = _heldout_split(config.objects)
    for name, proposal in proposals:
        hdir = root / "heldout" / name
        datasets[f"heldout/{name}"] = _simulate(
            config, hdir, scenes=config.heldout_scenes, grasps=config.heldout_grasps,
            proposal=proposal, seed=int(seeds[4]), split=heldout_split, progress=progress)
        if name not in heldout:
            data = load_dataset(hdir)
            per_scene = data["success"].mean(1)
            heldout[name] = {"gsr": float(data["success"].mean()),
                             "per_scene_success": per_scene.tolist(),
                             "reasons": np.bincount(data["reason"].ravel(),
                                                    minlength=len(data["reasons"])).tolist(),
                             "reason_names": list(data["reasons"])}
            _atomic_json(metrics_path, metrics)
        if name != "uniform" and name != "p0":
            heldout.setdefault(name, {})
            _record_health(heldout, name, root / "heldout" / f"{name}.sampler.jsonl",
                           metrics_path, metrics)
    if "iou_heldout" not in metrics.get("occupancy", {}):
        data = load_dataset(root / "heldout" / "uniform")
        iou = occupancy_iou(occ, torch.as_tensor(data["points"]),
                            torch.as_tensor(data["occ_points"]),
                            torch.as_tensor(data["occ_labels"]))
        metrics.setdefault("occupancy", {})["iou_heldout"] = float(iou)
        _atomic_json(metrics_path, metrics)
    return SNREResult(root, config, occ, estimators, datasets, metrics)


def load_run(run_dir: str | Path) -> SNREResult:
    """Load a finished (or partly finished) run's networks and metrics without running anything."""
    from sbi_grasp.nets.checkpoint import load_checkpoint

    root = Path(run_dir)
    cfg_path = root / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{root} is not an SNRE run directory (no config.json)")
    # a run recorded without friction_prior drew μ from the paper's U(1, 2)
    config = SNREConfig(**{"friction_prior": "paper", **json.loads(cfg_path.read_text())})
    occ, _, _ = load_checkpoint(root / "occupancy" / "net.pt", kind="ConvOccupancyNet")
    estimators = []
    t = 0
    while (root / f"round-{t}" / "ratio.pt").exists():
        estimators.append(load_checkpoint(root / f"round-{t}" / "ratio.pt",
                                          kind="RatioEnsemble")[0])
        t += 1
    metrics_path = root / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    datasets = {p.parent.name: p for p in root.glob("*/data")}
    return SNREResult(root, config, occ, estimators, datasets, metrics)
