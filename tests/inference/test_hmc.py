"""GeodesicHMC against analytic targets, integrator properties, per-chain independence, errors.

Statistical tolerances: a posterior expectation is checked to 5 Monte Carlo standard errors,
SE = sd / sqrt(ESS) with the ESS of ArviZ (rank-normalised bulk ESS over all chains), so a correct
sampler fails a single check with probability below 1e-5.
"""

import json
import math

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import scipy.special
import scipy.stats
import torch
from arviz_stats.base import array_stats
from pyro.infer import MCMC

from inference.hmc import GeodesicHMC, chains, geodesic_flow, geodesic_leapfrog
from models.sphere import UniformSphere, VonMisesFisher

torch.set_num_threads(1)

MU = torch.tensor([0.0, 0.6, 0.0, 0.8])


def _ess(x: np.ndarray) -> float:
    """Bulk ESS of draws ``x: (chains, draws)``."""
    return float(array_stats.ess(np.asarray(x, dtype=float), chain_axis=0, draw_axis=1))


def _assert_mean(x: np.ndarray, truth: float, nse: float = 5.0) -> float:
    se = float(np.std(x)) / math.sqrt(_ess(x))
    assert abs(float(np.mean(x)) - truth) < nse * se, (float(np.mean(x)), truth, se)
    return se


def _run(model, num_chains, warmup, samples, seed=0, **kw):
    kernel = GeodesicHMC(model, num_chains=num_chains, seed=seed, **kw)
    mcmc = MCMC(kernel, num_samples=samples, warmup_steps=warmup, disable_progbar=True)
    mcmc.run()
    return kernel, mcmc


def vmf_factor_model():
    q = pyro.sample("q", UniformSphere(4))
    pyro.factor("vmf", 10.0 * (q * MU).sum(-1))


@pytest.mark.slow
def test_vmf_s3_mean_resultant_length():
    # Uniform prior on S^3 times a factor exp(κ μ·q), κ = 10: the vMF target.
    # E[μ·q] = I_2(10)/I_1(10) ≈ 0.854. Besides the 5-SE check, the run must be precise enough
    # (SE below 0.001) for that check to detect a bias of a few thousandths, and within the
    # bar of 0.004.
    kernel, mcmc = _run(vmf_factor_model, 160, 150, 400, num_steps=5)
    q = chains(mcmc)["q"]
    assert q.shape == (160, 400, 4)
    assert torch.allclose(q.norm(dim=-1), torch.ones(160, 400), atol=1e-5)
    t = (q @ MU).numpy()
    truth = scipy.special.iv(2, 10.0) / scipy.special.iv(1, 10.0)
    se = _assert_mean(t, truth)
    assert abs(float(t.mean()) - truth) < 0.004 and se < 0.001
    # The component orthogonal to μ has mean zero.
    e = torch.tensor([1.0, 0.0, 0.0, 0.0])
    _assert_mean((q @ e).numpy(), 0.0)


@pytest.mark.slow
def test_gaussian_r3_in_a_plate():
    # Independent normals of very different scales (cm and dm) inside a pyro.plate: mean and
    # variance per dimension (variance via E[(x - m)^2] with its own ESS).
    m = torch.tensor([0.10, -0.2, 1.0])
    s = torch.tensor([0.01, 0.05, 0.5])

    def model():
        with pyro.plate("dims", 3):
            pyro.sample("x", dist.Normal(m, s))

    kernel, mcmc = _run(model, 48, 150, 150, num_steps=5)
    x = chains(mcmc)["x"].numpy()
    assert x.shape == (48, 150, 3)
    for i in range(3):
        _assert_mean(x[..., i], float(m[i]))
        _assert_mean((x[..., i] - float(m[i])) ** 2, float(s[i]) ** 2)
    stats = kernel.sample_stats()
    assert stats["accept_prob"].shape == (48, 150)
    assert int(stats["diverging"].sum()) == 0


@pytest.mark.slow
def test_product_r3_times_s3():
    # x ~ N(m, diag(s^2)) on R^3 and q ~ vMF(μ, 5) on S^3 as direct sample sites.
    m = torch.tensor([0.1, 0.15, 0.2])
    s = torch.tensor([0.01, 0.02, 0.3])

    def model():
        pyro.sample("x", dist.Normal(m, s).to_event(1))
        pyro.sample("q", VonMisesFisher(MU, 5.0))

    kernel, mcmc = _run(model, 48, 150, 150, num_steps=5)
    out = chains(mcmc)
    x, q = out["x"].numpy(), out["q"]
    for i in range(3):
        _assert_mean(x[..., i], float(m[i]))
        _assert_mean((x[..., i] - float(m[i])) ** 2, float(s[i]) ** 2)
    truth = scipy.special.iv(2, 5.0) / scipy.special.iv(1, 5.0)
    _assert_mean((q @ MU).numpy(), truth)
    assert kernel.transforms == {}


@pytest.mark.slow
def test_interval_site_truncated_normal():
    # x uniform on the box [0, 0.3]^3 times a Gaussian factor whose centre lies near or beyond
    # the walls: a product of truncated normals (means and sds from scipy's truncnorm). This
    # exercises the unconstrained transform and its log-Jacobian.
    lo, hi = 0.0, 0.3
    c = torch.tensor([0.02, 0.15, 0.33])
    w = torch.tensor([0.05, 0.1, 0.05])

    def model():
        x = pyro.sample("x", dist.Uniform(torch.zeros(3), torch.full((3,), hi)).to_event(1))
        pyro.factor("ratio", dist.Normal(c, w).log_prob(x).sum(-1))

    kernel, mcmc = _run(model, 48, 150, 150, num_steps=5)
    assert set(kernel.transforms) == {"x"}
    x = chains(mcmc)["x"].numpy()
    assert (x > lo).all() and (x < hi).all()
    for i in range(3):
        a, b = (lo - float(c[i])) / float(w[i]), (hi - float(c[i])) / float(w[i])
        tn = scipy.stats.truncnorm(a, b, loc=float(c[i]), scale=float(w[i]))
        _assert_mean(x[..., i], tn.mean())
        _assert_mean((x[..., i] - tn.mean()) ** 2, tn.var())


def _mixed_model64():
    def model():
        x = pyro.sample("x", dist.Normal(torch.zeros(3, dtype=torch.float64), 1.0).to_event(1))
        b = pyro.sample("b", dist.Uniform(torch.zeros(2, dtype=torch.float64),
                                          torch.ones(2, dtype=torch.float64)).to_event(1))
        q = pyro.sample("q", UniformSphere(4))
        coupling = 3.0 * (q[..., :3] * x).sum(-1) + 2.0 * q[..., 3] ** 2 * b.sum(-1)
        pyro.factor("f", coupling + 4.0 * (q * MU.double()).sum(-1) ** 2)
    return model


def _init64(c, gen):
    q = torch.randn(c, 4, generator=gen, dtype=torch.float64)
    return {"x": torch.randn(c, 3, generator=gen, dtype=torch.float64),
            "b": torch.rand(c, 2, generator=gen, dtype=torch.float64) * 0.8 + 0.1,
            "q": q / q.norm(dim=-1, keepdim=True)}


def _momenta(z, gen):
    p = {k: torch.randn(v.shape, generator=gen, dtype=torch.float64) for k, v in z.items()}
    p["q"] = p["q"] - (p["q"] * z["q"]).sum(-1, keepdim=True) * z["q"]
    return p


def test_geodesic_leapfrog_is_exactly_reversible_float64():
    gen = torch.Generator().manual_seed(3)
    kernel = GeodesicHMC(_mixed_model64(), num_chains=6, init_params=_init64(6, gen), seed=0)
    kernel.setup(0)
    z0 = kernel.initial_params
    assert z0["x"].dtype == torch.float64 and z0["q"].dtype == torch.float64
    p0 = _momenta(z0, gen)
    step = torch.full((6,), 0.07, dtype=torch.float64)
    fwd = geodesic_leapfrog(z0, p0, kernel.potential_and_grad, step, 40, {"q"})
    assert not fwd.diverged.any()
    assert all((fwd.position[k] - z0[k]).abs().max() > 1e-2 for k in z0)
    back = geodesic_leapfrog(fwd.position, {k: -v for k, v in fwd.momentum.items()},
                             kernel.potential_and_grad, step, 40, {"q"})
    for k in z0:
        assert (back.position[k] - z0[k]).abs().max() < 1e-10, k
        assert (back.momentum[k] + p0[k]).abs().max() < 1e-10, k
    # Sphere invariants along the way: unit q and tangent momentum.
    assert (fwd.position["q"].norm(dim=-1) - 1).abs().max() < 1e-12
    assert (fwd.position["q"] * fwd.momentum["q"]).sum(-1).abs().max() < 1e-12


def test_geodesic_leapfrog_energy_error_is_second_order():
    # Over a fixed time T = 1, halving the step must divide the energy error by about 4 (second
    # order integrator); a wrong sphere update (e.g. Euclidean step + renormalisation) or an
    # unprojected gradient breaks this. Accepted ratio range [3, 5.5].
    gen = torch.Generator().manual_seed(5)
    kernel = GeodesicHMC(_mixed_model64(), num_chains=8, init_params=_init64(8, gen), seed=0)
    kernel.setup(0)
    z0 = kernel.initial_params
    p0 = _momenta(z0, gen)
    u0, _ = kernel.potential_and_grad(z0)
    h0 = u0 + 0.5 * sum((v * v).reshape(8, -1).sum(-1) for v in p0.values())
    errors = []
    for n in (20, 40, 80):
        res = geodesic_leapfrog(z0, p0, kernel.potential_and_grad,
                                torch.tensor(1.0 / n, dtype=torch.float64), n, {"q"})
        errors.append(float((res.energy - h0).abs().max()))
    assert 3.0 < errors[0] / errors[1] < 5.5 and 3.0 < errors[1] / errors[2] < 5.5, errors


def test_geodesic_flow_great_circle():
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    v = torch.tensor([[0.0, 2.0, 0.0, 0.0]], dtype=torch.float64)
    qt, vt = geodesic_flow(q, v, torch.tensor(math.pi / 4, dtype=torch.float64))
    assert torch.allclose(qt, torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=torch.float64))
    assert torch.allclose(vt, torch.tensor([[-2.0, 0.0, 0.0, 0.0]], dtype=torch.float64))
    q2, v2 = geodesic_flow(q, torch.zeros_like(v), torch.tensor(1.0))
    assert torch.equal(q2, q) and torch.equal(v2, torch.zeros_like(v))


def test_per_chain_accept_reject_and_divergences():
    # Target ∝ N(x; 0, 1) exp(-x^4 / 4). Half the chains start at x = 0, half at x = 30 where the
    # quartic force (2.7e4) makes the leapfrog blow up: those are divergent and rejected every
    # time, and must not stop the others from moving.
    def model():
        x = pyro.sample("x", dist.Normal(0.0, 1.0))
        pyro.factor("quartic", -(x**4) / 4)

    c = 8
    start = torch.tensor([0.0] * 4 + [30.0] * 4)
    kernel = GeodesicHMC(model, num_chains=c, step_size=0.3, num_steps=10, jitter=0.0,
                         adapt_step_size=False, adapt_mass=False, init_params={"x": start},
                         seed=1)
    mcmc = MCMC(kernel, num_samples=20, warmup_steps=0, disable_progbar=True)
    mcmc.run()
    x = chains(mcmc)["x"]
    stats = kernel.sample_stats()
    assert stats["diverging"][4:].all() and not stats["diverging"][:4].any()
    assert torch.equal(x[4:], start[4:, None].expand(4, 20))
    assert (stats["accept_prob"][4:] == 0).all()
    moved = (x[:4, 1:] != x[:4, :-1]).float().mean()
    assert moved > 0.5
    diag = kernel.diagnostics()
    assert len(diag["divergences"]) == 80 == int(stats["diverging"].sum())
    assert diag["divergences per chain"] == [0] * 4 + [20] * 4
    json.dumps(kernel.logging())


def test_sample_stats_chains_and_seed():
    def run(seed):
        kernel, mcmc = _run(vmf_factor_model, 4, 30, 25, seed=seed, num_steps=3)
        return kernel, mcmc

    state = torch.random.get_rng_state()
    k1, m1 = run(7)
    assert torch.equal(state, torch.random.get_rng_state())  # the global stream is untouched
    _, m2 = run(7)
    _, m3 = run(8)
    s1 = m1.get_samples()["q"]
    assert s1.shape == (25, 4, 4)
    assert torch.equal(s1, m2.get_samples()["q"])
    assert not torch.equal(s1, m3.get_samples()["q"])
    grouped = chains(m1)["q"]
    assert torch.equal(grouped, s1.transpose(0, 1))
    assert torch.equal(chains(m1.get_samples())["q"], grouped)
    stats = k1.sample_stats()
    assert set(stats) >= {"accept_prob", "step_size", "diverging", "energy"}
    assert all(v.shape == (4, 25) for v in stats.values())
    assert ((stats["accept_prob"] >= 0) & (stats["accept_prob"] <= 1)).all()
    d = k1.diagnostics()
    assert {"divergences", "acceptance rate", "step size"} <= set(d)


def test_bad_inputs():
    def discrete():
        pyro.sample("k", dist.Bernoulli(0.5))

    def simplex():
        pyro.sample("w", dist.Dirichlet(torch.ones(3)))

    def impossible():
        x = pyro.sample("x", dist.Normal(0.0, 1.0))
        pyro.factor("f", torch.full_like(x, -math.inf))

    for model, match in ((discrete, "discrete"), (simplex, "cannot move")):
        with pytest.raises(ValueError, match=match):
            GeodesicHMC(model, num_chains=2, seed=0).setup(0)
    with pytest.raises(ValueError, match="not finite.*after 3 draws"):
        GeodesicHMC(impossible, num_chains=2, seed=0, max_init_tries=3).setup(0)
    with pytest.raises(ValueError, match="num_chains"):
        GeodesicHMC(vmf_factor_model, num_chains=0)
    with pytest.raises(ValueError, match="target_accept"):
        GeodesicHMC(vmf_factor_model, target_accept=1.5)
    with pytest.raises(ValueError, match="jitter"):
        GeodesicHMC(vmf_factor_model, jitter=1.0)
    with pytest.raises(TypeError, match="callable"):
        GeodesicHMC("model")
    with pytest.raises(ValueError, match="unit vectors"):
        GeodesicHMC(vmf_factor_model, num_chains=2, init_params={"q": torch.ones(4)}).setup(0)
    with pytest.raises(ValueError, match="shape"):
        GeodesicHMC(vmf_factor_model, num_chains=2, init_params={"q": torch.ones(3, 4)}).setup(0)
    with pytest.raises(ValueError, match="not a latent site"):
        GeodesicHMC(vmf_factor_model, num_chains=2, init_params={"z": torch.ones(4)}).setup(0)
    with pytest.raises(TypeError):
        chains([1, 2])


def test_mass_windows_follow_stan():
    from inference.warmup import mass_windows

    # Stan's default warm-up of 1000: fast buffer 75, slow windows 25, 50, 100, 200, 500
    assert mass_windows(1000) == [(75, 100), (100, 150), (150, 250), (250, 450), (450, 950)]
    assert mass_windows(49) == []  # too short to estimate a variance
    windows = mass_windows(100)  # short: 15 % fast buffer, terminal buffer of at least 20
    assert windows[0][0] == 15 and windows[-1][1] == 80
    assert all(a[1] == b[0] for a, b in zip(windows, windows[1:], strict=False))
