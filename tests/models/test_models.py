"""The model files: both directions of the S site, and a prior swapped by editing one line."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pyro
import pytest
import torch
from pyro import poutine
from scipy.special import iv

from inference.posterior import GraspPosterior
from models import packed_6dof, topdown_4dof
from models.context import GraspContext, learned_likelihood
from sbi_grasp.geometry import TOP_DOWN
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig

POINTS = np.random.default_rng(0).uniform([0.1, 0.1, 0.05], [0.2, 0.2, 0.12], (2048, 3))


@pytest.fixture(scope="module")
def occupancy():
    return ConvOccupancyNet(ConvONetConfig(), seed=0).eval()


def test_generative_direction_runs_the_simulator(occupancy):
    calls = []

    def simulate(h):
        calls.append(h.shape)
        return (h[:, 2] > 0.1).float()

    planes = occupancy.encode(torch.as_tensor(POINTS, dtype=torch.float32)[None])
    ctx = GraspContext(planes=planes, occupancy=occupancy, simulate=simulate)
    with pyro.plate("grasps", 8):
        tr = poutine.trace(packed_6dof.model).get_trace(ctx)
    assert calls == [torch.Size([8, 7])]
    assert tr.nodes["S"]["value"].shape == (8,)
    np.testing.assert_array_equal(tr.nodes["S"]["value"].numpy(),
                                  (tr.nodes["x"]["value"][:, 2] > 0.1).float().numpy())
    with pytest.raises(NotImplementedError, match="intractable"):
        tr.log_prob_sum()


def test_inference_direction_uses_the_learned_ratio(occupancy):
    planes = occupancy.encode(torch.as_tensor(POINTS, dtype=torch.float32)[None])
    ctx = GraspContext(planes=planes, occupancy=occupancy)

    def ratio(h, s):  # log r = 10 x_z: a known stand-in for a trained ensemble
        return 10 * h[..., 2] * s

    with pyro.plate("grasps", 5), learned_likelihood([ratio, ratio]):
        tr = poutine.trace(topdown_4dof.model).get_trace(ctx, S=torch.tensor(1.0))
    tr.compute_log_prob()
    x = tr.nodes["x"]["value"]
    assert tr.nodes["q"]["value"].shape == (5, 2)
    torch.testing.assert_close(tr.nodes["S"]["log_prob"], 20 * x[:, 2])
    with pytest.raises(ValueError, match="observed"), learned_likelihood(ratio):
        poutine.trace(packed_6dof.model).get_trace(ctx)


def _fork(tmp_path: Path, old: str, new: str):
    src = Path(packed_6dof.__file__).read_text()
    assert old in src
    path = tmp_path / "forked_model.py"
    path.write_text(src.replace(old, new))
    spec = importlib.util.spec_from_file_location("forked_model", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["forked_model"] = module
    spec.loader.exec_module(module)
    return module


def test_swapping_the_orientation_prior_changes_the_samples(tmp_path, occupancy):
    kappa = 20.0
    fork = _fork(tmp_path, 'q = pyro.sample("q", priors.uniform_orientation(4))',
                 f'q = pyro.sample("q", priors.top_down_orientation(kappa={kappa}))')
    mu = torch.tensor(TOP_DOWN)
    truth = iv(2, kappa) / iv(1, kappa)  # E[μ·q] of vMF(μ, κ) on S³
    uniform = GraspPosterior(POINTS, occupancy, model=packed_6dof).sample_prior(4000, seed=0)
    swapped = GraspPosterior(POINTS, occupancy, model=fork)
    exact = swapped.sample_prior(4000, seed=0)
    # Uniform on S³: E[μ·q] = 0 with sd 0.5 per draw → 5 standard errors of 4000 draws ≈ 0.04.
    assert abs(float((uniform["q"] @ mu).mean())) < 0.04
    # vMF: sd of μ·q is below 0.2 for κ = 20 → 5 standard errors ≈ 0.016.
    assert abs(float((exact["q"] @ mu).mean()) - truth) < 0.016
    # The same prior reached by GeodesicHMC through the model file (no ratios: p_0 itself);
    # 64 chains × 150 draws, autocorrelated: a looser 0.03.
    hmc = swapped.sample(150, num_chains=64, warmup_steps=100, seed=1)
    assert abs(float((hmc["q"] @ mu).mean()) - truth) < 0.03


def test_position_prior_swap(tmp_path, occupancy):
    fork = _fork(tmp_path, 'x = pyro.sample("x", priors.OccupancyPrior(context.occupancy_logits, '
                           'context.workspace))',
                 'x = pyro.sample("x", priors.uniform_position(context.workspace))')
    x = GraspPosterior(POINTS, occupancy, model=fork).sample_prior(4000, seed=0)["x"]
    # U(0, 0.3)³: mean 0.15, sd 0.087 → 5 standard errors ≈ 0.007 per axis.
    assert torch.all((x.mean(0) - 0.15).abs() < 0.007)


def test_occupancy_prior_samples_a_nearly_empty_scene():
    from models.priors import OccupancyPrior

    # Occupied only in a 1 cm cube: acceptance (0.01 / 0.3)^3 ≈ 3.7e-5 per uniform proposal.
    lo, hi = torch.tensor([0.1, 0.2, 0.05]), torch.tensor([0.11, 0.21, 0.06])

    def logits(x):
        inside = ((x >= lo) & (x <= hi)).all(-1)
        return torch.where(inside, torch.tensor(20.0), torch.tensor(-40.0))

    prior = OccupancyPrior(logits)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        for n in (1, 5):
            x = prior.sample((n,))
            assert x.shape == (n, 3) and ((x >= lo) & (x <= hi)).all()
        # Nothing occupied at all: a clear error once the budget is spent, not a hang.
        with pytest.raises(RuntimeError, match="almost nothing occupied"):
            OccupancyPrior(lambda x: torch.full(x.shape[:-1], -40.0)).sample((1,))
