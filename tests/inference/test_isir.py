"""The i-SIR global moves with a kernel-mixture proposal: normalised, exact, and mixing.

Targets with known answers on R³ × S³: the prior p_0 = N(0, I₃) × U(S³) (exact sampler,
normalised density) and a learned-ratio stand-in R(x, q) = B(q) Σ_m w_m N(x; a_m, σ² I) with
a Bingham factor B(q) = exp(β (μ·q)²). The prior masses of the Gaussian terms are equal
(|a_m| equal), so mode m holds w_m / Σ w of the posterior, and E[(μ·q)²] is a one-dimensional
integral (μ·q has density ∝ (1 − t²)^½ under U(S³)).

Statistical tolerances. Normalisation checks compare a Monte Carlo mean with its known value
to 5 standard errors (sd of the terms / √n). Posterior checks use 5 standard errors estimated
from the spread between independent chains, with a floor (stated per test) for the few chains;
a correct sampler fails each with probability well below 1e-4, and the wrong weights
tested in ``test_weights_without_the_proposal_density_are_biased`` move the answer by many
times the tolerance.
"""

import math

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch

from inference.isir import MixtureProposal, fit_mixture, sample_with_global_moves
from models.sphere import UniformSphere

torch.set_num_threads(1)

_LOG_AREA_S3 = math.log(2 * math.pi ** 2)
_LOG_2PI = math.log(2 * math.pi)


class _PriorDefensive:
    """N(0, I₃) × U(S^{d-1}): p_0 of :class:`_Target`, normalised."""

    def __init__(self, dim: int = 4) -> None:
        self.dim = dim
        self._log_u = -(math.log(2.0) + dim / 2 * math.log(math.pi) - math.lgamma(dim / 2))

    def sample(self, n, gen):
        q = torch.randn(n, self.dim, generator=gen)
        return {"x": torch.randn(n, 3, generator=gen), "q": q / q.norm(dim=-1, keepdim=True)}

    def log_prob(self, x, q):
        x = x.double()
        return -0.5 * (x * x).sum(-1) - 1.5 * _LOG_2PI + self._log_u


class _Target:
    """The posterior stand-in (module docstring), with the methods the sampler calls."""

    ratios = [None]

    def __init__(self, weights=(3.0, 1.0), sigma: float = 0.3, beta: float = 4.0) -> None:
        self.a = torch.tensor([[2.3, 0.0, 0.0], [-2.3, 0.0, 0.0]])
        self.log_w = torch.log(torch.tensor(weights))
        self.sigma, self.beta = sigma, beta
        self.mu = torch.tensor([0.0, 0.0, 0.6, 0.8])
        self.module = self
        self.last_init = None

    @staticmethod
    def to_grasp(x, q):
        return torch.cat([x, q], -1)

    def log_ratio(self, h):
        x, q = h[..., :3], h[..., 3:]
        d = ((x[..., None, :] - self.a) ** 2).sum(-1)
        lr = torch.logsumexp(self.log_w - d / (2 * self.sigma ** 2), -1)
        return lr + self.beta * (q @ self.mu) ** 2

    def log_density(self, values):
        x, q = values["x"], values["q"]
        return (-0.5 * (x * x).sum(-1) - 1.5 * _LOG_2PI - _LOG_AREA_S3
                + self.log_ratio(torch.cat([x, q], -1)))

    def conditioned_model(self):
        def model():
            x = pyro.sample("x", dist.Normal(torch.zeros(3), 1.0).to_event(1))
            q = pyro.sample("q", UniformSphere(4))
            pyro.factor("ratio", self.log_ratio(torch.cat([x, q], -1)))
        return model

    def sample_prior(self, n, seed=None):
        return _PriorDefensive().sample(n, torch.Generator().manual_seed(seed))

    def initial_points(self, num_chains, pool, seed):
        # every chain starts in the +a mode: only global moves can reach the other one
        s = self.sample_prior(num_chains, seed)
        s["x"] = self.a[0] + 0.1 * s["x"]
        self.last_init = {"sir_ess": 1.0, "distinct_starts": num_chains}
        return s

    def plus_fraction(self) -> float:
        w = self.log_w.exp()
        return float(w[0] / w.sum())

    def mean_mu_q2(self) -> float:
        t = np.linspace(-1, 1, 200_001)
        base = np.sqrt(1 - t * t) * np.exp(self.beta * t * t)
        return float((t * t * base).sum() / base.sum())


def _mixture(dim=4, antipodal=True, alpha=0.2, seed=0):
    g = torch.Generator().manual_seed(seed)
    cq = torch.randn(5, dim, generator=g)
    return MixtureProposal(torch.randn(5, 3, generator=g), cq / cq.norm(dim=-1, keepdim=True),
                           torch.randn(5, generator=g), torch.tensor([0.2, 0.3, 0.4]), 6.0,
                           _PriorDefensive(dim), alpha=alpha, antipodal=antipodal)


@pytest.mark.parametrize("dim,antipodal", [(4, True), (4, False), (2, False)])
def test_mixture_density_is_normalised_and_matches_its_sampler(dim, antipodal):
    g = _mixture(dim, antipodal)
    n = 200_000
    gen = torch.Generator().manual_seed(1)
    # E_p[g/p] = 1 for draws of a normalised p (the prior): g integrates to one
    p = _PriorDefensive(dim)
    s = p.sample(n, gen)
    r = torch.exp(g.log_prob(s["x"], s["q"]) - p.log_prob(s["x"], s["q"]))
    assert abs(float(r.mean()) - 1) < 5 * float(r.std()) / math.sqrt(n)
    # E_g[p/g] = 1 for draws of g: its sampler draws its density
    s = g.sample(n, gen)
    r = torch.exp(p.log_prob(s["x"], s["q"]) - g.log_prob(s["x"], s["q"]))
    assert abs(float(r.mean()) - 1) < 5 * float(r.std()) / math.sqrt(n)


def test_antipodal_kernel_is_sign_invariant():
    g = _mixture(4, True)
    s = g.sample(1000, torch.Generator().manual_seed(2))
    assert torch.allclose(g.log_prob(s["x"], s["q"]), g.log_prob(s["x"], -s["q"]))


def _run(target, proposal, candidates=16, chains=16, draws=60, seed=3):
    grouped, info = sample_with_global_moves(target, draws, num_chains=chains, warmup_steps=10,
                                             num_steps=4, candidates=candidates, seed=seed,
                                             proposal=proposal)
    return grouped, info


def _per_chain(grouped, target):
    plus = (grouped["x"][..., 0] > 0).double().mean(1).numpy()
    mq2 = ((grouped["q"] @ target.mu) ** 2).double().mean(1).numpy()
    return plus, mq2


def _fitted(target, seed=0):
    return fit_mixture(target, pool=8192, components=256, defensive=_PriorDefensive(),
                       seed=seed)


def test_mixture_moves_sample_the_exact_posterior():
    target = _Target(weights=(3.0, 1.0))
    g, info = _fitted(target)
    assert 0 < info["stage_ess"] <= 1
    grouped, run = _run(target, g)
    plus, mq2 = _per_chain(grouped, target)
    se = plus.std(ddof=1) / math.sqrt(len(plus))
    # floor 0.02: 16 chains estimate the spread between chains only roughly
    assert abs(plus.mean() - target.plus_fraction()) < 5 * max(se, 0.02), (plus.mean(), se)
    se = mq2.std(ddof=1) / math.sqrt(len(mq2))
    assert abs(mq2.mean() - target.mean_mu_q2()) < 5 * max(se, 0.01), (mq2.mean(), se)
    assert run["moved"] > 0.5


def test_weights_without_the_proposal_density_are_biased():
    # The same run choosing candidates by π̃ alone (forgetting the 1/g of the i-SIR weight)
    # targets about π²/g: the heavier mode's share moves far outside the tolerance above.
    target = _Target(weights=(3.0, 1.0))
    g, _ = _fitted(target)
    wrong = MixtureProposal(g.x, g.q, g.log_w, g.scale, g.kappa, g.defensive, g.alpha)
    wrong.log_prob = lambda x, q: torch.zeros(len(x), dtype=torch.float64)
    grouped, _ = _run(target, wrong)
    plus, _ = _per_chain(grouped, target)
    assert plus.mean() - target.plus_fraction() > 0.1


def test_mixture_mixes_where_prior_candidates_do_not():
    # Narrow modes: among 16 p_0 candidates almost never one as good as the current state.
    target = _Target(weights=(1.0, 1.0), sigma=0.08)
    grouped, run = _run(target, "prior")
    plus, _ = _per_chain(grouped, target)
    assert run["moved"] < 0.02
    # the chains stay in the +a mode they started from (a rare one crosses once)
    assert (plus == 1).sum() >= 12 and plus.mean() > 0.9
    g, _ = fit_mixture(target, pool=32768, components=256, defensive=_PriorDefensive(), seed=1)
    grouped, run = _run(target, g)
    plus, _ = _per_chain(grouped, target)
    se = plus.std(ddof=1) / math.sqrt(len(plus))
    assert run["moved"] > 0.1  # against ~0.002 with p_0 candidates
    assert abs(plus.mean() - 0.5) < 5 * max(se, 0.02), (plus.mean(), se)
    assert (plus < 1).sum() >= 12  # most chains visited the far mode


def test_proposal_names_are_checked():
    with pytest.raises(ValueError, match="proposal must be one of"):
        _run(_Target(), "posterior")
