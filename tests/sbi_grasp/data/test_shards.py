import json

import numpy as np
import pytest

from sbi_grasp.data.shards import CorruptShardError, read_shard, shard_is_valid, write_shard

REASONS = ("success", "collision_pregrasp", "collision_approach", "empty", "slipped")


def _records(rng, n=3, m=5, k=7):
    return {
        "scene_index": np.arange(n), "points": rng.random((n, 2048, 3)),
        "T_world_cam": np.tile(np.eye(4), (n, 1, 1)), "K": np.tile(np.eye(3), (n, 1, 1)),
        "grasps": rng.random((n, m, 7)), "success": rng.random((n, m)) < 0.5,
        "reason": rng.integers(0, 5, (n, m)), "occ_points": rng.random((n, k, 3)),
        "occ_labels": rng.random((n, k)) < 0.5,
        "latent": [json.dumps({"scene": i}) for i in range(n)],
    }


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rec = _records(rng)
    path = write_shard(tmp_path / "shard-00000.h5", rec, REASONS)
    assert not list(tmp_path.glob("*.tmp"))
    out = read_shard(path)
    assert out["reasons"] == REASONS
    np.testing.assert_array_equal(out["points"], rec["points"].astype(np.float32))
    np.testing.assert_array_equal(out["success"], rec["success"])
    assert [json.loads(s)["scene"] for s in out["latent"]] == [0, 1, 2]


def test_corruption_is_detected(tmp_path):
    import h5py

    rng = np.random.default_rng(1)
    path = write_shard(tmp_path / "shard-00000.h5", _records(rng), REASONS)
    with h5py.File(path, "r+") as f:
        f["success"][0, 0] = not f["success"][0, 0]
    with pytest.raises(CorruptShardError, match="corrupted"):
        read_shard(path)
    assert not shard_is_valid(path)
    path.write_bytes(b"not an hdf5 file")
    with pytest.raises(CorruptShardError, match="cannot read"):
        read_shard(path)


def test_inconsistent_records_are_refused(tmp_path):
    rng = np.random.default_rng(2)
    rec = _records(rng)
    rec["success"] = rec["success"][:2]
    with pytest.raises(ValueError, match="success"):
        write_shard(tmp_path / "s.h5", rec, REASONS)
    del rec["points"]
    with pytest.raises(ValueError, match="missing"):
        write_shard(tmp_path / "s.h5", rec, REASONS)
    assert not list(tmp_path.iterdir())
