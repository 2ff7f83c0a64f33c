"""The data-generating process of one scene, and resumable dataset jobs (paper eqs. 17-22).

For scene ``i`` of a dataset with root seed ``s`` the random stream is
``np.random.default_rng(np.random.SeedSequence(s, spawn_key=(i,)))``: any scene can be regenerated
alone, and a run spread over many workers equals a serial one.

One scene:

1. z ~ p(z): a packed or pile scene is built and settled (``sim/scene.py``);
2. I ~ p(I | z, T_WC): a viewpoint is sampled and a noisy depth image rendered (``sim/camera.py``);
3. P = f(I, T_WC, K): the 2048-point cloud in F_S (``perception.py``);
4. occupancy queries and their labels from the posed collision meshes;
5. h ~ proposal(h | P), and S ~ p(S | h, z) by executing every grasp from the settled state
   (``sim/gripper.py``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sbi_grasp.data.proposals import Proposal, proposal_from_name
from sbi_grasp.data.shards import read_shard, shard_is_valid, shard_path, write_shard

__all__ = ["SimulationConfig", "SceneSimulator", "scene_rng", "simulate", "load_dataset",
           "check_objects", "DatasetMismatchError"]

_MAX_SCENE_RETRIES = 20


class DatasetMismatchError(ValueError):
    """An output folder that already holds a dataset made with another configuration."""


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that fixes the content of a dataset.

    Args:
        scenes: number of scenes.
        grasps_per_scene: grasps executed on each settled scene.
        proposal: built-in proposal name (``uniform``, ``topdown``) used when no proposal object
            is given to :func:`simulate`; recorded in ``dataset.json``.
        seed: root seed; scene ``i`` uses ``SeedSequence(seed, spawn_key=(i,))``.
        objects: object set, a folder of URDFs or ``None`` for ``$SBI_GRASP_OBJECTS`` / the
            embedded default.
        split: ``train``, ``test`` or ``heldout`` split of the object set
            (:mod:`sbi_grasp.sim.splits`); a ``train`` split that holds held-out or packed/test
            objects is refused.
        n_objects: fixed object count, or ``None`` for N ~ Pois(4) + 1.
        occupancy_uniform, occupancy_surface: occupancy queries per scene.
        scenes_per_shard: scenes in each shard file.
        depth_noise: ``dex`` (GIGA's model) or ``none``.
        scenario: scene layout, ``packed`` or ``pile`` (:func:`sbi_grasp.sim.scene.build_scene`),
            or ``mixed``: packed and pile scenes alternate
            (:func:`~sbi_grasp.sim.scene.scene_scenario`).
        friction_prior: range of the objects' friction μ, ``robust`` U(0.5, 2) or ``paper``
            U(1, 2) (:data:`sbi_grasp.sim.scene.FRICTION_PRIORS`).
    """

    scenes: int = 8
    grasps_per_scene: int = 100
    proposal: str = "uniform"
    seed: int = 0
    objects: str | None = None
    split: str = "train"
    n_objects: int | None = None
    occupancy_uniform: int = 2048
    occupancy_surface: int = 2048
    scenes_per_shard: int = 4
    depth_noise: str = "dex"
    scenario: str = "packed"
    friction_prior: str = "robust"

    def __post_init__(self) -> None:
        if self.scenes < 1:
            raise ValueError(f"scenes must be ≥ 1, got {self.scenes}")
        if self.grasps_per_scene < 1:
            raise ValueError(f"grasps_per_scene must be ≥ 1, got {self.grasps_per_scene}")
        if self.scenes_per_shard < 1:
            raise ValueError(f"scenes_per_shard must be ≥ 1, got {self.scenes_per_shard}")
        if self.n_objects is not None and self.n_objects < 1:
            raise ValueError(f"n_objects must be ≥ 1 or None, got {self.n_objects}")
        if self.depth_noise not in ("dex", "none"):
            raise ValueError(f"depth_noise must be 'dex' or 'none', got {self.depth_noise!r}")
        from sbi_grasp.sim.scene import check_data_scenario, check_friction_prior
        from sbi_grasp.sim.splits import check_split

        check_split(self.split)
        check_data_scenario(self.scenario)
        check_friction_prior(self.friction_prior)

    @property
    def num_shards(self) -> int:
        return -(-self.scenes // self.scenes_per_shard)

    def shard_scenes(self, k: int) -> range:
        return range(k * self.scenes_per_shard, min(self.scenes, (k + 1) * self.scenes_per_shard))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def scene_rng(seed: int, index: int, attempt: int = 0) -> np.random.Generator:
    """The random stream of scene ``index`` (``attempt`` > 0 when a scene had to be redrawn)."""
    key = (index,) if attempt == 0 else (index, attempt)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


class SceneSimulator:
    """A worker's long-lived simulator: one pybullet world reused for every scene it makes."""

    def __init__(self, config: SimulationConfig, proposal: Proposal | None = None,
                 gui: bool = False) -> None:
        from sbi_grasp.sim.assets import object_set
        from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, NoNoise
        from sbi_grasp.sim.world import World

        self.config = config
        self.proposal = proposal or proposal_from_name(config.proposal)
        self.objects = object_set(config.objects, split=config.split)
        _check_training_split(config, self.objects)
        self.intrinsics = CameraIntrinsics()
        self.noise = DexNoise() if config.depth_noise == "dex" else NoNoise()
        self.world = World(gui=gui)

    def close(self) -> None:
        self.world.close()

    def observe(self, rng: np.random.Generator, index: int = 0):
        """Build scene ``index`` from ``rng`` and observe it: ``(scene, points, T_world_cam)``.

        ``index`` only chooses the layout of a ``mixed`` dataset."""
        from sbi_grasp.perception import point_cloud
        from sbi_grasp.sim.camera import render_depth, sample_viewpoint
        from sbi_grasp.sim.scene import build_scene, scene_scenario

        self.world.reset()
        scene = build_scene(self.world, self.objects, rng, n_objects=self.config.n_objects,
                            scenario=scene_scenario(self.config.scenario, index),
                            friction_prior=self.config.friction_prior)
        T_world_cam = sample_viewpoint(rng)
        depth = render_depth(self.world, self.intrinsics, T_world_cam)
        depth = self.noise.apply(depth, np.random.default_rng(scene.latent.noise_seed))
        points = point_cloud(depth, self.intrinsics.K, T_world_cam, rng=rng)
        return scene, points, T_world_cam

    def simulate_scene(self, index: int) -> dict[str, Any]:
        """Simulate scene ``index`` of the dataset; one record of the shard schema."""
        from sbi_grasp.perception import EmptyCloudError, occupancy_samples

        cfg = self.config
        for attempt in range(_MAX_SCENE_RETRIES):
            rng = scene_rng(cfg.seed, index, attempt)
            try:
                scene, points, T_world_cam = self.observe(rng, index)
            except EmptyCloudError:  # no object in view (or none placed): redraw the scene
                continue
            break
        else:
            raise RuntimeError(f"scene {index}: no observable scene in {_MAX_SCENE_RETRIES} draws")
        occ_points, occ_labels = occupancy_samples(
            scene.posed_meshes(), rng, num_uniform=cfg.occupancy_uniform,
            num_surface=cfg.occupancy_surface)
        grasps = np.asarray(self.proposal.sample(points, cfg.grasps_per_scene, rng), np.float64)
        outcomes = self._execute(scene, grasps)
        return {
            "scene_index": index, "points": points, "T_world_cam": T_world_cam,
            "K": self.intrinsics.K, "grasps": grasps, "success": outcomes.success,
            "reason": outcomes.reason, "occ_points": occ_points, "occ_labels": occ_labels,
            "latent": json.dumps(scene.latent.to_dict()),
        }

    def _execute(self, scene, grasps: np.ndarray):
        from sbi_grasp.sim.gripper import GraspSimulator

        # world.reset() in observe() removed the previous scene's hand: load it anew
        return GraspSimulator(self.world).execute(grasps, scene.object_ids,
                                                  **scene.grasp_dynamics())

    def simulate_shard(self, k: int, root: str | Path) -> Path:
        """Simulate the scenes of shard ``k`` and write it atomically under ``root``."""
        from sbi_grasp.sim.gripper import REASONS

        records = [self.simulate_scene(i) for i in self.config.shard_scenes(k)]
        stacked = {name: [r[name] for r in records] for name in records[0]}
        return write_shard(shard_path(root, k), stacked, REASONS,
                           attrs={"config": self.config.to_dict()})


def check_objects(config: SimulationConfig) -> None:
    """Refuse an object set that cannot make scenes: a missing or empty folder, a URDF that
    does not parse, a collision mesh that does not load (the errors name the file), and a
    ``train`` split holding objects reserved for evaluation (``HeldOutObjectError``)."""
    from sbi_grasp.sim.assets import object_set

    objects = object_set(config.objects, split=config.split)
    _check_training_split(config, objects)
    for spec in objects.objects:
        spec.load_collision_parts()


def _check_training_split(config: SimulationConfig, objects) -> None:
    from sbi_grasp.sim.splits import check_trainable

    if config.split == "train":
        check_trainable((o.name for o in objects.objects), objects.name)


def _short_name(root: Path) -> str:
    """The folder and its parent, ``parent/name`` (just ``name`` when there is no parent)."""
    return "/".join(part for part in (root.parent.name, root.name) if part)


def _holds_shards(root: Path) -> bool:
    return any(root.glob("shard-*.h5"))


def _write_manifest(root: Path, config: SimulationConfig, proposal: Proposal) -> bool:
    """Write ``dataset.json``, or check the one there; returns whether it was (re)written.

    A manifest beside which no shard was ever written (a run that failed before its first
    shard) is replaced by the new configuration.
    """
    manifest = {"config": config.to_dict(), "proposal": getattr(proposal, "name", "custom")}
    path = root / "dataset.json"
    if path.exists() and _holds_shards(root):
        try:
            old = json.loads(path.read_text())
        except ValueError as err:
            raise DatasetMismatchError(f"{path} is not a dataset manifest ({err}); choose "
                                       "another --out or delete it") from err
        old["config"].setdefault("scenario", "packed")  # a manifest without it is packed
        old["config"].setdefault("friction_prior", "paper")  # ... and has the paper's μ
        if old != manifest:
            diffs = sorted(k for k in set(old["config"]) | set(manifest["config"])
                           if old["config"].get(k) != manifest["config"].get(k))
            if old.get("proposal") != manifest["proposal"]:
                diffs.append("proposal")
            raise DatasetMismatchError(
                f"{root} already holds a dataset made with another configuration (differs in "
                f"{diffs}); choose another --out or delete it")
        return False
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, path)
    return True


def simulate(config: SimulationConfig, out: str | Path, *, proposal: Proposal | None = None,
             executor=None, progress: bool = True) -> Path:
    """Generate (or finish) the dataset ``config`` describes under ``out``.

    Shards already present and valid are kept; missing or corrupted ones are (re)generated. A
    killed run restarted with the same arguments therefore completes the same dataset.

    Args:
        config: the dataset's configuration.
        out: output folder (created).
        proposal: a proposal object; ``None`` uses ``config.proposal``.
        executor: where shards are simulated (:mod:`sbi_grasp.data.executors`); ``None`` runs
            them in this process.
        progress: show a progress bar (scenes, rate and ETA).
    """
    from tqdm.auto import tqdm

    from sbi_grasp.data.executors import SerialExecutor

    root = Path(out)
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"{root} is a file, not a folder for the dataset")
    proposal = proposal or proposal_from_name(config.proposal)
    executor = executor or SerialExecutor()
    # Everything that can be checked up front is, before anything is written.
    check_objects(config)
    start = getattr(executor, "start", None)
    if start is not None:
        start()
    root.mkdir(parents=True, exist_ok=True)
    wrote_manifest = _write_manifest(root, config, proposal)
    try:
        for stale in root.glob("*.tmp"):
            stale.unlink()
        todo = [k for k in range(config.num_shards) if not shard_is_valid(shard_path(root, k))]
        done_scenes = config.scenes - sum(len(config.shard_scenes(k)) for k in todo)
        with tqdm(total=config.scenes, initial=done_scenes, unit="scene", disable=not progress,
                  desc=f"simulate {_short_name(root)}") as bar:
            for k in executor.run_shards(config, proposal, todo, root):
                bar.update(len(config.shard_scenes(k)))
    except BaseException:
        # A run that failed before its first shard leaves no manifest behind.
        if wrote_manifest and not _holds_shards(root):
            (root / "dataset.json").unlink(missing_ok=True)
        raise
    return root


def load_dataset(root: str | Path) -> dict[str, np.ndarray]:
    """Concatenate every shard of a finished dataset (scene order), verifying checksums."""
    root = Path(root)
    manifest_path = root / "dataset.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{root} holds no dataset (no dataset.json)")
    config = SimulationConfig(**{"friction_prior": "paper",
                                 **json.loads(manifest_path.read_text())["config"]})
    parts = []
    for k in range(config.num_shards):
        path = shard_path(root, k)
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: the dataset is incomplete; rerun simulate")
        parts.append(read_shard(path))
    out = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]
           if name != "reasons"}
    out["reasons"] = parts[0]["reasons"]
    return out
