"""ArviZ conversion and convergence diagnostics on chains with known mixing.

R-hat threshold. For 4 iid chains of 1000 draws (8 split halves of 500) the between-half
variance ratio is about χ²₇ / 7, so R-hat ≈ sqrt(1 + (χ²₇/7 - 1) / 500): even the 1e-6 upper tail
of χ²₇ (≈ 40) gives 1.005, well inside the conventional 1.01 used below. Chains stuck at means
0, 3, 6 and 9 with unit spread have a plain R-hat of sqrt(1 + var(half means)) ≈ 3.7 (2.7 after
rank normalisation, as measured), far above 1.5.
"""

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import stats
from xarray import DataTree

from diagnostics.mcmc import mcmc_summary, sampler_summary, to_datatree
from diagnostics.sbc import ORIENTATION_STATISTICS, orientation_statistics
from sbi_grasp.geometry import random_quat

C, D = 4, 1000


def _vmf_chains(mu, kappa, rng, chains=C, draws=D):
    q = stats.vonmises_fisher(mu, kappa).rvs(chains * draws, random_state=rng)
    return q.reshape(chains, draws, 4)


def test_conversion_keeps_chains_draws_and_renames_stats():
    rng = np.random.default_rng(0)
    chains, draws = 3, 50
    posterior = {
        "x": torch.tensor(rng.normal(size=(chains, draws, 3))),
        "q": random_quat(chains * draws, rng).reshape(chains, draws, 4),
        "s": rng.normal(size=(chains, draws)),
    }
    diverging = np.zeros((chains, draws), dtype=int)
    diverging[1, [3, 7]] = 1
    sample_stats = {
        "accept_prob": rng.uniform(size=(chains, draws)),
        "diverging": diverging,
        "step_size": np.full((chains, draws), 0.05),
        "potential_energy": rng.normal(size=(chains, draws)),
    }
    tree = to_datatree(posterior, sample_stats)
    assert isinstance(tree, DataTree)
    post, ss = tree["posterior"], tree["sample_stats"]
    assert post.sizes["chain"] == chains and post.sizes["draw"] == draws
    np.testing.assert_array_equal(post["chain"].values, np.arange(chains))
    np.testing.assert_array_equal(post["draw"].values, np.arange(draws))
    for name, shape in (("x", (chains, draws, 3)), ("q", (chains, draws, 4)),
                        ("s", (chains, draws)), ("q_orientation", (chains, draws, 8))):
        assert post[name].shape == shape
        assert post[name].dims[:2] == ("chain", "draw")
    np.testing.assert_array_equal(post["x"].values, posterior["x"].numpy())
    assert post["q_orientation"].dims[2] == "q_statistic"
    assert tuple(post["q_statistic"].values) == ORIENTATION_STATISTICS
    np.testing.assert_allclose(post["q_orientation"].values,
                               orientation_statistics(posterior["q"]))
    assert post.attrs["orientation_sites"] == ["q"]
    assert set(ss.data_vars) == {"acceptance_rate", "diverging", "step_size", "lp"}
    assert ss["diverging"].dtype == bool and int(ss["diverging"].sum()) == 2
    np.testing.assert_allclose(ss["lp"].values, -sample_stats["potential_energy"])
    assert ss["acceptance_rate"].dims == ("chain", "draw")

    table = mcmc_summary(tree)
    assert isinstance(table, pd.DataFrame)
    assert not any(row.startswith("q[") for row in table.index)  # raw quaternion left out
    assert "q_orientation[approach_angle]" in table.index and "x[0]" in table.index
    assert {"mean", "sd", "ess_bulk", "ess_tail", "r_hat"} <= set(table.columns)
    assert table.attrs["num_divergent"] == 2
    assert table.attrs["mean_acceptance"] == pytest.approx(sample_stats["accept_prob"].mean())
    assert table.attrs["num_chains"] == chains and table.attrs["num_draws"] == draws
    per_chain = sampler_summary(tree)
    np.testing.assert_array_equal(per_chain["num_divergent"].values, [0, 2, 0])
    np.testing.assert_allclose(per_chain["mean_step_size"].values, 0.05)


def test_well_mixed_chains_have_rhat_near_one_and_large_ess():
    # ESS of iid draws is the number of draws (4000); its estimate has a relative error of a few
    # per cent, so requiring more than half is a wide margin that an autocorrelated chain fails.
    rng = np.random.default_rng(1)
    mu = np.array([0.0, 0.0, 0.6, 0.8])
    tree = to_datatree({"x": rng.normal(size=(C, D, 3)), "q": _vmf_chains(mu, 10.0, rng)})
    table = mcmc_summary(tree)
    assert (table["r_hat"] < 1.01).all(), table["r_hat"]
    assert (table["ess_bulk"] > C * D / 2).all() and (table["ess_tail"] > C * D / 2).all()
    assert table.attrs["max_r_hat"] < 1.01
    assert np.allclose(table.loc[["x[0]", "x[1]", "x[2]"], "mean"], 0, atol=0.07)  # 4.4 σ


def test_autocorrelated_chain_has_small_ess():
    # AR(1) with φ = 0.95 has ESS ≈ N (1 - φ) / (1 + φ) ≈ 100 for N = 4000 (estimated ≈ 40 from
    # these short chains); iid draws would give ≈ 4000.
    rng = np.random.default_rng(2)
    z = np.zeros((C, D))
    eps = rng.normal(size=(C, D))
    for t in range(1, D):
        z[:, t] = 0.95 * z[:, t - 1] + eps[:, t]
    table = mcmc_summary(to_datatree({"z": z}, orientation_sites=()))
    assert table.loc["z", "ess_bulk"] < 400


def test_stuck_chains_have_large_rhat():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(C, D)) + np.array([0.0, 3.0, 6.0, 9.0])[:, None]
    table = mcmc_summary(to_datatree({"x": x}, orientation_sites=()))
    assert table.loc["x", "r_hat"] > 1.5
    # Orientation chains stuck around two different rotations.
    a = _vmf_chains(np.array([0.0, 0.0, 0.0, 1.0]), 50.0, rng, chains=2)
    b = _vmf_chains(np.array([1.0, 0.0, 0.0, 0.0]), 50.0, rng, chains=2)
    table = mcmc_summary(to_datatree({"q": np.concatenate([a, b])}))
    assert table.loc["q_orientation[approach_angle]", "r_hat"] > 1.5


def test_a_chain_that_never_moved_is_flagged_without_warnings():
    # Constant draws have zero variance: R-hat is undefined (NaN) for them and the run's
    # max_r_hat must not pass a threshold; a chain stuck at a value inside the others' range
    # still inflates R-hat of the moving variable.
    rng = np.random.default_rng(6)
    x = rng.normal(size=(C, D))
    x[2] = 0.3
    q = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (C, D, 4)).copy()
    table = mcmc_summary(to_datatree({"x": x, "q": q}))
    assert table.loc["x", "r_hat"] > 1.1
    assert table.loc[[i for i in table.index if i.startswith("q_")], "r_hat"].isna().all()
    assert not table.attrs["max_r_hat"] < 1.01


def test_sign_flipped_chains_mix_in_rotation_space():
    # Chains 2 and 3 return -q for the same rotations as chains 0 and 1: the raw components look
    # unmixed, the sign-invariant statistics do not.
    rng = np.random.default_rng(4)
    mu = np.array([0.3, -0.2, 0.1, 0.927])
    q = _vmf_chains(mu / np.linalg.norm(mu), 50.0, rng)
    q[2:] *= -1
    tree = to_datatree({"q": q})
    raw = mcmc_summary(tree, var_names=["q"])
    assert raw["r_hat"].max() > 1.5
    table = mcmc_summary(tree)
    assert list(table.index) == [f"q_orientation[{s}]" for s in ORIENTATION_STATISTICS]
    assert (table["r_hat"] < 1.01).all()
    flipped = to_datatree({"q": -q})
    np.testing.assert_array_equal(flipped["posterior"]["q_orientation"].values,
                                  tree["posterior"]["q_orientation"].values)


def test_bfmi_from_energy():
    # Resampled (iid) energies give BFMI = E[ΔE²] / Var(E) ≈ 2; an AR(1) energy with φ = 0.99
    # gives ≈ 2 (1 - φ) = 0.02, below the 0.3 rule of thumb. The bounds allow > 4 σ.
    rng = np.random.default_rng(5)
    good = rng.normal(size=(C, D))
    bad = np.zeros((C, D))
    for t in range(1, D):
        bad[:, t] = 0.99 * bad[:, t - 1] + rng.normal(size=C)
    x = rng.normal(size=(C, D))
    bfmi_good = sampler_summary(to_datatree({"x": x}, {"energy": good}, orientation_sites=()))
    bfmi_bad = sampler_summary(to_datatree({"x": x}, {"energy": bad}, orientation_sites=()))
    assert np.all((bfmi_good["bfmi"] > 1.6) & (bfmi_good["bfmi"] < 2.4))
    assert np.all(bfmi_bad["bfmi"] < 0.3)


def test_bad_inputs_raise():
    x = np.zeros((2, 10, 3))
    with pytest.raises(ValueError, match="orientation site 'q'"):
        to_datatree({"x": x})
    with pytest.raises(ValueError, match=r"\(chains, draws, 4\)"):
        to_datatree({"q": x})
    with pytest.raises(ValueError, match="expected"):
        to_datatree({"x": x, "y": np.zeros((3, 10))}, orientation_sites=())
    with pytest.raises(ValueError, match=r"\(chains, draws, \*shape\)"):
        to_datatree({"x": np.zeros(5)}, orientation_sites=())
    with pytest.raises(ValueError, match="NaN"):
        to_datatree({"x": np.full((2, 10), np.nan)}, orientation_sites=())
    with pytest.raises(ValueError, match="unknown sample statistic 'acept_prob'"):
        to_datatree({"x": x}, {"acept_prob": np.zeros((2, 10))}, orientation_sites=())
    with pytest.raises(ValueError, match="shape"):
        to_datatree({"x": x}, {"accept_prob": np.zeros((2, 9))}, orientation_sites=())
    with pytest.raises(ValueError, match="booleans"):
        to_datatree({"x": x}, {"diverging": np.full((2, 10), 2)}, orientation_sites=())
    with pytest.raises(ValueError, match="twice"):
        to_datatree({"x": x}, {"accept_prob": np.zeros((2, 10)),
                               "acceptance_rate": np.zeros((2, 10))}, orientation_sites=())
    with pytest.raises(TypeError, match="sequence"):
        to_datatree({"x": x}, orientation_sites="q")
    with pytest.raises(TypeError):
        to_datatree({"x": np.array([["a"]])}, orientation_sites=())
    tree = to_datatree({"x": np.random.default_rng(0).normal(size=(2, 10))},
                       orientation_sites=())
    with pytest.raises(ValueError, match="not in the posterior"):
        mcmc_summary(tree, var_names=["y"])
    with pytest.raises(TypeError, match="DataTree"):
        mcmc_summary({"x": x})
    with pytest.raises(ValueError, match="sample_stats"):
        sampler_summary(tree)
