"""Ratio estimator and ensemble: shapes, gradients, sign invariance, crops, validation."""

import math

import numpy as np
import pytest
import torch

from sbi_grasp.geometry import quat_to_matrix, random_grasps
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig, sample_plane_features
from sbi_grasp.nets.ratio import (
    BoundRatios,
    RatioConfig,
    RatioEnsemble,
    RatioEnsembleConfig,
    RatioEstimator,
)

torch.set_num_threads(1)
OCC = ConvONetConfig.tiny()
CFG6 = RatioConfig.for_occupancy(OCC, conv_channels=(4, 4, 4), hidden=(32, 32))
CFG4 = RatioConfig.for_occupancy(OCC, dof=4, conv_channels=(4, 4, 4), hidden=(32, 32))


@pytest.fixture(scope="module")
def planes():
    gen = torch.Generator().manual_seed(0)
    occ = ConvOccupancyNet(OCC, seed=0)
    with torch.no_grad():
        return occ.encode(0.05 + 0.2 * torch.rand(3, 256, 3, generator=gen))


def grasps(n: int, seed: int, dof: int = 6) -> torch.Tensor:
    h = random_grasps(n, np.random.default_rng(seed), dof, low=0.02, high=0.28)
    return torch.tensor(h, dtype=torch.float32)


@pytest.mark.parametrize("cfg", [CFG6, CFG4], ids=["6dof", "4dof"])
def test_shapes_single_batched_broadcast(planes, cfg):
    est = RatioEstimator(cfg, seed=0).eval()
    G = cfg.grasp_dim
    h = grasps(3 * 10, 1, cfg.dof).reshape(3, 10, G)
    one = planes.select(0)
    with torch.no_grad():
        assert est(one, h[0, 0]).shape == ()
        assert est(one, h[0]).shape == (10,)
        batched = est(planes, h)
        assert batched.shape == (3, 10)
        for b in range(3):
            torch.testing.assert_close(est(planes.select(b), h[b]), batched[b], atol=1e-5,
                                       rtol=0)
        # One scene, many grasps in any leading shape.
        out = est(one, h)
        assert out.shape == (3, 10)
        torch.testing.assert_close(out.reshape(-1), est(one, h.reshape(-1, G)), atol=1e-5,
                                   rtol=0)
        torch.testing.assert_close(est(one, h[0, 0]), est(one, h[0])[0], atol=1e-5, rtol=0)
        # S broadcasts; S = 0 and S = 1 differ.
        s = torch.tensor([0, 1] * 5)
        mixed = est(one, h[0], s)
        torch.testing.assert_close(mixed[1::2], est(one, h[0], 1)[1::2])
        torch.testing.assert_close(mixed[::2], est(one, h[0], torch.tensor(False))[::2])


def test_precomputed_occupancy_features_match(planes):
    est = RatioEstimator(CFG6, seed=0).eval()
    h = grasps(12, 2).reshape(3, 4, 7)
    psi = sample_plane_features(planes, h[..., :3], workspace_size=CFG6.workspace_size,
                                padding=CFG6.padding)
    with torch.no_grad():
        torch.testing.assert_close(est(planes, h, 1, psi), est(planes, h, 1), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="occupancy_features"):
        est(planes, h, 1, psi[..., :3])


@pytest.mark.parametrize("cfg", [CFG6, CFG4], ids=["6dof", "4dof"])
def test_gradients_are_finite(planes, cfg):
    est = RatioEstimator(cfg, seed=0)
    h = grasps(64, 3, cfg.dof).requires_grad_()
    (g,) = torch.autograd.grad(est(planes.select(1), h).sum(), h)
    assert torch.isfinite(g).all()
    assert g[:, :3].abs().sum() > 0 and g[:, 3:].abs().sum() > 0


def test_exactly_invariant_to_quaternion_sign(planes):
    est = RatioEstimator(CFG6, seed=0).eval()
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(CFG6, 3), seed=0).eval()
    h = grasps(200, 4)
    flipped = torch.cat([h[:, :3], -h[:, 3:]], 1)
    one = planes.select(0)
    with torch.no_grad():
        assert torch.equal(est(one, h), est(one, flipped))
        assert torch.equal(ens(one, h), ens(one, flipped))


def test_xy_window_follows_the_closing_axis_and_has_the_crop_size(planes):
    est = RatioEstimator(CFG6, seed=0)
    h = grasps(50, 5)
    inputs = est.prepare(planes.select(0), h)
    r = CFG6.crop_resolution
    grid = inputs.grids[0].reshape(50, r, r, 2)  # xy window in grid units [-1, 1]
    to_metres = CFG6.workspace_size * (1 + CFG6.padding) / 2
    rows = (grid[:, -1, 0] - grid[:, 0, 0]) * to_metres  # along the window's second axis
    closing = quat_to_matrix(h[:, 3:])[:, :2, 1]
    closing = closing / closing.norm(dim=-1, keepdim=True)
    # Second axis parallel to the projected closing axis, first axis perpendicular to it.
    torch.testing.assert_close(rows / rows.norm(dim=-1, keepdim=True), closing, atol=1e-5,
                               rtol=0)
    cols = grid[:, 0, -1] - grid[:, 0, 0]
    assert (cols * closing).sum(-1).abs().max() < 1e-5
    # Pixel centres span (r - 1) / r of the crop side.
    torch.testing.assert_close(rows.norm(dim=-1), torch.full((50,), CFG6.crop_size * (r - 1) / r),
                               atol=1e-6, rtol=0)
    # The window is centred on the grasp position.
    centre = grid.mean((1, 2)) * to_metres + CFG6.workspace_size / 2
    torch.testing.assert_close(centre, h[:, :2], atol=1e-6, rtol=0)
    # The side planes' windows stay axis-aligned.
    side = inputs.grids[1].reshape(50, r, r, 2)
    assert (side[:, -1, 0, 0] - side[:, 0, 0, 0]).abs().max() < 1e-6


def test_ensemble_is_log_mean_of_member_ratios(planes):
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(CFG6, 4), seed=1).eval()
    h = grasps(40, 6).reshape(2, 20, 7)
    pl = planes.select(torch.tensor([0, 2]))
    with torch.no_grad():
        members = ens.member_log_ratios(pl, h, 1)
        assert members.shape == (4, 2, 20)
        for i, m in enumerate(ens.members):
            torch.testing.assert_close(members[i], m(pl, h, 1), atol=1e-5, rtol=0)
        reference = members.double().exp().mean(0).log()
        torch.testing.assert_close(ens(pl, h, 1).double(), reference, atol=1e-6, rtol=0)
    # Members start from different seeds.
    w = [m.head_mlp[0].weight for m in ens.members]
    assert not torch.equal(w[0], w[1])


@pytest.mark.parametrize("cfg", [CFG6, CFG4], ids=["6dof", "4dof"])
def test_bound_ratios_equal_the_sum_of_ensembles(planes, cfg):
    # Two rounds' ensembles (3 and 2 members, chunked in passes of 7 grasps) bound to scenes.
    ens = [RatioEnsemble.from_config(RatioEnsembleConfig(cfg, n), seed=10 * n).eval()
           for n in (3, 2)]
    for e in ens:
        e.requires_grad_(False)
    pl = planes.select(torch.tensor([0, 2]))
    bound = BoundRatios(ens, pl, chunk_size=14)
    h = grasps(2 * 20, 8, cfg.dof).reshape(2, 20, cfg.grasp_dim).requires_grad_(True)
    S = torch.tensor([0.0, 1.0]).repeat(10)
    reference = ens[0](pl, h, S) + ens[1](pl, h, S)
    out = bound(h, S)
    assert out.shape == (2, 20)
    # Same arithmetic regrouped: equal to float32 rounding.
    torch.testing.assert_close(out, reference, atol=1e-5, rtol=0)
    g_ref, = torch.autograd.grad(reference.sum(), h)
    g, = torch.autograd.grad(out.sum(), h)
    torch.testing.assert_close(g, g_ref, atol=1e-5, rtol=1e-4)
    members = bound.member_log_ratios(h.detach(), S)
    torch.testing.assert_close(members[3:], ens[1].member_log_ratios(pl, h.detach(), S),
                               atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="NaN"):
        bound(torch.full_like(h, float("nan")))
    other = RatioEnsemble.from_config(RatioEnsembleConfig(
        RatioConfig.for_occupancy(OCC, dof=cfg.dof, conv_channels=(4, 4, 4), hidden=(16,)), 2))
    with pytest.raises(ValueError, match="different member configuration"):
        BoundRatios([ens[0], other], pl)
    with pytest.raises(TypeError, match="RatioEnsemble"):
        BoundRatios([], pl)


@pytest.mark.parametrize("cfg", [CFG6, CFG4, RatioConfig.for_occupancy(
    OCC, conv_channels=(4, 4, 4), hidden=(16,), rotate_crop=False)],
    ids=["6dof", "4dof", "6dof-fixed-windows"])
def test_bound_ratios_gradient_off_the_sphere_and_for_vertical_closing(planes, cfg):
    """BoundRatios' gradient equals the ensemble's also for orientations off the unit sphere
    (the model may be evaluated there) and for a hand closing vertically (the xy window then
    stays axis-aligned)."""
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(cfg, 2), seed=3).eval()
    ens.requires_grad_(False)
    pl = planes.select(1)
    bound = BoundRatios([ens], pl, chunk_size=16)
    h = grasps(30, 11, cfg.dof)
    h[:10, 3:] *= 1.7  # not unit
    if cfg.dof == 6:  # hand y axis along +z and -z: no turn of the xy window
        h[10, 3:] = torch.tensor([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
        h[11, 3:] = torch.tensor([-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    S = (torch.arange(30) % 2).float()
    h = h.requires_grad_(True)
    out = bound(h, S, validate=False)
    g, = torch.autograd.grad(out.sum() + out[3] * 2.0, h)
    ref = ens(pl, h, S, validate=False)
    g_ref, = torch.autograd.grad(ref.sum() + ref[3] * 2.0, h)
    torch.testing.assert_close(out, ref.detach(), atol=1e-5, rtol=0)
    torch.testing.assert_close(g, g_ref, atol=1e-5, rtol=1e-4)
    assert g.abs().sum() > 0
    # Both paths share the grasp geometry, so check it on its own: the orientation's length
    # does not matter (its encoding is that of the unit vector).
    unit = torch.cat([h[:, :3], h[:, 3:] / h[:, 3:].norm(dim=-1, keepdim=True)], -1).detach()
    with torch.no_grad():
        torch.testing.assert_close(bound(unit, S), out.detach(), atol=1e-5, rtol=0)


def test_ensemble_refuses_mixed_configurations():
    with pytest.raises(ValueError, match="crop_resolution"):
        RatioEnsemble([RatioEstimator(CFG6), RatioEstimator(
            RatioConfig.for_occupancy(OCC, conv_channels=(4, 4, 4), hidden=(32, 32),
                                      crop_resolution=6))])
    with pytest.raises(ValueError, match="at least one"):
        RatioEnsemble([])


def test_bad_inputs_raise(planes):
    est = RatioEstimator(CFG6, seed=0)
    one = planes.select(0)
    h = grasps(5, 7)
    bad = h.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        est(one, bad)
    with pytest.raises(ValueError, match=r"\(\*, 7\)"):
        est(one, h[:, :6])
    with pytest.raises(ValueError, match="not unit"):
        est(one, torch.cat([h[:, :3], 1.1 * h[:, 3:]], 1))
    with pytest.raises(ValueError, match="outside the workspace"):
        est(one, torch.cat([h[:, :3] + 0.5, h[:, 3:]], 1))
    with pytest.raises(ValueError, match="outcomes"):
        est(one, h, torch.full((5,), 0.5))
    with pytest.raises(ValueError, match="one scene"):
        est(planes, h)
    with pytest.raises(TypeError, match="floating-point"):
        est(one, h.long())
    est4 = RatioEstimator(CFG4, seed=0)
    with pytest.raises(ValueError, match=r"\(\*, 5\)"):
        est4(one, h)
    wrong = RatioEstimator(RatioConfig(conv_channels=(4, 4, 4)))  # expects 32 channels
    with pytest.raises(ValueError, match="plane xy"):
        wrong(one, h)


def test_config_validation():
    assert CFG4.planes == ("xy",) and CFG6.planes == ("xy", "xz", "yz")
    assert CFG4.grasp_dim == 5 and CFG6.grasp_dim == 7
    with pytest.raises(ValueError, match="dof"):
        RatioConfig(dof=5)
    with pytest.raises(ValueError, match="planes"):
        RatioConfig(planes=("xy", "ab"))
    with pytest.raises(ValueError, match="conv_channels"):
        RatioConfig(conv_channels=(4, 4))
    with pytest.raises(ValueError, match="crop_size"):
        RatioConfig(crop_size=0.0)
    with pytest.raises(ValueError, match="feature_dim"):
        CFG6.check_occupancy(ConvONetConfig())


def test_4dof_window_turns_with_the_yaw(planes):
    """Turning the scene by -90° about the grasp (torch.rot90 of the xy plane about the centre of
    the workspace) and the yaw by -90° reproduces the same window, up to float rounding."""
    est = RatioEstimator(CFG4, seed=0)
    gen = torch.Generator().manual_seed(9)
    one = planes.select(0)
    one = one._replace(xy=torch.randn(one.xy.shape, generator=gen))  # spatially rich features
    turned = one._replace(xy=torch.rot90(one.xy, 1, dims=(-2, -1)))
    theta = torch.tensor([0.3, 1.2, 2.5, -0.7])
    x = torch.tensor([0.15, 0.15, 0.1]).expand(4, 3)

    def window(pl, th):
        h = torch.cat([x, torch.stack([th.cos(), th.sin()], -1)], -1)
        return est.windows(pl, est.prepare(pl, h))

    with torch.no_grad():
        a, b = window(one, theta), window(turned, theta - math.pi / 2)
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
        # The same turn without turning the yaw gives a different window.
        assert (window(turned, theta) - a).abs().mean() > 0.1 * a.abs().mean()


def test_ensemble_chunking_does_not_change_results(planes):
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(CFG6, 3), seed=2).eval()
    h = grasps(3 * 50, 8).reshape(3, 50, 7)
    s = torch.tensor([0.0, 1.0]).repeat(75).reshape(3, 50)
    with torch.no_grad():
        whole = ens.member_log_ratios(planes, h, s)
        ens.chunk_size = 7  # 2 grasps per scene per pass
        torch.testing.assert_close(ens.member_log_ratios(planes, h, s), whole, atol=1e-6, rtol=0)
        one = planes.select(1)
        torch.testing.assert_close(ens(one, h[1], s[1]), ens(planes, h, s)[1], atol=1e-6, rtol=0)


def test_checkpoint_parameter_names_are_stable():
    """Checkpoints store the state dict; these names are what the shipped models hold."""
    est = RatioEstimator(CFG6, seed=0)
    assert list(est.state_dict()) == [
        "project.weight", "project.bias", "local.1.weight", "local.1.bias", "local.3.weight",
        "local.3.bias", "head_mlp.0.weight", "head_mlp.0.bias", "head_mlp.2.weight",
        "head_mlp.2.bias", "head_mlp.4.weight", "head_mlp.4.bias"]
    assert [c.stride for c in est.conv_layers] == [(2, 2), (2, 2)]
    assert [lin.out_features for lin in est.linear_layers] == [32, 32, 1]


@pytest.mark.parametrize("cfg", [CFG6, CFG4], ids=["6dof", "4dof"])
def test_one_forward_serves_estimator_ensemble_and_bound(planes, cfg):
    """The estimator, the ensemble and BoundRatios run one forward pass: an estimator equals the
    ensemble of itself alone, a member of an ensemble equals its own evaluation, and the bound
    ensemble equals the ensemble, all to the bit when the passes are chunked alike."""
    ens = RatioEnsemble.from_config(RatioEnsembleConfig(cfg, 3), seed=5).eval()
    ens.requires_grad_(False)
    pl = planes.select(torch.tensor([0, 2]))
    h = grasps(2 * 30, 12, cfg.dof).reshape(2, 30, cfg.grasp_dim)
    S = (torch.arange(60) % 2).float().reshape(2, 30)
    with torch.no_grad():
        est = ens.members[1]
        assert torch.equal(est(pl, h, S), RatioEnsemble([est])(pl, h, S))
        bound = BoundRatios([ens], pl, chunk_size=ens.chunk_size)
        assert torch.equal(bound(h, S), ens(pl, h, S))
        # The training path (features, then the head for each outcome) is the same pass.
        feats, shape = est.features(pl, h)
        torch.testing.assert_close(est.head(feats, S.reshape(-1)).reshape(shape), est(pl, h, S),
                                   atol=0, rtol=0)
