"""Training the occupancy network on synthetic table-top scenes made with trimesh."""

import math

import numpy as np
import pytest
import torch
import trimesh

from inference.occupancy import occupancy_iou, split_scenes, train_occupancy
from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE
from sbi_grasp.nets.convonet import ConvOccupancyNet, ConvONetConfig

N_POINTS = 2048
# Small sizes keep the training test near 10 s on one thread.
SMALL = ConvONetConfig(c_dim=16, hidden_dim=16, plane_resolution=16, unet_depth=3,
                       unet_start_filters=8, encoder_blocks=3, decoder_blocks=3)


def _objects(rng: np.random.Generator, n: int) -> list[dict]:
    objs = []
    for _ in range(n):
        centre_xy = rng.uniform(0.08, 0.22, 2)
        if rng.random() < 0.5:
            ext = rng.uniform(0.03, 0.08, 3)
            objs.append({"kind": "box", "ext": ext, "yaw": rng.uniform(0, math.pi),
                         "c": np.array([*centre_xy, TABLE_HEIGHT + ext[2] / 2])})
        else:
            r, h = rng.uniform(0.015, 0.04), rng.uniform(0.04, 0.12)
            objs.append({"kind": "cyl", "r": r, "h": h,
                         "c": np.array([*centre_xy, TABLE_HEIGHT + h / 2])})
    return objs


def _mesh(o: dict) -> trimesh.Trimesh:
    T = np.eye(4)
    T[:3, 3] = o["c"]
    if o["kind"] == "box":
        T[:3, :3] = trimesh.transformations.rotation_matrix(o["yaw"], [0, 0, 1])[:3, :3]
        return trimesh.creation.box(o["ext"], transform=T)
    return trimesh.creation.cylinder(o["r"], o["h"], sections=24, transform=T)


def _inside(o: dict, p: np.ndarray) -> np.ndarray:
    d = p - o["c"]
    if o["kind"] == "box":
        c, s = math.cos(o["yaw"]), math.sin(o["yaw"])
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        return np.all(np.abs(local) < o["ext"] / 2, 1)
    return (np.hypot(d[:, 0], d[:, 1]) < o["r"]) & (np.abs(d[:, 2]) < o["h"] / 2)


def make_scene(rng: np.random.Generator, n_objects: int = 3, n_queries: int = 2048):
    """Points seen from one camera (ray cast on the object meshes, 1 mm noise), queries (half
    uniform in the workspace, half within ~1 cm of the surfaces) and analytic labels."""
    objs = _objects(rng, n_objects)
    mesh = trimesh.util.concatenate([_mesh(o) for o in objs])
    eye = np.array([0.15, -0.2, 0.45]) + rng.normal(0, 0.02, 3)
    target = np.array([0.15, 0.15, 0.08])
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    a = np.linspace(-0.35, 0.35, 96)
    u, v = np.meshgrid(a, a)
    dirs = fwd + u.reshape(-1, 1) * right + v.reshape(-1, 1) * up
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits, _, _ = mesh.ray.intersects_location(np.broadcast_to(eye, dirs.shape), dirs,
                                              multiple_hits=False)
    pick = rng.choice(len(hits), N_POINTS, replace=len(hits) < N_POINTS)
    points = hits[pick] + rng.normal(0, 0.001, (N_POINTS, 3))
    near, _ = trimesh.sample.sample_surface(mesh, n_queries // 2, seed=int(rng.integers(2**31)))
    queries = np.concatenate([rng.uniform(0, WORKSPACE_SIZE, (n_queries - len(near), 3)),
                              near + rng.normal(0, 0.01, near.shape)])
    queries = np.clip(queries, 0, WORKSPACE_SIZE)
    labels = np.zeros(len(queries), bool)
    for o in objs:
        labels |= _inside(o, queries)
    return points, queries, labels


def make_dataset(seed: int, n_scenes: int):
    rng = np.random.default_rng(seed)
    data = [make_scene(rng) for _ in range(n_scenes)]
    P, X, Y = (np.stack(d) for d in zip(*data, strict=True))
    return (torch.tensor(P, dtype=torch.float32), torch.tensor(X, dtype=torch.float32),
            torch.tensor(Y))


@pytest.fixture(scope="module")
def scenes():
    return make_dataset(0, 32)


def test_scene_labels_agree_with_mesh_contains():
    rng = np.random.default_rng(3)
    objs = _objects(rng, 3)
    p = rng.uniform(0.05, 0.25, (2000, 3))
    for o in objs:
        assert np.array_equal(_inside(o, p), _mesh(o).contains(p))


def test_split_is_by_scene_and_disjoint():
    train, val = split_scenes(40, 0.1, np.random.default_rng(0))
    assert len(val) == 4 and len(train) == 36
    assert not set(train) & set(val)
    with pytest.raises(ValueError, match="val_fraction"):
        split_scenes(10, 1.0, np.random.default_rng(0))


@pytest.mark.slow
def test_training_raises_iou_well_above_trivial(scenes):
    torch.set_num_threads(1)
    P, X, Y = scenes
    net = ConvOccupancyNet(SMALL, seed=0)
    hist = train_occupancy(net, P, X, Y, epochs=12, batch_size=4, queries_per_scene=1024,
                           lr=2e-3, val_fraction=0.125, patience=5, seed=0, progress=False)
    val = hist["val_scenes"]
    assert len(val) == 4 and not set(val) & set(hist["train_scenes"])
    iou = occupancy_iou(net, P[val], X[val], Y[val])
    # Trivial baseline: calling every query occupied scores IoU = fraction of occupied queries
    # (about 0.24 here; predicting nothing scores 0, as the untrained net does). A net that has
    # learnt the shapes from the partial cloud must clear it by a wide margin: we require 0.45
    # and 0.15 above the trivial score, while 12 epochs of this small net reach 0.56-0.62 over
    # seeds 0-3 (4 validation scenes, so epoch-to-epoch spread is ~0.05).
    trivial = float(Y[val].float().mean())
    assert trivial < 0.3
    assert iou > max(0.45, trivial + 0.15), (iou, trivial, hist["val_iou"])
    assert hist["val_loss"][hist["best_epoch"]] < hist["val_loss"][0]
    assert occupancy_iou(net, P[val], X[val], Y[val], reduction="none").shape == (4,)


def test_rejects_bad_data(scenes):
    P, X, Y = scenes
    net = ConvOccupancyNet(SMALL, seed=0)
    with pytest.raises(ValueError, match="query_points"):
        train_occupancy(net, P, X[:3], Y, epochs=1, progress=False)
    with pytest.raises(ValueError, match="labels"):
        train_occupancy(net, P, X, Y[:, :10], epochs=1, progress=False)
    bad = P.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        train_occupancy(net, bad, X, Y, epochs=1, progress=False)
