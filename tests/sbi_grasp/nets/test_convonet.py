"""Convolutional occupancy network: shapes, caching, broadcasting, geometry, validation."""

import dataclasses

import pytest
import torch

from sbi_grasp.nets.convonet import (
    BoundOccupancy,
    ConvOccupancyNet,
    ConvONetConfig,
    Planes,
    _cell_index,
    normalize_coordinates,
    plane_coordinates,
    sample_plane_features,
    seeded_init,
)

torch.set_num_threads(1)
SMALL = ConvONetConfig.tiny(unet_depth=3, encoder_blocks=3, decoder_blocks=3)


def _cloud(gen: torch.Generator, *shape: int) -> torch.Tensor:
    return 0.05 + 0.2 * torch.rand(*shape, 3, generator=gen)


@pytest.fixture(scope="module")
def net():
    return ConvOccupancyNet(SMALL, seed=0).eval()


def test_default_sizes_and_shapes():
    net = ConvOccupancyNet(seed=0)
    cfg = net.config
    assert (cfg.c_dim, cfg.plane_resolution, cfg.unet_depth, cfg.padding) == (32, 40, 3, 0.1)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        planes = net.encode(_cloud(gen, 2, 2048))
        assert isinstance(planes, Planes)
        assert all(p.shape == (2, 32, 40, 40) for p in planes)
        x = _cloud(gen, 2, 50)
        assert net.features(planes, x).shape == (2, 50, 32)
        assert net.logits(planes, x).shape == (2, 50)


def test_cached_planes_equal_forward(net):
    gen = torch.Generator().manual_seed(1)
    P, x = _cloud(gen, 3, 512), _cloud(gen, 3, 40)
    with torch.no_grad():
        planes = net.encode(P)
        assert torch.equal(net(P, x), net.logits(planes, x))
        # The second query set reuses the same planes.
        x2 = _cloud(gen, 3, 7)
        assert torch.equal(net(P, x2), net.logits(planes, x2))


def test_broadcasting_matches_per_scene_evaluation(net):
    gen = torch.Generator().manual_seed(2)
    P, x = _cloud(gen, 3, 512), _cloud(gen, 3, 20)
    with torch.no_grad():
        planes = net.encode(P)
        batched = net.logits(planes, x)
        for b in range(3):
            one = net.logits(planes.select(b), x[b])  # (M, 3) with planes of batch 1
            assert one.shape == (20,)
            torch.testing.assert_close(one, batched[b], atol=1e-6, rtol=0)
        # One scene, many query sets: planes of batch 1 with x of shape (4, 5, 3).
        single = planes.select(0)
        many = _cloud(gen, 4, 5)
        out = net.logits(single, many)
        assert out.shape == (4, 5)
        torch.testing.assert_close(out.reshape(-1), net.logits(single, many.reshape(-1, 3)),
                                   atol=1e-6, rtol=0)
        assert net.encode(P[0]).xy.shape[0] == 1  # a single (N, 3) cloud
        with pytest.raises(ValueError, match="one scene"):
            net.logits(planes, x[0])


def test_encoding_is_invariant_to_point_order(net):
    gen = torch.Generator().manual_seed(3)
    P = _cloud(gen, 1, 600)
    perm = torch.randperm(600, generator=gen)
    with torch.no_grad():
        a, b = net.encode(P), net.encode(P[:, perm])
    for pa, pb in zip(a, b, strict=True):
        # Scatter-mean sums in a different order: equal up to float32 rounding.
        torch.testing.assert_close(pa, pb, atol=1e-5, rtol=1e-5)


def test_scatter_cells_and_bilinear_sampling_agree():
    """A point lies in the cell whose centre grid_sample reads at that cell's centre."""
    R, size, pad = 16, 0.3, 0.1
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(1, 300, 3, generator=gen) * size
    u = normalize_coordinates(x, size, pad)
    values = torch.randn(1, 1, R, R, generator=gen)
    planes = Planes(values, values, values)
    for name in ("xy", "xz", "yz"):
        idx = _cell_index(u, name, R)[0]
        col, row = idx % R, idx // R
        uv = plane_coordinates(u, name)[0]
        # The cell holds the point: its centre is within half a cell of the point.
        centre = torch.stack([(col + 0.5) / R, (row + 0.5) / R], -1)
        assert ((uv - centre).abs() <= 0.5 / R + 1e-6).all()
        # Sampling at the cell centre returns exactly that cell's value.
        a, b = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}[name]
        xc = torch.full((300, 3), 0.5)
        xc[:, a], xc[:, b] = centre[:, 0], centre[:, 1]
        x_ws = ((xc - 0.5) * (1 + pad) + 0.5) * size
        got = sample_plane_features(Planes(values, values, values), x_ws[None], workspace_size=size,
                                    padding=pad, which=(name,))[0, :, 0]
        torch.testing.assert_close(got, values[0, 0, row, col], atol=1e-5, rtol=0)
    assert planes.batch_size == 1


def test_gradients_with_respect_to_queries_are_finite(net):
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        planes = net.encode(_cloud(gen, 1, 512))
    x = _cloud(gen, 30).requires_grad_()
    (g,) = torch.autograd.grad(net.log_prob_occupied(planes, x).sum(), x)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        ConvONetConfig(plane_resolution=30, unet_depth=3)
    with pytest.raises(ValueError, match="padding"):
        ConvONetConfig(padding=1.5)
    with pytest.raises(TypeError, match="c_dim"):
        ConvONetConfig(c_dim=3.5)
    with pytest.raises(ValueError, match="hidden_dim"):
        ConvONetConfig(hidden_dim=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        SMALL.c_dim = 4


def test_bad_points_and_queries_raise(net):
    gen = torch.Generator().manual_seed(6)
    P = _cloud(gen, 1, 100)
    bad = P.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        net.encode(bad)
    bad[0, 3, 1] = float("inf")
    with pytest.raises(ValueError, match="NaN or infinite"):
        net.encode(bad)
    with pytest.raises(ValueError, match="shape"):
        net.encode(P[..., :2])
    with pytest.raises(ValueError, match="outside the workspace"):
        net.encode(P + 1.0)
    with pytest.raises(TypeError, match="floating-point"):
        net.encode(P.long())
    with pytest.raises(TypeError, match="torch.Tensor"):
        net.encode(P.numpy())
    planes = net.encode(P)
    with pytest.raises(ValueError, match="query points"):
        net.logits(planes, torch.full((1, 4, 3), -0.2))
    with pytest.raises(ValueError, match="shape"):
        net.logits(planes, P[..., :2])


def test_bound_occupancy_equals_the_network_and_its_gradient(net):
    """The scene-bound decoder (one resampling call, merged ψ projections, addmm layers) is the
    network's function, inside the workspace and beyond it (border clamping), with the same
    gradient; fc_1 is zero at initialisation, so it is filled to exercise the residual path."""
    gen = torch.Generator().manual_seed(3)
    trained = ConvOccupancyNet(SMALL, seed=1).eval()
    with torch.no_grad():
        for block in trained.decoder.blocks:
            block.fc_1.weight.normal_(0, 0.3, generator=gen)
        planes = trained.encode(_cloud(gen, 1, 512))
    bound = BoundOccupancy(trained, planes)
    x = (torch.rand(300, 3, generator=gen) * 0.4 - 0.05).requires_grad_(True)
    ref = trained.logits(planes, x[None], validate=False)[0]
    out = bound(x)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    g_ref, = torch.autograd.grad(ref.sum(), x)
    g, = torch.autograd.grad(bound(x).sum(), x)
    torch.testing.assert_close(g, g_ref, atol=1e-4, rtol=1e-4)
    assert g.abs().sum() > 0
    with pytest.raises(ValueError, match="one scene"):
        BoundOccupancy(trained, Planes(*(torch.cat([p, p]) for p in planes)))


def test_context_rebinds_when_the_planes_change(net):
    from models.context import GraspContext

    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():
        a, b = net.encode(_cloud(gen, 1, 256)), net.encode(_cloud(gen, 1, 256))
    ctx = GraspContext(planes=a, occupancy=net)
    x = 0.3 * torch.rand(50, 3, generator=gen)
    with torch.no_grad():
        torch.testing.assert_close(ctx.occupancy_logits(x), net.logits(a, x), atol=1e-5, rtol=0)
        ctx.planes = b
        torch.testing.assert_close(ctx.occupancy_logits(x), net.logits(b, x), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="no occupancy network"):
        GraspContext().occupancy_logits(x)


def test_seeded_init_is_reproducible_and_leaves_the_global_rng_alone():
    state = torch.random.get_rng_state()
    a, b = ConvOccupancyNet(SMALL, seed=4), ConvOccupancyNet(SMALL, seed=4)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))
    other = ConvOccupancyNet(SMALL, seed=5)
    assert not torch.equal(a.decoder.fc_p.weight, other.decoder.fc_p.weight)
    with seeded_init(4):
        first = torch.rand(3)
    with seeded_init(4):
        assert torch.equal(torch.rand(3), first)
    assert torch.equal(torch.random.get_rng_state(), state)
    with seeded_init(None):  # no seed: the global stream, which then moves on
        torch.rand(1)
    assert not torch.equal(torch.random.get_rng_state(), state)
    torch.random.set_rng_state(state)
