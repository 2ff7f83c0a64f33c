"""NRE losses, marginal pairing, training on a problem with a known ratio, ensembles."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from inference.nre import (
    BNRELoss,
    NRELoss,
    encode_scenes,
    marginal_pairing,
    train_ensemble,
    train_ratio,
)
from sbi_grasp.geometry import matrix_to_quat, quat_to_matrix, random_quat
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig
from sbi_grasp.nets.ratio import RatioConfig, RatioEnsemble, RatioEstimator

torch.set_num_threads(1)
OCC = ConvONetConfig.tiny()
CFG = RatioConfig.for_occupancy(OCC, conv_channels=(4, 4, 4), crop_resolution=6, hidden=(64, 64))
L = 0.3


def true_logit(h: torch.Tensor) -> torch.Tensor:
    """f(h) = 2.5 t + 2 a with t = 2 x_0 / l - 1 and a = -R(q)[2, 2] (how top-down the approach
    is). Under x uniform on the cube and q uniform on S³, t and a are independent and uniform on
    [-1, 1], so f is symmetric about 0 and p(S = 1) = E[σ(f)] = 1/2 exactly."""
    return 2.5 * (2 * h[..., 0] / L - 1) - 2.0 * quat_to_matrix(h[..., 3:])[..., 2, 2]


def synthetic(n_scenes: int, n_grasps: int, seed: int):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, L, (n_scenes, n_grasps, 3))
    q = random_quat(n_scenes * n_grasps, rng).reshape(n_scenes, n_grasps, 4)
    h = torch.tensor(np.concatenate([x, q], -1), dtype=torch.float32)
    success = torch.tensor(rng.random((n_scenes, n_grasps)) < torch.sigmoid(true_logit(h)).numpy())
    points = torch.tensor(rng.uniform(0, L, (n_scenes, 512, 3)), dtype=torch.float32)
    return points, h, success


def grid_grasps(seed: int) -> torch.Tensor:
    """A 7 x 7 grid over (t, a) in [-0.9, 0.9]^2; the other coordinates random."""
    rng = np.random.default_rng(seed)
    t, a = (v.ravel() for v in np.meshgrid(np.linspace(-0.9, 0.9, 7), np.linspace(-0.9, 0.9, 7)))
    n = len(t)
    phi = rng.uniform(0, 2 * np.pi, n)
    z = np.stack([np.sqrt(1 - a**2) * np.cos(phi), np.sqrt(1 - a**2) * np.sin(phi), -a], 1)
    v = rng.normal(size=(n, 3))
    xh = v - (v * z).sum(1, keepdims=True) * z
    xh /= np.linalg.norm(xh, axis=1, keepdims=True)
    q = matrix_to_quat(np.stack([xh, np.cross(z, xh), z], -1))
    x = np.stack([(t + 1) * L / 2, rng.uniform(0, L, n), rng.uniform(0, L, n)], 1)
    return torch.tensor(np.concatenate([x, q], 1), dtype=torch.float32)


def test_losses_match_binary_cross_entropy():
    gen = torch.Generator().manual_seed(0)
    lj, lm = torch.randn(100, generator=gen), torch.randn(100, generator=gen)
    bce = 0.5 * (F.binary_cross_entropy_with_logits(lj, torch.ones(100))
                 + F.binary_cross_entropy_with_logits(lm, torch.zeros(100)))
    torch.testing.assert_close(NRELoss()(lj, lm), bce)
    balance = torch.sigmoid(lj).mean() + torch.sigmoid(lm).mean() - 1
    torch.testing.assert_close(BNRELoss(100)(lj, lm), bce + 100 * balance**2)
    # A balanced classifier (σ(ℓ_m) = 1 - σ(ℓ_j)) pays no penalty.
    torch.testing.assert_close(BNRELoss(100)(lj, -lj), NRELoss()(lj, -lj))
    torch.testing.assert_close(NRELoss()(torch.zeros(3), torch.zeros(3)),
                               torch.tensor(math.log(2)))
    with pytest.raises(ValueError, match="lam"):
        BNRELoss(-1)


def test_marginal_pairing_pairs_other_grasps_of_the_same_scene():
    order, partner = marginal_pairing(50, 7, np.random.default_rng(0))
    assert (order != partner).all()
    for o, p in zip(order, partner, strict=True):
        assert sorted(o) == sorted(p) == list(range(7))
    # Different rows use different permutations.
    assert len({tuple(o) for o in order}) > 40


@pytest.mark.slow
def test_learns_the_known_ratio():
    points, h, success = synthetic(10, 800, seed=0)
    occ = ConvOccupancyNet(OCC, seed=0)
    est = RatioEstimator(CFG, seed=0)
    hist = train_ratio(est, occ, points, h, success, epochs=20, batch_size=512, lr=3e-3,
                       val_fraction=0.1, patience=10, seed=0, progress=False)
    assert len(hist["val_scenes"]) == 1 and hist["epochs_run"] >= 10
    assert not set(hist["val_scenes"]) & set(hist["train_scenes"])
    assert hist["val_loss"][hist["best_epoch"]] < hist["val_loss"][0] < math.log(2) + 0.05
    hg = grid_grasps(1)
    with torch.no_grad():
        planes = encode_scenes(occ, points[:1])
        for s in (1, 0):
            f = true_logit(hg)
            truth = F.logsigmoid(f if s else -f) - math.log(0.5)  # log p(S|h) - log p(S)
            err = (est(planes, hg, s) - truth).abs()
            constant = (truth - truth.mean()).abs().mean()
            # The truth spans about 4 nats over the grid; the best constant is off by 0.84
            # nats on average. With 7200 training grasps the learned log-ratio is off by
            # 0.10-0.14 on average over seeds 0-3 (up to ~0.6 at the grid corners, where data
            # are sparse); 0.25 leaves room for seed-to-seed variation while failing any
            # classifier that ignores h or S.
            assert err.mean() < 0.25 and err.mean() < 0.35 * constant, (s, err.mean(), constant)


def test_ensemble_members_differ_and_share_the_split():
    points, h, success = synthetic(4, 64, seed=1)
    occ = ConvOccupancyNet(OCC, seed=0)
    ens = train_ensemble(CFG, occ, points, h, success, n_members=2, seed=3, epochs=2,
                         batch_size=64, val_fraction=0.25, progress=False)
    assert isinstance(ens, RatioEnsemble) and len(ens.members) == 2
    h0, h1 = ens.training_histories
    assert h0["val_scenes"] == h1["val_scenes"]
    assert h0["train_loss"] != h1["train_loss"]
    assert not torch.equal(ens.members[0].head_mlp[0].weight, ens.members[1].head_mlp[0].weight)
    with torch.no_grad():
        assert ens(encode_scenes(occ, points[:1]), h[0]).shape == (64,)
    with pytest.raises(TypeError, match="planes"):
        train_ensemble(CFG, occ, points, h, success, n_members=1, planes=None, progress=False)


def test_bnre_and_finetuned_encoder_run():
    points, h, success = synthetic(4, 32, seed=2)
    occ = ConvOccupancyNet(OCC, seed=0)
    before = [p.detach().clone() for p in occ.parameters()]
    est = RatioEstimator(CFG, seed=0)
    hist = train_ratio(est, occ, points, h, success, epochs=2, batch_size=64, loss="bnre",
                       encoder="finetune", val_fraction=0.25, seed=0, progress=False)
    assert len(hist["train_loss"]) == 2 and all(np.isfinite(hist["train_loss"]))
    assert any(not torch.equal(a, b) for a, b in zip(before, occ.parameters(), strict=True))
    with pytest.raises(ValueError, match="loss"):
        train_ratio(est, occ, points, h, success, epochs=1, loss="mse", progress=False)


def test_bad_training_data_raise():
    points, h, success = synthetic(4, 8, seed=3)
    occ = ConvOccupancyNet(OCC, seed=0)
    est = RatioEstimator(CFG, seed=0)
    with pytest.raises(ValueError, match="success"):
        train_ratio(est, occ, points, h, success[:, :4], epochs=1, progress=False)
    with pytest.raises(ValueError, match=r"\(\*, 7\)"):
        train_ratio(est, occ, points, h[..., :5], success, epochs=1, progress=False)
    with pytest.raises(ValueError, match="at least 2 grasps"):
        train_ratio(est, occ, points, h[:, :1], success[:, :1], epochs=1, progress=False)
    with pytest.raises(ValueError, match="grasps must have shape"):
        train_ratio(est, occ, points, h[:2], success[:2], epochs=1, progress=False)
    with pytest.raises(ValueError, match="not unit"):
        train_ratio(est, occ, points, torch.cat([h[..., :3], 2 * h[..., 3:]], -1), success,
                    epochs=1, progress=False)
    bad = points.clone()
    bad[1, 2] = float("inf")
    with pytest.raises(ValueError, match="NaN or infinite"):
        train_ratio(est, occ, bad, h, success, epochs=1, progress=False)
    with pytest.raises(ValueError, match="outcomes"):
        train_ratio(est, occ, points, h, success.float() * 0.5, epochs=1, progress=False)
    with pytest.raises(ValueError, match="disagree"):
        train_ratio(RatioEstimator(RatioConfig()), occ, points, h, success, epochs=1,
                    progress=False)
