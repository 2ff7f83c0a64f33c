"""The p_t sampler's health record, its global moves, and what a run keeps fixed on resume.

Statistical tolerance of the mixing test: the fraction of draws in one of two equal modes is
checked to 5 standard errors estimated from the spread between chains (chains are
independent), so a correct sampler fails with probability below 1e-5. The R-hat noise floor's
95 % quantile is checked against 300 fresh runs of exact draws scored by ArviZ: the fraction
below it is binomial, sd 0.013, checked to 4 sd (false alarm below 1e-4).
"""

import json
import math
import shutil

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch

from inference.health import HEALTH_KEYS, iid_r_hat, importance_ess, merge_health, split_r_hat
from inference.isir import sample_with_global_moves
from inference.snre import run_snre
from models.sphere import UniformSphere

torch.set_num_threads(1)


def test_metrics_hold_the_sampler_health_of_every_hmc_proposal(smoke_run):
    metrics = json.loads((smoke_run / "metrics.json").read_text())
    records = [metrics["round-1"]["sampler"], metrics["heldout"]["p1"]["sampler"],
               metrics["heldout"]["p2"]["sampler"]]
    assert "sampler" not in metrics["round-0"]  # p_0 is sampled exactly
    for rec in records:
        assert set(HEALTH_KEYS) <= set(rec)
        assert rec["chains"] == 16 and rec["warmup"] == 10  # the smoke preset's sampler
        assert 0 <= rec["accept_mean"] <= 1 and rec["divergences"] >= 0
        # chains start from distinct points (resampling without replacement)
        assert rec["distinct_starts"] == rec["chains"]
        assert 1 <= rec["sir_ess"] <= 32 * 16
    assert metrics["round-1"]["sampler"]["runs"] == 6  # one record per scene of the round


def test_importance_ess_and_merge():
    assert importance_ess(torch.zeros(50)) == pytest.approx(50)
    assert importance_ess(torch.tensor([0.0, -math.inf, -math.inf])) == pytest.approx(1)
    merged = merge_health([{"r_hat_max": 1.2, "ess_bulk_min": 30, "divergences": 1,
                            "accept_mean": 0.8},
                           {"r_hat_max": math.nan, "ess_bulk_min": 10, "divergences": 2,
                            "accept_mean": 0.6}])
    assert merged["r_hat_max"] == 1.2 and merged["ess_bulk_min"] == 10
    assert merged["divergences"] == 3 and merged["accept_mean"] == pytest.approx(0.7)


class _TwoModes:
    """A grasp-shaped target with an exact prior: x ~ N(0, I₃), q ~ U(S³), and the "ratio"
    R(x) = N(x; a, σ²) + N(x; −a, σ²): two equal modes 4.6 prior sd apart."""

    ratios = [None]

    def __init__(self) -> None:
        self.a = torch.tensor([2.3, 0.0, 0.0])
        self.sigma = 0.3
        self.module = self
        self.last_init = None

    @staticmethod
    def to_grasp(x, q):
        return torch.cat([x, q], -1)

    def log_ratio(self, h):
        x = h[..., :3]
        d1 = ((x - self.a) ** 2).sum(-1)
        d2 = ((x + self.a) ** 2).sum(-1)
        return torch.logaddexp(-d1, -d2) / (2 * self.sigma ** 2)

    def conditioned_model(self):
        def model():
            x = pyro.sample("x", dist.Normal(torch.zeros(3), 1.0).to_event(1))
            q = pyro.sample("q", UniformSphere(4))
            pyro.factor("ratio", self.log_ratio(torch.cat([x, q], -1)))
        return model

    def sample_prior(self, n, seed=None):
        g = torch.Generator().manual_seed(seed)
        q = torch.randn(n, 4, generator=g)
        return {"x": torch.randn(n, 3, generator=g), "q": q / q.norm(dim=-1, keepdim=True)}

    def initial_points(self, num_chains, pool, seed):
        # every chain starts in the +a mode: only global moves can reach the other one
        s = self.sample_prior(num_chains, seed)
        s["x"] = self.a + 0.1 * s["x"]
        self.last_init = {"sir_ess": 1.0, "distinct_starts": num_chains}
        return s


def _fraction_in_minus_mode(candidates):
    g, info = sample_with_global_moves(_TwoModes(), 40, num_chains=16, warmup_steps=10,
                                       num_steps=4, candidates=candidates, seed=3,
                                       proposal="prior")
    per_chain = (g["x"][..., 0] < 0).double().mean(1).numpy()
    return per_chain, info


def test_global_moves_cross_between_modes_hmc_alone_does_not():
    per_chain, info = _fraction_in_minus_mode(candidates=1)
    assert per_chain.max() == 0  # local moves never leave the starting mode
    per_chain, info = _fraction_in_minus_mode(candidates=256)
    se = per_chain.std(ddof=1) / math.sqrt(len(per_chain))
    assert abs(per_chain.mean() - 0.5) < 5 * max(se, 0.02), (per_chain.mean(), se)
    assert (per_chain > 0).sum() >= 12  # most chains visited the far mode
    assert 0 < info["moved"] <= 1


def test_run_snre_leaves_the_global_rng_alone(smoke_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    (run / "occupancy" / "net.pt").unlink()  # retrains the occupancy network only
    torch.manual_seed(123)
    before = torch.random.get_rng_state().clone()
    run_snre(rounds=2, preset="smoke", run_dir=run, progress=False)
    assert torch.equal(torch.random.get_rng_state(), before)


def test_resume_refuses_a_changed_network_configuration(smoke_run, tmp_path):
    from sbi_grasp.nets.checkpoint import load_checkpoint, save_checkpoint
    from sbi_grasp.nets.ratio import RatioEnsemble, RatioEstimator

    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    ens, cfg, _ = load_checkpoint(run / "round-0" / "ratio.pt", kind="RatioEnsemble")
    wider = type(cfg.member)(**{**cfg.member.__dict__, "hidden": (64, 64)})
    other = RatioEnsemble([RatioEstimator(wider) for _ in range(cfg.n_members)])
    save_checkpoint(run / "round-0" / "ratio.pt", other, other.config)
    with pytest.raises(ValueError, match=r"another network configuration.*hidden"):
        run_snre(rounds=2, preset="smoke", run_dir=run, progress=False)


def test_export_records_the_networks_and_no_machine_paths(smoke_run, tmp_path):
    from inference.models_store import export_run, load_trained

    dest = export_run(smoke_run, tmp_path / "model")
    info = json.loads((dest / "model.json").read_text())
    assert info["networks"]["occupancy"]["c_dim"] > 0
    assert len(info["networks"]["ratios"]) == 2
    assert info["networks"]["ratios"][0]["member"]["dof"] == 6
    trained = load_trained(dest)
    assert [e.config.n_members for e in trained.ratios] == [
        r["n_members"] for r in info["networks"]["ratios"]]
    assert np.isfinite(info["table_ii"]["p1"])


def test_input_paths_are_recorded_as_names_that_travel(tmp_path):
    from pathlib import Path

    import inference
    from inference.models_store import _portable_input

    repo = Path(inference.__file__).resolve().parents[1]
    run = tmp_path / "run"
    assert _portable_input("/somewhere/assets/vgn/pile", run) == "vgn/pile"
    assert _portable_input(str(run / "occupancy" / "net.pt"), run) == "<run>/occupancy/net.pt"
    shipped = repo / "sbi_grasp" / "assets" / "models" / "packed_6dof" / "occupancy.pt"
    assert _portable_input(str(shipped), run) == "sbi_grasp/assets/models/packed_6dof/occupancy.pt"
    assert _portable_input(str(tmp_path / "other.pt"), run) == str(tmp_path / "other.pt")
    assert _portable_input(None, run) is None


def test_split_r_hat_is_arviz_rhat():
    from arviz_stats.base import array_stats

    rng = np.random.default_rng(0)
    a = rng.standard_normal((20, 10, 15))
    a[:4, :2] += 1.0  # chains that disagree
    a[5] = np.round(a[5])  # ties
    ref = np.asarray(array_stats.rhat(a, chain_axis=1, draw_axis=2))
    np.testing.assert_allclose(split_r_hat(a), ref, rtol=1e-12)


def test_iid_floor_matches_exact_draws_scored_by_arviz():
    from arviz_stats.base import array_stats

    q95 = iid_r_hat(10, 15, 12, q=0.95)
    assert 1.0 < iid_r_hat(10, 15, 12) < q95 < 1.2
    rng = np.random.default_rng(7)  # not the floor's own seed
    runs = 300
    draws = rng.standard_normal((runs, 12, 10, 15))
    stat = np.asarray(array_stats.rhat(draws, chain_axis=2, draw_axis=3)).max(-1)
    below = float((stat <= q95).mean())
    assert abs(below - 0.95) < 4 * math.sqrt(0.95 * 0.05 / runs), below
    # the largest over many scenes grows: the floor of a max over 240 runs of 10 x 20 draws
    assert iid_r_hat(10, 20, 12, runs=240) > iid_r_hat(10, 20, 12, q=0.95)
    assert math.isnan(iid_r_hat(1, 15)) and math.isnan(iid_r_hat(10, 3))


def test_merge_health_reports_median_and_noise_floors():
    recs = [{"chains": 10, "draws_per_chain": 15, "r_hat_max": r, "r_hat_components": 12}
            for r in (1.02, 1.05, 1.30, 1.04)]
    m = merge_health(recs)
    assert m["r_hat_max"] == 1.30 and m["r_hat_median"] == pytest.approx(1.045)
    assert m["r_hat_iid"] == pytest.approx(iid_r_hat(10, 15, 12, runs=4))
    assert m["r_hat_iid_median"] < m["r_hat_iid"] < m["r_hat_iid_q95"]
    assert m["r_hat_iid"] > iid_r_hat(10, 15, 12)  # the max over 4 runs exceeds one run's
    # a record without R-hat (too few draws) does not count towards the floor
    m2 = merge_health(recs + [{"chains": 10, "draws_per_chain": 3, "r_hat_max": math.nan}])
    assert m2["r_hat_iid"] == m["r_hat_iid"] and m2["runs"] == 5
