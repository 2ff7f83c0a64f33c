"""Checkpoints: bit-exact round trips, plain contents, checksums, refusal of mismatches."""

import os
from pathlib import Path

import pytest
import torch

from sbi_grasp.nets.checkpoint import (
    FORMAT,
    LEGACY_FORMAT,
    CheckpointError,
    load_checkpoint,
    payload_digest,
    save_checkpoint,
    upgrade_checkpoint,
)
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig
from sbi_grasp.nets.ratio import RatioConfig, RatioEnsemble, RatioEnsembleConfig, RatioEstimator

torch.set_num_threads(1)
OCC = ConvONetConfig.tiny()
CFG = RatioConfig.for_occupancy(OCC, conv_channels=(4, 4, 4), hidden=(16,))


def _perturbed(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Move every parameter off its initial value (zero-initialised weights included)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=gen) * 0.01)
    return module.eval()


def _inputs():
    gen = torch.Generator().manual_seed(0)
    P = 0.05 + 0.2 * torch.rand(2, 128, 3, generator=gen)
    q = torch.randn(2, 6, 4, generator=gen)
    x = 0.05 + 0.2 * torch.rand(2, 6, 3, generator=gen)
    return P, torch.cat([x, q / q.norm(dim=-1, keepdim=True)], -1)


def _assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and torch.equal(sa[k], sb[k]), k


def test_round_trips_bit_exactly(tmp_path):
    P, h = _inputs()
    occ = _perturbed(ConvOccupancyNet(OCC, seed=0), 1)
    est = _perturbed(RatioEstimator(CFG, seed=0), 2)
    ens = _perturbed(RatioEnsemble.from_config(RatioEnsembleConfig(CFG, 3), seed=5), 3)
    extra = {"history": {"val_loss": [0.5, 0.25]}, "note": "smoke", "seeds": (1, 2)}
    with torch.no_grad():
        planes = occ.encode(P)
        for name, module in (("occ", occ), ("est", est), ("ens", ens)):
            path = save_checkpoint(tmp_path / f"{name}.pt", module, module.config, extra)
            loaded, config, extra_back = load_checkpoint(path, module.config)
            assert type(loaded) is type(module) and config == module.config
            assert extra_back == extra
            assert not loaded.training
            _assert_same_state(module, loaded)
            if name == "occ":
                assert torch.equal(loaded(P, h[..., :3]), module(P, h[..., :3]))
            else:
                assert torch.equal(loaded(planes, h), module(planes, h))
    # Only the final files remain: no temporary names left behind.
    assert sorted(os.listdir(tmp_path)) == ["ens.pt", "est.pt", "occ.pt"]


def test_file_holds_only_plain_types(tmp_path):
    est = RatioEstimator(CFG, seed=0)
    path = save_checkpoint(tmp_path / "est.pt", est, est.config)
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FORMAT and payload["kind"] == "RatioEstimator"
    assert payload["config"]["conv_channels"] == (4, 4, 4)
    assert set(payload["versions"]) == {"sbi_grasp", "torch", "python"}
    assert payload["versions"]["torch"] == torch.__version__


def test_overwrite_replaces_the_file(tmp_path):
    path = tmp_path / "est.pt"
    a, b = RatioEstimator(CFG, seed=0), RatioEstimator(CFG, seed=1)
    save_checkpoint(path, a, a.config)
    save_checkpoint(path, b, b.config)
    state = torch.random.get_rng_state()
    _assert_same_state(load_checkpoint(path)[0], b)
    assert torch.equal(torch.random.get_rng_state(), state)  # loading leaves the global RNG


def test_refuses_mismatched_configuration_and_kind(tmp_path):
    est = RatioEstimator(CFG, seed=0)
    path = save_checkpoint(tmp_path / "est.pt", est, est.config)
    other = RatioConfig.for_occupancy(OCC, conv_channels=(4, 4, 4), hidden=(16,),
                                      crop_resolution=12)
    with pytest.raises(ValueError, match=r"crop_resolution \(8 != 12\)"):
        load_checkpoint(path, other)
    with pytest.raises(ValueError, match="ConvONetConfig"):
        load_checkpoint(path, OCC)
    with pytest.raises(ValueError, match="expected a RatioEnsemble"):
        load_checkpoint(path, kind="RatioEnsemble")
    ens_cfg = RatioEnsembleConfig(CFG, 2)
    ens = RatioEnsemble.from_config(ens_cfg)
    ens_path = save_checkpoint(tmp_path / "ens.pt", ens, ens_cfg)
    with pytest.raises(ValueError, match="n_members"):
        load_checkpoint(ens_path, RatioEnsembleConfig(CFG, 5))
    with pytest.raises(ValueError, match=r"member\.hidden"):
        load_checkpoint(ens_path, RatioEnsembleConfig(
            RatioConfig.for_occupancy(OCC, conv_channels=(4, 4, 4)), 2))


def test_save_rejects_wrong_arguments(tmp_path):
    est = RatioEstimator(CFG, seed=0)
    with pytest.raises(ValueError, match="crop_size"):
        save_checkpoint(tmp_path / "x.pt", est, RatioConfig.for_occupancy(
            OCC, conv_channels=(4, 4, 4), hidden=(16,), crop_size=0.2))
    with pytest.raises(TypeError, match="RatioConfig"):
        save_checkpoint(tmp_path / "x.pt", est, OCC)
    with pytest.raises(TypeError, match="cannot checkpoint"):
        save_checkpoint(tmp_path / "x.pt", torch.nn.Linear(2, 2), CFG)
    with pytest.raises(TypeError, match="extra"):
        save_checkpoint(tmp_path / "x.pt", est, est.config, extra=[1])
    assert not os.listdir(tmp_path)


def test_extra_must_be_plain(tmp_path):
    est = RatioEstimator(CFG, seed=0)
    with pytest.raises(TypeError, match=r"extra\['when'\] is a object"):
        save_checkpoint(tmp_path / "x.pt", est, est.config, extra={"when": object()})


def test_flipped_bytes_are_refused_naming_the_file(tmp_path):
    est = _perturbed(RatioEstimator(CFG, seed=0), 4)
    path = save_checkpoint(tmp_path / "est.pt", est, est.config)
    payload = torch.load(path, weights_only=True)
    assert payload["sha256"] == payload_digest(payload)
    # Flip 16 bytes inside the largest tensor's stored data (found by its bytes in the file).
    name = max(payload["state_dict"], key=lambda k: payload["state_dict"][k].numel())
    weight = payload["state_dict"][name].contiguous()
    raw = weight.view(-1).view(torch.uint8).numpy().tobytes()
    data = bytearray(path.read_bytes())
    at = bytes(data).index(raw)
    for i in range(16):
        data[at + 7 * i] ^= 0xFF
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(data))
    assert not torch.equal(torch.load(bad, weights_only=True)["state_dict"][name],
                           weight)  # torch alone loads the damaged tensor without complaint
    with pytest.raises(CheckpointError, match=r"flipped\.pt is corrupted"):
        load_checkpoint(bad)


def test_truncated_file_and_other_files_name_the_path(tmp_path):
    est = RatioEstimator(CFG, seed=0)
    path = save_checkpoint(tmp_path / "est.pt", est, est.config)
    short = tmp_path / "short.pt"
    short.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"cannot read checkpoint .*short\.pt"):
        load_checkpoint(short)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"notes\.pt"):
        load_checkpoint(text)
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(CheckpointError, match=r"tensor\.pt is not an sbi_grasp checkpoint"):
        load_checkpoint(tensor)
    with pytest.raises(CheckpointError, match=r"est\.pt holds a RatioEstimator"):
        load_checkpoint(path, kind="ConvOccupancyNet")
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        load_checkpoint(tmp_path / "missing.pt")


def test_legacy_format_loads_and_upgrades_bit_exactly(tmp_path):
    est = _perturbed(RatioEstimator(CFG, seed=0), 5)
    path = save_checkpoint(tmp_path / "est.pt", est, est.config, extra={"round": 0})
    payload = torch.load(path, weights_only=True)
    legacy = {k: v for k, v in payload.items() if k != "sha256"} | {"format": LEGACY_FORMAT}
    torch.save(legacy, path)
    _assert_same_state(load_checkpoint(path)[0], est)
    upgrade_checkpoint(path)
    again = torch.load(path, weights_only=True)
    assert again["format"] == FORMAT and again["versions"] == payload["versions"]
    _assert_same_state(load_checkpoint(path)[0], est)


def test_every_shipped_checkpoint_is_verified():
    root = Path(__file__).resolve().parents[3] / "sbi_grasp" / "assets" / "models"
    files = sorted(root.glob("*/*.pt"))
    assert len(files) >= 7  # the three shipped models' occupancy and ratio files
    for f in files:
        payload = torch.load(f, weights_only=True)
        assert payload["format"] == FORMAT, f
        assert payload["sha256"] == payload_digest(payload), f
