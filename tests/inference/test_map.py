"""map_estimate: known maxima on R^3 × S^3, monotone refinement, boxes, ranking, bad input."""

import math
import warnings

import pyro
import pyro.distributions as dist
import pytest
import torch

from inference.map import map_estimate
from models.sphere import UniformSphere, VonMisesFisher

torch.set_num_threads(1)

M = torch.tensor([0.10, 0.15, 0.20])
S = torch.tensor([0.01, 0.02, 0.03])
MU = torch.tensor([0.0, 0.6, 0.0, 0.8])
LO, HI = torch.zeros(3), torch.full((3,), 0.3)


def log_density(x, q):
    """The test model's log joint, written out independently of Pyro: ``(n, 3), (n, 4) → (n,)``."""
    box = -3 * math.log(0.3) + 0.0 * x.sum(-1)
    sphere = -math.log(2 * math.pi**2)
    gauss = torch.distributions.Normal(M, S).log_prob(x).sum(-1)
    return box + sphere + gauss + 30.0 * (q @ MU) ** 2


def model():
    # Box prior × uniform S^3 × a factor with maxima at x = M, q = ±MU (sign-symmetric like a
    # rotation-valued ratio).
    x = pyro.sample("x", dist.Uniform(LO, HI).to_event(1))
    q = pyro.sample("q", UniformSphere(4))
    pyro.factor("ratio", torch.distributions.Normal(M, S).log_prob(x).sum(-1)
                + 30.0 * (q @ MU) ** 2)


def test_finds_known_maximum_up_to_sign():
    out = map_estimate(model, seed=0)
    assert set(out) == {"x", "q", "log_prob"}
    assert out["x"].shape == (3,) and out["q"].shape == (4,)
    # Position within 1 mm (a tenth of the narrowest scale), orientation within 1 degree of ±MU.
    assert (out["x"] - M).abs().max() < 1e-3
    angle = torch.acos((out["q"] @ MU).abs().clamp(max=1.0))
    assert angle < math.radians(1.0)
    assert abs(float(out["q"].norm()) - 1) < 1e-5
    best = float(log_density(M[None], MU[None])[0])
    assert float(out["log_prob"]) == pytest.approx(best, abs=1e-2)
    assert float(out["log_prob"]) == pytest.approx(
        float(log_density(out["x"][None], out["q"][None])[0]), abs=1e-4)


def test_vmf_site_mode_is_mu():
    # A vMF sample site has its mode at +μ only; a Gaussian sample site at its mean.
    def vmf_model():
        pyro.sample("x", dist.Normal(M, S).to_event(1))
        pyro.sample("q", VonMisesFisher(MU, 20.0))

    out = map_estimate(vmf_model, num_candidates=500, seed=1)
    assert (out["x"] - M).abs().max() < 1e-3
    assert torch.acos((out["q"] @ MU).clamp(max=1.0)) < math.radians(1.0)


def test_refined_never_worse_than_any_start_and_sorted():
    gen = torch.Generator().manual_seed(0)
    n = 300
    q = torch.randn(n, 4, generator=gen)
    cands = {"x": torch.rand(n, 3, generator=gen) * 0.3, "q": q / q.norm(dim=-1, keepdim=True)}
    start_lp = log_density(cands["x"], cands["q"])
    out = map_estimate(model, candidates=cands, top_k=7, num_steps=15, return_all=True)
    assert float(out["log_prob"]) >= float(start_lp.max()) - 1e-5
    ref = out["refined"]
    assert ref["x"].shape == (7, 3) and ref["q"].shape == (7, 4) and ref["log_prob"].shape == (7,)
    assert (ref["log_prob"].diff() <= 0).all()
    # The k-th refined candidate is at least as good as the k-th best start.
    assert (ref["log_prob"] >= start_lp.sort(descending=True).values[:7] - 1e-5).all()
    assert torch.allclose(ref["log_prob"], log_density(ref["x"], ref["q"]), atol=1e-4)
    assert torch.equal(ref["x"][0], out["x"])
    # Zero steps: plain ranking of the given candidates.
    rank = map_estimate(model, candidates=cands, top_k=3, num_steps=0, return_all=True)
    assert torch.allclose(rank["refined"]["log_prob"], start_lp.sort(descending=True).values[:3])


def test_box_site_stays_inside_and_reaches_the_wall():
    # The factor pulls x towards (0.45, 0.15, -0.1), outside the box [0, 0.3]^3: the constrained
    # maximum is on the walls (0.3, 0.15, 0).
    target = torch.tensor([0.45, 0.15, -0.1])

    def wall_model():
        x = pyro.sample("x", dist.Uniform(LO, HI).to_event(1))
        pyro.factor("pull", -((x - target) ** 2).sum(-1) / (2 * 0.05**2))

    out = map_estimate(wall_model, num_candidates=200, top_k=5, num_steps=100, seed=2)
    x = out["x"]
    assert ((x >= 0) & (x < 0.3)).all()
    assert torch.allclose(x, torch.tensor([0.3, 0.15, 0.0]), atol=1e-3)
    assert math.isfinite(float(out["log_prob"]))


def test_seeded_and_global_rng_untouched():
    state = torch.random.get_rng_state()
    a = map_estimate(model, num_candidates=100, top_k=2, num_steps=3, seed=5)
    assert torch.equal(state, torch.random.get_rng_state())
    b = map_estimate(model, num_candidates=100, top_k=2, num_steps=3, seed=5)
    assert torch.equal(a["x"], b["x"]) and torch.equal(a["q"], b["q"])


def test_steps_run_on_their_own_thread_count_and_restore_the_callers():
    seen = []

    def spying_model():
        model()
        seen.append(torch.get_num_threads())

    torch.set_num_threads(2)
    try:
        a = map_estimate(spying_model, num_candidates=50, top_k=3, num_steps=4, seed=1)
        assert torch.get_num_threads() == 2
        # Discovery, drawing and ranking on the caller's 2 threads; the 5 step evaluations on 1.
        assert seen[-5:] == [1] * 5 and seen[0] == 2
        b = map_estimate(spying_model, num_candidates=50, top_k=3, num_steps=4, seed=1,
                         step_threads=None)
        assert seen[-5:] == [2] * 5
        torch.testing.assert_close(a["x"], b["x"], atol=1e-6, rtol=0)
    finally:
        torch.set_num_threads(1)
    with pytest.raises(ValueError, match="step_threads"):
        map_estimate(model, step_threads=0)


def test_bad_inputs():
    q = torch.nn.functional.normalize(torch.randn(4, 4), dim=-1)
    x = torch.rand(4, 3) * 0.3
    with pytest.raises(ValueError, match="missing"):
        map_estimate(model, candidates={"x": x})
    with pytest.raises(ValueError, match="shape"):
        map_estimate(model, candidates={"x": x[:, :2], "q": q})
    with pytest.raises(ValueError, match="unit"):
        map_estimate(model, candidates={"x": x, "q": 2 * q})
    with pytest.raises(ValueError, match="support"):
        map_estimate(model, candidates={"x": x + 1.0, "q": q})
    with pytest.raises(ValueError, match="disagree"):
        map_estimate(model, candidates={"x": x[:3], "q": q})
    with pytest.raises(ValueError, match="top_k"):
        map_estimate(model, top_k=0)
    with pytest.raises(ValueError, match="num_candidates"):
        map_estimate(model, num_candidates=0)
    with pytest.raises(ValueError, match="lr"):
        map_estimate(model, lr={"y": 0.1})
    with pytest.raises(TypeError, match="callable"):
        map_estimate(None)

    def hopeless():
        x = pyro.sample("x", dist.Normal(0.0, 1.0))
        pyro.factor("f", torch.full_like(x, -math.inf))

    with pytest.raises(ValueError, match="every candidate"):
        map_estimate(hopeless, num_candidates=10)


def test_the_steps_are_geoopts_riemannian_adam():
    # The update written out in map.py against geoopt's RiemannianAdam on the same gradients:
    # a sphere site (projection, retraction, transported first moment) and a Euclidean one.
    import geoopt

    from inference.map import _SiteAdam

    gen = torch.Generator().manual_seed(0)
    q0 = torch.nn.functional.normalize(torch.randn(5, 4, generator=gen), dim=-1)
    x0 = torch.randn(5, 3, generator=gen)
    ref_q = geoopt.ManifoldParameter(q0.clone(), manifold=geoopt.Sphere())
    ref_x = torch.nn.Parameter(x0.clone())
    opt = geoopt.optim.RiemannianAdam([{"params": [ref_q], "lr": 0.05},
                                       {"params": [ref_x], "lr": 0.01}])
    ours_q, ours_x = _SiteAdam(q0.clone(), 0.05, True), _SiteAdam(x0.clone(), 0.01, False)
    target = torch.tensor([0.0, 0.6, 0.0, 0.8])
    for _ in range(12):
        for p, o in ((ref_q, ours_q), (ref_x, ours_x)):
            v = p.detach().clone().requires_grad_(True)
            loss = -((v @ target) ** 2).sum() if v.shape[-1] == 4 else (v**2).sum()
            (g,) = torch.autograd.grad(loss, v)
            p.grad = g.clone()
            o.step(g, 1.0)
        opt.step()
        torch.testing.assert_close(ours_q.point, ref_q.detach(), atol=1e-6, rtol=0)
        torch.testing.assert_close(ours_x.point, ref_x.detach(), atol=1e-6, rtol=0)


def test_patience_stops_the_steps_once_the_best_stops_rising():
    out = map_estimate(model, num_candidates=300, top_k=5, num_steps=400, lr=0.002,
                       patience=5, seed=3, return_all=True)
    assert out["steps"] < 400
    full = map_estimate(model, num_candidates=300, top_k=5, num_steps=400, lr=0.002, seed=3,
                        return_all=True)
    assert full["steps"] == 400
    # Stopped where the best had stalled: within 0.05 nats of the full run.
    assert float(out["log_prob"]) == pytest.approx(float(full["log_prob"]), abs=0.05)
    with pytest.raises(ValueError, match="patience"):
        map_estimate(model, patience=0)
    with pytest.raises(ValueError, match="min_delta"):
        map_estimate(model, patience=3, min_delta=-1.0)


def test_non_finite_gradients_are_counted_and_reported():
    from inference.map import NonFiniteGradientWarning

    def kinked():
        x = pyro.sample("x", dist.Uniform(LO, HI).to_event(1))
        # The branch not taken is sqrt of a negative number: its zero weight times its NaN
        # slope makes the gradient NaN where x_0 < 0.15, while the value stays finite.
        kink = torch.where(x[..., 0] < 0.15, 0.0, torch.sqrt(x[..., 0] - 0.15))
        pyro.factor("f", kink - ((x - M) ** 2).sum(-1))

    gen = torch.Generator().manual_seed(1)
    x = torch.rand(8, 3, generator=gen) * 0.3
    x[:4, 0] = 0.05  # four candidates in the flat, NaN-gradient region
    with pytest.warns(NonFiniteGradientWarning, match=r"\d+ non-finite gradient entries in 3 "
                                                      r"of 3 steps"):
        out = map_estimate(kinked, candidates={"x": x}, top_k=8, num_steps=3)
    assert math.isfinite(float(out["log_prob"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", NonFiniteGradientWarning)
        map_estimate(model, num_candidates=50, top_k=3, num_steps=3, seed=0)


def test_a_log_density_is_used_only_where_it_agrees_with_the_trace():
    calls = []

    def good(values):
        calls.append(len(values["x"]))
        return log_density(values["x"], values["q"])

    a = map_estimate(model, num_candidates=200, top_k=4, num_steps=10, seed=2)
    b = map_estimate(model, num_candidates=200, top_k=4, num_steps=10, seed=2, log_density=good)
    torch.testing.assert_close(a["x"], b["x"], atol=1e-5, rtol=0)
    assert len(calls) == 1 + 10 + 1  # the check, the steps, where the last step landed

    def shifted(values):
        return log_density(values["x"], values["q"]) + 1.0

    with pytest.warns(UserWarning, match="disagrees"):
        c = map_estimate(model, num_candidates=200, top_k=4, num_steps=10, seed=2,
                         log_density=shifted)
    torch.testing.assert_close(a["x"], c["x"], atol=1e-6, rtol=0)
