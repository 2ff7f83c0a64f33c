"""The ranking round: candidates labelled on training scenes (the preset's real pipeline and
the simulator), a ranker trained on them, and presets that rank with it."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from inference.models_store import load_trained
from inference.pipeline import RankerScore, View, load_planner
from inference.ranker import (
    BACKED_OFF,
    FLAGGED,
    FREE,
    PADDING,
    collect,
    load_ranker,
    load_views,
    train_ranker,
)
from sbi_grasp.cli import main


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("ranker")
    collect(root / "data", objects="pybullet_random", scenario="packed", rounds=(0, 1),
            preset="default", progress=False)
    return root


@pytest.fixture(scope="module")
def trained_ranker(collected, tmp_path_factory):
    path = tmp_path_factory.mktemp("ranker-file") / "r.pt"
    train_ranker(collected / "data", path, members=1, epochs=1, progress=False)
    return path


def _preset_file(path, ranker, **keys):
    path.write_text(json.dumps({"format": "sbi_grasp.planner/1", "model": "packed_6dof",
                                "name": path.stem, "extends": "ranked", "ranker": str(ranker),
                                **keys}))
    return path


def test_collect_labels_every_candidate_and_resumes(collected):
    f = collected / "data" / "packed" / "round00000.npz"
    assert f.exists() and not list(f.parent.glob("*.tmp*"))
    with np.load(f, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
    # the default preset's stages make the candidates, its ranker left out
    assert meta["preset"]["ranker"] is None and meta["preset"]["vertical_copies"] == 25
    assert meta["preset"]["empty_check"] and meta["preset"]["width_check"]
    views = load_views(collected / "data")
    n, k = views["success"].shape
    assert n >= 1 and views["points"].shape == (n, 2048, 3) and views["grasps"].shape == (n, k, 7)
    assert set(np.unique(views["status"])) <= {FREE, BACKED_OFF, FLAGGED, PADDING}
    for v in range(n):
        real = views["status"][v] != PADDING
        # every candidate once: the MAP's 20 and their top-down copies
        assert 20 <= real.sum() <= 40 and sorted(views["rank"][v][real]) == list(
            range(int(real.sum())))
        assert np.isfinite(views["log_prob"][v][real]).sum() == 20  # copies have none
        # padding rows repeat real ones, labels included
        for i in np.flatnonzero(~real):
            same = (views["grasps"][v][real] == views["grasps"][v][i]).all(1)
            assert same.any() and views["success"][v][real][same][0] == views["success"][v][i]
    assert np.allclose(np.linalg.norm(views["grasps"][..., 3:], axis=-1), 1.0, atol=1e-4)
    assert ((views["reason"] == 0) == views["success"]).all()  # successes carry reason 0
    # a finished round is not collected again
    mtime = os.path.getmtime(f)
    collect(collected / "data", objects="pybullet_random", scenario="packed", rounds=(0, 1),
            preset="default", progress=False)
    assert os.path.getmtime(f) == mtime
    with pytest.raises(ValueError, match="rounds must be"):
        collect(collected / "data", objects="pybullet_random", rounds=(3, 3))


def test_views_of_two_contact_rules_are_not_mixed(collected, tmp_path):
    src = collected / "data" / "packed" / "round00000.npz"
    assert load_views(collected / "data")["contact"] == "strict"
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
        meta = json.loads(str(z["meta"]))
    other = tmp_path / "contact" / "packed"
    other.mkdir(parents=True)
    np.savez(other / "round00001.npz", meta=json.dumps({**meta, "contact": "allow-contact"}),
             **arrays)
    assert load_views(tmp_path / "contact")["contact"] == "allow-contact"
    with pytest.raises(ValueError, match="contact rule"):
        load_views([collected / "data", tmp_path / "contact"])


def test_the_ranker_learns_an_order_within_views(collected, tmp_path):
    """Trained on labels that depend on the grasp alone (its height above the view's median
    candidate), the ranker must order held-in candidates by them: a within-view AUC of 0.5 is
    chance, 0.7 is a loose bound a few epochs reach (the label is a smooth function of h)."""
    data = collected / "data"
    views = load_views(data)
    z = views["grasps"][..., 2]
    synthetic = tmp_path / "synthetic" / "packed"
    synthetic.mkdir(parents=True)
    arrays = {k: views[k] for k in ("points", "grasps", "status", "log_prob", "rank")}
    arrays["success"] = z > np.median(z, axis=1, keepdims=True)
    arrays["reason"] = np.where(arrays["success"], 0, 1).astype(np.int8)
    np.savez(synthetic / "round00000.npz", meta=json.dumps({}), **arrays)
    path = tmp_path / "ranker.pt"
    summary = train_ranker(tmp_path / "synthetic", path, members=1, epochs=60, patience=60,
                           batch_size=20 * len(z), progress=False)
    assert summary["views"] == len(z) and path.exists()
    stage = RankerScore(load_ranker(path))
    trained = load_trained(None, model="packed_6dof")
    aucs = []
    for i in range(len(z)):
        s = stage.log_ratios(View(views["points"][i], trained), views["grasps"][i])
        pos, neg = s[arrays["success"][i]], s[~arrays["success"][i]]
        aucs.append((pos[:, None] > neg[None]).mean())
    assert np.mean(aucs) > 0.7, aucs


def test_a_ranker_of_another_occupancy_network_is_refused(trained_ranker, tmp_path):
    from inference.ranker import check_ranker_model, occupancy_digest, shipped_ranker
    from sbi_grasp.nets.checkpoint import load_checkpoint, save_checkpoint

    trained = load_trained(None, model="packed_6dof")
    assert load_ranker(shipped_ranker()).occupancy_digest == occupancy_digest(trained.occupancy)
    check_ranker_model(load_ranker(trained_ranker), trained.occupancy)  # its own network
    ens, cfg, extra = load_checkpoint(trained_ranker, kind="RatioEnsemble")
    other = tmp_path / "other.pt"
    save_checkpoint(other, ens, cfg, extra={**extra, "occupancy_digest": "0" * 16})
    with pytest.raises(ValueError, match="another occupancy network"):
        load_planner(preset_file=_preset_file(tmp_path / "other.json", other))
    junk = tmp_path / "junk.pt"
    torch.save({"a": 1}, junk)
    res = CliRunner().invoke(main, ["evaluate", "--planner",
                                    str(_preset_file(tmp_path / "junk.json", junk))])
    assert res.exit_code == 1 and len(res.stderr.strip().splitlines()) == 1
    assert str(junk) in res.stderr


def test_a_min_score_declines_views_and_matches_the_cut_rounds(trained_ranker, tmp_path,
                                                              monkeypatch):
    """A preset with ranker_min_score gives the rounds that abstained_rounds cuts from a run
    of the same preset without it: the same attempts up to the first declined view, then the
    round ends. The rows record their whole preset."""
    from inference.ranker import abstained_rounds

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SBI_GRASP_OBJECTS", raising=False)

    def run(out, preset):
        res = CliRunner().invoke(main, ["evaluate", "--planner", str(preset), "--rounds", "3",
                                        "--n-objects", "3", "--out", str(out)])
        assert res.exit_code == 0, res.output
        summary = json.loads(out.read_text())
        key = f"packed_6dof:{preset.stem}"
        return summary, summary["results"][key]["seeds"][0]["rounds"], key

    summary, base, key = run(tmp_path / "base.json",
                             _preset_file(tmp_path / "base_p.json", trained_ranker))
    row = summary["planners"][key]
    assert row["preset"]["ranker"] == str(trained_ranker) and len(row["digest"]) == 12
    assert summary["results"][key]["preset"] == row["preset"]
    scores = sorted(a["info"]["top_score"] for r in base for a in r["attempts"])
    assert len(scores) >= 3
    threshold = float(np.median(scores))  # declines some views, not all
    _, cut, _ = run(tmp_path / "cut.json", _preset_file(tmp_path / "cut_p.json", trained_ranker,
                                                        ranker_min_score=threshold))
    expected = abstained_rounds(base, threshold)
    assert sum(r["n_attempts"] for r in expected) < sum(r["n_attempts"] for r in base)
    for got, want in zip(cut, expected, strict=True):
        assert got["stop"] == want["stop"]
        assert [a["grasp"] for a in got["attempts"]] == [a["grasp"] for a in want["attempts"]]
        assert [a["outcome"] for a in got["attempts"]] == [a["outcome"]
                                                           for a in want["attempts"]]
    assert all(a["info"]["top_score"] >= threshold for r in cut for a in r["attempts"])

    def first_unranked(r):  # below every score: only views with no passed candidate end it
        return next((i for i, a in enumerate(r["attempts"]) if a["info"]["ranked"] == 0),
                    len(r["attempts"]))

    assert [r["n_attempts"] for r in abstained_rounds(base, -np.inf)] == [
        first_unranked(r) for r in base]
    unranked = [{**base[0], "attempts": [{**a, "info": {}} for a in base[0]["attempts"]]}]
    with pytest.raises(ValueError, match="top_score"):
        abstained_rounds(unranked, threshold)
