"""Distributions on spheres: exact normalisers, sampler laws, shapes, bad input."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.special
import scipy.stats
import torch

from models.sphere import UniformSphere, VonMisesFisher, log_bessel_iv


@pytest.fixture(autouse=True)
def _seeded():
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        yield


@pytest.mark.parametrize("dim, area", [(2, 2 * math.pi), (3, 4 * math.pi), (4, 2 * math.pi**2)])
def test_uniform_log_prob_is_minus_log_area(dim, area):
    q = UniformSphere(dim).sample((5,))
    assert torch.allclose(UniformSphere(dim).log_prob(q), torch.full((5,), -math.log(area)))


def test_uniform_shapes_and_expand():
    d = UniformSphere(4)
    assert d.sample().shape == (4,)
    assert d.sample((7, 2)).shape == (7, 2, 4)
    e = d.expand((3,))
    s = e.rsample((5,))
    assert s.shape == (5, 3, 4) and e.batch_shape == (3,)
    assert torch.allclose(s.norm(dim=-1), torch.ones(5, 3), atol=1e-6)
    assert e.log_prob(s).shape == (5, 3)
    assert UniformSphere(2, batch_shape=(6,)).sample().shape == (6, 2)


def test_uniform_s3_is_uniform():
    # Under the uniform law on S^3, (e·q)^2 ~ Beta(1/2, 3/2) for any unit e (here two axes and a
    # diagonal); a KS test with 20 000 draws rejects at level 1e-3 only with probability 1e-3.
    q = UniformSphere(4).sample((20000,)).double().numpy()
    for e in (np.eye(4)[0], np.eye(4)[3], np.full(4, 0.5)):
        p = scipy.stats.kstest((q @ e) ** 2, scipy.stats.beta(0.5, 1.5).cdf).pvalue
        assert p > 1e-3


def test_uniform_circle_chi2():
    # 16 equal angular bins on S^1; chi-square test at level 1e-3 with 32 000 draws.
    u = UniformSphere(2).sample((32000,)).numpy()
    angle = np.arctan2(u[:, 1], u[:, 0])
    counts, _ = np.histogram(angle, bins=16, range=(-np.pi, np.pi))
    assert scipy.stats.chisquare(counts).pvalue > 1e-3


def _integral_exp_kappa_t(d, kappa):
    """∫_{S^{d-1}} exp(κ μ·q) dq by quadrature over t = μ·q (independent of the code)."""
    area_sub = 2 * math.pi ** ((d - 1) / 2) / math.gamma((d - 1) / 2)  # |S^{d-2}|
    f = lambda t: math.exp(kappa * t - kappa) * (1 - t * t) ** ((d - 3) / 2)  # noqa: E731
    val, _ = scipy.integrate.quad(f, -1, 1, limit=200)
    return math.log(area_sub * val) + kappa


@pytest.mark.parametrize("d", [2, 3, 4, 5])
@pytest.mark.parametrize("kappa", [0.3, 2.0, 10.0, 80.0])
def test_vmf_log_normaliser_matches_quadrature(d, kappa):
    mu = torch.zeros(d, dtype=torch.float64)
    mu[0] = 1.0
    v = VonMisesFisher(mu, torch.tensor(kappa, dtype=torch.float64))
    assert float(v.log_normalizer()) == pytest.approx(-_integral_exp_kappa_t(d, kappa),
                                                      rel=1e-7, abs=1e-7)


def test_vmf_log_prob_closed_forms():
    # d = 3: C = κ / (4π sinh κ); d = 2: von Mises 1 / (2π I0(κ)).
    kappa = torch.tensor(3.0, dtype=torch.float64)
    mu3 = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    q3 = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)
    expect = math.log(3.0 / (4 * math.pi * math.sinh(3.0))) + 3.0 * 0.8
    assert float(VonMisesFisher(mu3, kappa).log_prob(q3)) == pytest.approx(expect, rel=1e-10)
    mu2 = torch.tensor([1.0, 0.0], dtype=torch.float64)
    q2 = torch.tensor([math.cos(1.0), math.sin(1.0)], dtype=torch.float64)
    expect = 3.0 * math.cos(1.0) - math.log(2 * math.pi * scipy.special.i0(3.0))
    assert float(VonMisesFisher(mu2, kappa).log_prob(q2)) == pytest.approx(expect, rel=1e-10)


def test_log_bessel_gradient():
    kappa = torch.tensor([0.5, 3.0, 40.0], dtype=torch.float64, requires_grad=True)
    for nu in (0.0, 0.5, 1.0, 2.0):
        assert torch.autograd.gradcheck(lambda k, nu=nu: log_bessel_iv(nu, k), (kappa,))
    assert torch.allclose(log_bessel_iv(1.0, kappa.detach()),
                          torch.log(torch.special.i1(kappa.detach())))


@pytest.mark.parametrize("d, kappa", [(4, 10.0), (4, 1.5), (2, 4.0), (3, 25.0)])
def test_vmf_sampler_marginal_ks(d, kappa):
    # w = μ·q has density ∝ exp(κ w) (1 - w²)^{(d-3)/2} on [-1, 1]; KS test (level 1e-3) of 20 000
    # draws against the numerically integrated CDF; also the tangent part must have unit norm.
    mu = torch.randn(d, dtype=torch.float64)
    mu = mu / mu.norm()
    q = VonMisesFisher(mu, kappa).sample((20000,))
    assert torch.allclose(q.norm(dim=-1), torch.ones(20000, dtype=torch.float64), atol=1e-12)
    w = (q @ mu).numpy()
    grid = np.linspace(-1, 1, 20001)
    dens = np.exp(kappa * (grid - 1)) * np.clip(1 - grid**2, 1e-300, None) ** ((d - 3) / 2)
    if d == 2:  # integrable endpoint singularity: integrate in θ instead.
        theta = np.linspace(np.pi, 0, 20001)
        grid, dens = np.cos(theta), np.exp(kappa * (np.cos(theta) - 1))
        cdf = scipy.integrate.cumulative_trapezoid(dens, theta, initial=0)
    else:
        cdf = scipy.integrate.cumulative_trapezoid(dens, grid, initial=0)
    cdf = cdf / cdf[-1]
    assert scipy.stats.kstest(w, lambda t: np.interp(t, grid, cdf)).pvalue > 1e-3


def test_vmf_mean_resultant_length_s3():
    # E[μ·q] = I_2(κ)/I_1(κ) on S^3: the analytic value from scipy, and the sample mean of 50 000
    # exact draws within 5 standard errors.
    kappa = 10.0
    truth = scipy.special.iv(2, kappa) / scipy.special.iv(1, kappa)
    mu = torch.tensor([0.0, 0.6, 0.0, 0.8], dtype=torch.float64)
    v = VonMisesFisher(mu, kappa)
    assert float(v.mean_resultant_length()) == pytest.approx(truth, rel=1e-10)
    assert torch.allclose(v.mean, truth * mu)
    w = v.sample((50000,)) @ mu
    se = float(w.std()) / math.sqrt(w.numel())
    assert abs(float(w.mean()) - truth) < 5 * se


def test_vmf_batch_and_expand():
    mu = torch.nn.functional.normalize(torch.randn(3, 4), dim=-1)
    v = VonMisesFisher(mu, torch.tensor([1.0, 5.0, 50.0]))
    assert v.batch_shape == (3,) and v.event_shape == (4,)
    s = v.sample((10,))
    assert s.shape == (10, 3, 4)
    assert v.log_prob(s).shape == (10, 3)
    e = VonMisesFisher(mu[0], 2.0).expand((6,))
    assert e.sample().shape == (6, 4) and e.log_prob(e.sample((2,))).shape == (2, 6)
    # Higher concentration, draws closer to μ.
    assert ((s @ mu.T).diagonal(dim1=-2, dim2=-1).mean(0).diff() > 0).all()


def test_bad_inputs():
    with pytest.raises(ValueError, match="dimension"):
        UniformSphere(1)
    with pytest.raises(TypeError, match="int"):
        UniformSphere(2.5)
    with pytest.raises(TypeError, match="tensor"):
        VonMisesFisher([0.0, 1.0], 1.0)
    with pytest.raises(ValueError):
        VonMisesFisher(torch.tensor([0.0, 2.0]), 1.0, validate_args=True)
    with pytest.raises(ValueError):
        VonMisesFisher(torch.tensor([0.0, 1.0]), -1.0, validate_args=True)
    with pytest.raises(ValueError):
        UniformSphere(4, validate_args=True).log_prob(torch.ones(4))
    with pytest.raises(ValueError, match="order"):
        log_bessel_iv(-1.0, torch.tensor(1.0))


def test_top_down_approach_prior():
    """Exact sampler and density of the approach prior agree; q → −q invariant; normalised."""
    import math

    from models.priors import TopDownApproach
    from sbi_grasp.geometry import quat_to_matrix

    kappa = 12.0
    d = TopDownApproach(kappa)
    q = d.sample((20000,))
    assert q.shape == (20000, 4)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(20000))
    a = quat_to_matrix(q)[:, :, 2]
    # a·(−e_z) of vMF on S² has mean coth κ − 1/κ; its sd < 0.1 → 5 SE of 20000 ≈ 0.004
    mean = 1 / math.tanh(kappa) - 1 / kappa
    assert abs(float(-a[:, 2].mean()) - mean) < 0.004
    # the spin about the approach axis is uniform: the finger direction's x-y angle
    y = quat_to_matrix(q)[:, :, 1]
    ang = torch.atan2(y[:, 1], y[:, 0])
    counts = torch.histc(ang, bins=8, min=-math.pi, max=math.pi)
    assert float(((counts - 2500) ** 2 / 2500).sum()) < 30  # χ²(7): p ≈ 1e-4
    torch.testing.assert_close(d.log_prob(q), d.log_prob(-q))
    # the density matches the sampler: the log-density gap between top-down (a = −e_z) and
    # bottom-up (a = +e_z) is 2κ, and the sampled approach axes point down
    top_down, bottom_up = torch.tensor([1.0, 0, 0, 0]), torch.tensor([0, 0, 0, 1.0])
    assert float(d.log_prob(top_down) - d.log_prob(bottom_up)) == pytest.approx(2 * kappa)
    lp = d.log_prob(q)
    # E_p[log p] from the sampler equals the exact entropy term κ·E[a·μ] + log-normaliser
    log_c = math.log(kappa) - (kappa + math.log1p(-math.exp(-2 * kappa)) - math.log(2)) \
        - math.log(2 * math.pi**2)
    assert abs(float(lp.mean()) - (log_c + kappa * mean)) < 0.05
    # normalised on S³: Monte Carlo under the uniform distribution (area 2π²)
    u = torch.randn(400000, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    integral = float(d.log_prob(u).exp().mean() * 2 * math.pi**2)
    assert abs(integral - 1) < 0.05
