"""GraspPosterior with the shipped models: bad input, side effects, seeds, devices, the grid
proposal and the MAP's settings."""

import math
import time
import warnings

import numpy as np
import pytest
import torch

from inference.models_store import load_trained
from inference.posterior import GraspPosterior
from models.priors import GridProposal, OccupancyPrior, PriorSamplingWarning

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cloud():
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    rng = np.random.default_rng(3)
    intr = CameraIntrinsics()
    with World() as world:
        build_scene(world, object_set(None, "test"), rng, n_objects=4)
        T = sample_viewpoint(rng)
        depth = DexNoise().apply(render_depth(world, intr, T), rng)
        return point_cloud(depth, intr.K, T, rng)


@pytest.fixture(scope="module")
def six():
    return load_trained(None, model="packed_6dof")


@pytest.fixture(scope="module")
def post(six, cloud):
    return six.posterior(cloud)


def test_log_prob_refuses_nan_and_takes_one_grasp(post):
    x = torch.tensor([[0.15, 0.15, 0.08], [0.1, 0.12, 0.07]])
    q = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, 0.0, 1.0], [1.0, 0, 0, 1]]), dim=-1)
    both = post.log_prob(x, q)
    assert both.shape == (2,)
    one = post.log_prob(x[0], q[0])
    assert one.shape == ()
    torch.testing.assert_close(one, both[0])
    with pytest.raises(ValueError, match="finite"):
        post.log_prob(x.clone().fill_(math.nan), q)
    with pytest.raises(ValueError, match=r"\(N, 3\).*\(N, 4\)"):
        post.log_prob(x[0], q)
    with pytest.raises(ValueError, match=r"\(N, 3\).*\(N, 4\)"):
        post.log_prob(x[:, :2], q)


def test_counts_are_checked_with_the_argument_named(post):
    with pytest.raises(ValueError, match="num_candidates"):
        post.map(num_candidates=0)
    with pytest.raises(ValueError, match="num_candidates"):
        post.map(num_candidates=2.5)
    with pytest.raises(ValueError, match="top_k"):
        post.map(top_k=0)
    with pytest.raises(ValueError, match="num_samples"):
        post.sample(0, num_chains=2, warmup_steps=0)
    with pytest.raises(ValueError, match="num_chains"):
        post.sample(1, num_chains=0, warmup_steps=0)
    with pytest.raises(ValueError, match="proposal"):
        post.map(proposal="uniform")


def test_dof_mismatch_names_both(six, cloud, tmp_path):
    with pytest.raises(ValueError, match=r"topdown_4dof is 4-DoF.*6-DoF"):
        GraspPosterior(cloud, six.occupancy, six.ratios, model="topdown_4dof")
    # A model folder whose model.json names the 4-DoF file beside 6-DoF checkpoints.
    import json
    import shutil

    from inference.models_store import shipped_model_dir

    src = shipped_model_dir("packed_6dof")
    for f in src.iterdir():
        shutil.copy(f, tmp_path / f.name)
    info = json.loads((tmp_path / "model.json").read_text())
    (tmp_path / "model.json").write_text(json.dumps({**info, "model": "topdown_4dof"}))
    with pytest.raises(ValueError, match=r"4-DoF model file 'topdown_4dof'.*ratio-0.pt.*6-DoF"):
        load_trained(tmp_path)


def test_an_empty_occupancy_fails_early(six):
    empty = np.zeros((2048, 3))
    post = six.posterior(empty)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="nothing occupied"):
        post.map()
    with pytest.raises(ValueError, match="nothing occupied"):
        post.sample_prior(100)
    # Seconds, not the rejection sampler's whole budget (tens of seconds).
    assert time.perf_counter() - t0 < 5


def test_the_callers_networks_are_left_alone(six, cloud):
    occ = six.occupancy
    modes = [m.training for m in occ.modules()]
    flags = [p.requires_grad for p in occ.parameters()]
    occ.train()
    for p in occ.parameters():
        p.requires_grad_(True)
    for r in six.ratios:
        r.train()
        for p in r.parameters():
            p.requires_grad_(True)
    try:
        post = GraspPosterior(cloud, occ, six.ratios)
        post.map(num_candidates=64, top_k=2, num_steps=3, seed=0)
        x = torch.tensor([[0.15, 0.15, 0.08]])
        post.log_prob(x, torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
        for net in (occ, *six.ratios):
            assert all(m.training for m in net.modules())
            assert all(p.requires_grad and p.grad is None for p in net.parameters())
    finally:
        for m, mode in zip(occ.modules(), modes, strict=True):
            m.training = mode
        for p, flag in zip(occ.parameters(), flags, strict=True):
            p.requires_grad_(flag)
        for r in six.ratios:
            r.eval()


def test_seed_none_is_fresh_and_the_global_generator_untouched(post):
    state = torch.random.get_rng_state()
    a = post.sample_prior(50)
    b = post.sample_prior(50)
    assert not torch.equal(a["x"], b["x"])
    c, d = post.sample_prior(50, seed=4), post.sample_prior(50, seed=4)
    assert torch.equal(c["x"], d["x"]) and torch.equal(c["q"], d["q"])
    p, r = post.sample_proposal(50), post.sample_proposal(50)
    assert not torch.equal(p["x"], r["x"])
    m1 = post.map(num_candidates=64, top_k=2, num_steps=2)
    m2 = post.map(num_candidates=64, top_k=2, num_steps=2)
    assert not torch.equal(m1["grasp"], m2["grasp"])
    assert torch.equal(state, torch.random.get_rng_state())


def test_everything_lives_on_the_posteriors_device(post):
    dev = post.device
    assert post.points.device == dev and post.S.device == dev
    assert all(p.device == dev for p in post.planes)
    def tensors(obj, depth=0):
        if isinstance(obj, torch.Tensor):
            yield obj
        elif isinstance(obj, list | tuple):
            for v in obj:
                yield from tensors(v, depth)
        elif depth < 2 and hasattr(obj, "__dict__") and not isinstance(obj, torch.nn.Module):
            for v in vars(obj).values():
                yield from tensors(v, depth + 1)

    for b in post._bound:
        found = list(tensors(b))
        assert found and all(t.device == dev for t in found)
    assert post.grid_proposal().probs.device == dev
    res = post.map(num_candidates=64, top_k=3, num_steps=2, seed=0, return_all=True)
    assert all(res[k].device == dev for k in ("x", "q", "log_prob", "grasp", "grasps"))
    cands = post.sample_proposal(10, seed=0)
    assert all(v.device == dev for v in cands.values())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_the_map_runs_on_cuda(six, cloud):
    post = load_trained(None, model="packed_6dof", device="cuda").posterior(cloud)
    res = post.map(num_candidates=256, top_k=4, num_steps=5, seed=0, return_all=True)
    assert res["grasp"].device.type == "cuda" and res["grasps"].device.type == "cuda"
    cpu = six.posterior(cloud).map(num_candidates=256, top_k=4, num_steps=5, seed=0)
    assert abs(float(res["log_prob"]) - float(cpu["log_prob"])) < 1.0


def test_grid_proposal_density_is_exact_and_its_draws_follow_it(post):
    grid = post.grid_proposal()
    assert isinstance(grid, GridProposal)
    r, cell = grid.resolution, grid.cell
    # The density integrates to one: constant per cell, the cells' masses sum to 1.
    centres = (torch.stack(torch.meshgrid(*[torch.arange(r)] * 3, indexing="ij"), -1)
               .reshape(-1, 3) + 0.5) * cell
    mass = grid.log_prob(centres).exp() * cell**3
    assert float(mass.sum()) == pytest.approx(1.0, rel=1e-4)
    assert bool((mass > 0).all())  # the floor: every cell can be drawn
    # 200,000 draws: each of the 20 heaviest cells gets its share within 5 binomial sd.
    n = 200_000
    gen = torch.Generator().manual_seed(0)
    x = grid.sample(n, generator=gen)
    assert bool(grid.workspace.contains(x).all())
    ijk = torch.floor(x / cell).long().clamp(0, r - 1)
    counts = torch.bincount((ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2], minlength=r**3)
    heavy = torch.topk(grid.probs, 20).indices
    p = grid.probs[heavy].double()
    sd = (n * p * (1 - p)).sqrt()
    assert bool(((counts[heavy] - n * p).abs() < 5 * sd).all())
    # It follows the occupancy prior: its heaviest cell is occupied.
    prior = post._site_dists()[0]
    assert isinstance(prior, OccupancyPrior)
    assert float(torch.sigmoid(prior.logits(centres[heavy[:1]]))) > 0.5


def test_the_paper_settings_stay_reachable(six, cloud):
    """The map-paper preset is the paper's MAP (exact p_0 candidates, 100 steps); the map
    preset stops within 30."""
    from inference.pipeline import MapProposer, resolve_planner

    post = six.posterior(cloud)
    runs = {name: post.map(seed=0, return_all=True,
                           **MapProposer(resolve_planner("packed_6dof", name).preset).kwargs)
            for name in ("map-paper", "map")}
    assert runs["map-paper"]["steps"] == 100
    assert runs["map"]["steps"] <= 30
    assert runs["map-paper"]["grasps"].shape == runs["map"]["grasps"].shape == (20, 7)
    # Both find a high-density grasp: the MAP's log posterior is above every candidate's
    # start by construction; here both beat the best of 1800 prior draws unrefined.
    c = post.sample_prior(1800, seed=1)
    with torch.no_grad():
        best_start = float(post.log_prob(c["x"], c["q"]).max())
    assert all(float(r["log_prob"]) > best_start - 0.5 for r in runs.values())


def test_the_trace_free_density_equals_the_models_trace(post):
    c = post.sample_proposal(200, seed=2)
    with torch.no_grad():
        fast = post.log_density(c)
        slow = post.log_prob(c["x"], c["q"])
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)


def test_a_nearly_empty_view_samples_with_a_warning():
    # One thin slab occupied (0.3 mm thick, ~1e-3 of the workspace), a budget too small for
    # rejection sampling alone: the sampler resamples the rest and says so.
    def logits(x):
        return torch.where((x[:, 2] - 0.1).abs() < 0.00015, 8.0, -40.0)

    prior = OccupancyPrior(logits, max_proposals=1)
    import models.priors as priors

    budget = priors._MIN_PROPOSAL_BUDGET
    priors._MIN_PROPOSAL_BUDGET = 20_000
    try:
        with warnings.catch_warnings(record=True) as caught, torch.random.fork_rng():
            warnings.simplefilter("always")
            torch.manual_seed(0)
            x = prior.sample((500,))
    finally:
        priors._MIN_PROPOSAL_BUDGET = budget
    assert x.shape == (500, 3)
    assert bool(((x[:, 2] - 0.1).abs() < 0.00015).all())  # every draw on the slab
    assert any(issubclass(w.category, PriorSamplingWarning) and "resampled" in str(w.message)
               for w in caught)
    # Nothing occupied at all: still an error, naming the problem.
    empty = OccupancyPrior(lambda x: torch.full((len(x),), -40.0), max_proposals=1)
    priors._MIN_PROPOSAL_BUDGET = 20_000
    try:
        with pytest.raises(RuntimeError, match="almost nothing occupied"):
            empty.sample((10,))
    finally:
        priors._MIN_PROPOSAL_BUDGET = budget


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal without CUDA")
def test_cuda_without_a_gpu_is_refused_clearly(tmp_path, cloud):
    from click.testing import CliRunner

    from sbi_grasp.cli import main

    with pytest.raises(ValueError, match="CUDA is not available"):
        load_trained(None, model="packed_6dof", device="cuda")
    np.save(tmp_path / "cloud.npy", cloud)
    result = CliRunner().invoke(main, ["--device", "cuda", "plan", str(tmp_path / "cloud.npy"),
                                       "--samples", "0"])
    assert result.exit_code != 0
    assert "CUDA is not available" in result.output
    # The default stays the CPU, and a plan runs there.
    result = CliRunner().invoke(main, ["--device", "cpu", "plan", str(tmp_path / "cloud.npy"),
                                       "--samples", "0"])
    assert result.exit_code == 0, result.output
