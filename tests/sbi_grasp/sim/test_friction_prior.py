"""The friction prior: the robust U(0.5, 2) beside the paper's U(1, 2), in scenes, datasets and
runs."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from sbi_grasp.cli import main
from sbi_grasp.data.generate import (
    DatasetMismatchError,
    SimulationConfig,
    load_dataset,
    simulate,
)
from sbi_grasp.sim.assets import object_set
from sbi_grasp.sim.scene import FRICTION_PRIORS, build_scene
from sbi_grasp.sim.world import World

TINY = dict(scenes=2, grasps_per_scene=2, occupancy_uniform=8, occupancy_surface=8,
            scenes_per_shard=1, n_objects=1)


@pytest.fixture(scope="module")
def world():
    with World() as w:
        yield w


def test_priors_share_the_scene_and_differ_only_in_friction(world):
    """One uniform number draws μ under either prior: same scene, μ mapped affinely."""
    objects = object_set(None, "train")
    paper = build_scene(world, objects, np.random.default_rng(3), n_objects=3).latent
    robust = build_scene(world, objects, np.random.default_rng(3), n_objects=3,
                         friction_prior="robust")
    (a0, b0), (a1, b1) = FRICTION_PRIORS["paper"], FRICTION_PRIORS["robust"]
    u = (paper.lateral_friction - a0) / (b0 - a0)
    assert robust.latent.lateral_friction == pytest.approx(a1 + (b1 - a1) * u, abs=1e-12)
    assert robust.latent.object_names == paper.object_names
    np.testing.assert_allclose(robust.latent.table_pose, paper.table_pose)
    assert robust.latent.finger_force == paper.finger_force
    assert robust.latent.noise_seed == paper.noise_seed
    ratio = robust.latent.spinning_friction / robust.latent.lateral_friction
    assert ratio == pytest.approx(paper.spinning_friction / paper.lateral_friction)
    # the objects in pybullet carry the drawn μ
    for body in robust.object_ids:
        info = world.p.getDynamicsInfo(body, -1)
        assert info[1] == pytest.approx(robust.latent.lateral_friction)


def test_robust_prior_reaches_below_one(world):
    """μ ~ U(0.5, 2) puts a third of its mass below the benchmark's 1.0.

    Tolerance: of 48 draws the count below 1.0 is Binomial(48, 1/3), mean 16, sd 3.3; the test
    accepts 6..26 (±3 sd) and fails for the paper's prior, which never goes below 1.0.
    """
    objects = object_set(None, "train")
    mus = np.array([build_scene(world, objects, np.random.default_rng(100 + i), n_objects=1,
                                friction_prior="robust", settle_max_steps=0)
                    .latent.lateral_friction for i in range(48)])
    assert np.all((mus >= 0.5) & (mus <= 2.0))
    assert 6 <= int((mus < 1.0).sum()) <= 26, np.sort(mus)


def test_unknown_prior_is_refused(world):
    with pytest.raises(ValueError, match="unknown friction prior 'low'"):
        build_scene(world, object_set(None, "train"), np.random.default_rng(0),
                    friction_prior="low")
    with pytest.raises(ValueError, match="unknown friction prior"):
        SimulationConfig(friction_prior="U(0, 1)")
    from inference.snre import PRESETS, SNREConfig

    with pytest.raises(ValueError, match="unknown friction prior"):
        SNREConfig(friction_prior="uniform")
    assert PRESETS["default"]["friction_prior"] == PRESETS["paper"]["friction_prior"] == "robust"


def test_dataset_records_the_prior_and_resumes_only_with_it(tmp_path):
    root = simulate(SimulationConfig(**TINY, friction_prior="robust"), tmp_path / "r",
                    progress=False)
    assert json.loads((root / "dataset.json").read_text())["config"]["friction_prior"] == "robust"
    with pytest.raises(DatasetMismatchError, match="friction_prior"):
        simulate(SimulationConfig(**TINY, friction_prior="paper"), root, progress=False)
    paper = simulate(SimulationConfig(**TINY, friction_prior="paper"), tmp_path / "p",
                     progress=False)
    mus = {}
    for name, r in (("robust", root), ("paper", paper)):
        latents = [json.loads(s) for s in load_dataset(r)["latent"]]
        mus[name] = np.array([z["lateral_friction"] for z in latents])
        assert all(z["object_names"] for z in latents)
    np.testing.assert_allclose(mus["robust"], 0.5 + 1.5 * (mus["paper"] - 1.0), atol=1e-12)


def test_a_manifest_without_the_prior_is_the_papers(tmp_path):
    """Datasets written before the option existed drew μ from U(1, 2): they resume as ``paper``."""
    root = simulate(SimulationConfig(**TINY, friction_prior="paper"), tmp_path, progress=False)
    manifest = json.loads((root / "dataset.json").read_text())
    del manifest["config"]["friction_prior"]
    (root / "dataset.json").write_text(json.dumps(manifest))
    simulate(SimulationConfig(**TINY, friction_prior="paper"), root, progress=False)
    with pytest.raises(DatasetMismatchError, match="friction_prior"):
        simulate(SimulationConfig(**TINY, friction_prior="robust"), root, progress=False)


def test_simulate_command_takes_the_prior(tmp_path):
    out = tmp_path / "d"
    res = CliRunner().invoke(main, ["simulate", "--scenes", "1", "--grasps-per-scene", "2",
                                    "--n-objects", "1", "--occupancy-uniform", "8",
                                    "--occupancy-surface", "8", "--friction-prior", "paper",
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "dataset.json").read_text())["config"]["friction_prior"] == "paper"
    res = CliRunner().invoke(main, ["simulate", "--friction-prior", "low", "--out", str(out)])
    assert res.exit_code != 0 and "low" in res.output
