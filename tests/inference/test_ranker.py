"""The ranking round: candidates labelled on training scenes (real planner, check and
simulator), a ranker trained on them, and the planner that reorders by it."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from inference.models_store import load_trained
from inference.planner import MapPlanner
from inference.ranker import (
    BACKED_OFF,
    FLAGGED,
    FREE,
    RankedCheckedPlanner,
    collect,
    load_ranker,
    load_views,
    train_ranker,
)
from sbi_grasp.cli import main
from sbi_grasp.collision import CollisionCheckedPlanner


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("ranker")
    collect(root / "data", objects="pybullet_random", scenario="packed", rounds=(0, 1),
            progress=False)
    return root


def _first_view_and_check(collected):
    """The first collected view's cloud, the shipped 6-DoF model and its checked MAP planner."""
    points = load_views(collected / "data")["points"][0]
    trained = load_trained(None, model="packed_6dof")
    check = CollisionCheckedPlanner(MapPlanner(trained.occupancy, trained.ratios, trained.model))
    return points, trained, check


def test_collect_labels_every_checked_candidate_and_resumes(collected):
    f = collected / "data" / "packed" / "round00000.npz"
    assert f.exists() and not list(f.parent.glob("*.tmp*"))
    views = load_views(collected / "data")
    n, k = views["success"].shape
    assert n >= 1 and k == 20 and views["points"].shape == (n, 2048, 3)
    assert views["grasps"].shape == (n, k, 7) and views["success"].dtype == bool
    # the check's order: free, then backed off, then flagged; every MAP candidate once
    assert (np.diff(views["status"], axis=1) >= 0).all()
    assert set(np.unique(views["status"])) <= {FREE, BACKED_OFF, FLAGGED}
    assert all(sorted(r) == list(range(k)) for r in views["rank"])
    assert np.allclose(np.linalg.norm(views["grasps"][..., 3:], axis=-1), 1.0, atol=1e-4)
    # failures carry a reason, successes the reason "success" (0)
    assert ((views["reason"] == 0) == views["success"]).all()
    # a finished round is not collected again
    mtime = os.path.getmtime(f)
    collect(collected / "data", objects="pybullet_random", scenario="packed", rounds=(0, 1),
            progress=False)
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
    ranker = load_ranker(path)
    trained = load_trained(None, model="packed_6dof")
    check = CollisionCheckedPlanner(MapPlanner(trained.occupancy, trained.ratios, trained.model))
    planner = RankedCheckedPlanner(check, ranker)
    aucs = []
    for i in range(len(z)):
        s = planner.scores(views["points"][i], views["grasps"][i])
        pos, neg = s[arrays["success"][i]], s[~arrays["success"][i]]
        aucs.append((pos[:, None] > neg[None]).mean())
    assert np.mean(aucs) > 0.7, aucs


def test_the_ranked_planner_puts_passed_candidates_first_by_score(collected):
    points, trained, check = _first_view_and_check(collected)
    # a ranker of the model's own last round stands in for a trained one: any ensemble orders
    planner = RankedCheckedPlanner(check, trained.ratios[-1])
    out = planner.plan(points, np.random.default_rng(3))
    checked = check.plan(points, np.random.default_rng(3))
    assert out.shape == checked.shape
    place = [int(np.flatnonzero((checked == g).all(1))[0]) for g in out]
    assert sorted(place) == list(range(len(checked)))  # a permutation of the check's list
    facts = check.last
    passed = (~facts["collides"] | np.isfinite(facts["backoff"]))[facts["order"]]
    n = int(passed.sum())
    assert passed[place[:n]].all() and not passed[place[n:]].any()
    assert place[n:] == sorted(place[n:])  # flagged ones keep the check's order
    near = planner.near(points, out[:n])
    s = planner.scores(points, out[:n]) - planner.clearance_weight * np.log1p(near)
    assert (np.diff(s) <= 1e-5).all()
    assert planner.last["rank_pick"] == place[0]
    assert planner.last["rank_near"] == near[0]
    assert planner.last["chosen"] in ("free", "backed_off", "flagged")
    # weight 0: the log ratio alone; a weight that swamps it: the clearest passed candidate first
    alone = RankedCheckedPlanner(check, trained.ratios[-1], clearance_weight=0.0)
    a = alone.plan(points, np.random.default_rng(3))
    assert (np.diff(alone.scores(points, a[:n])) <= 1e-5).all()
    clear = RankedCheckedPlanner(check, trained.ratios[-1], clearance_weight=1e6)
    c = clear.plan(points, np.random.default_rng(3))
    assert clear.near(points, c[:1])[0] == near.min()
    with pytest.raises(ValueError, match="clearance_margin"):
        RankedCheckedPlanner(check, trained.ratios[-1], clearance_margin=-0.01)
    with pytest.raises(ValueError, match="clearance_weight"):
        RankedCheckedPlanner(check, trained.ratios[-1], clearance_weight=float("nan"))


def test_a_ranker_of_another_occupancy_network_is_refused(collected, tmp_path):
    from sbi_grasp.nets.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "r.pt"
    train_ranker(collected / "data", path, members=1, epochs=1, progress=False)
    trained = load_trained(None, model="packed_6dof")
    check = CollisionCheckedPlanner(MapPlanner(trained.occupancy, trained.ratios, trained.model))
    assert load_ranker(path).occupancy_digest is not None
    RankedCheckedPlanner(check, path)  # its own network: accepted
    ens, cfg, extra = load_checkpoint(path, kind="RatioEnsemble")
    other = tmp_path / "other.pt"
    save_checkpoint(other, ens, cfg, extra={**extra, "occupancy_digest": "0" * 16})
    with pytest.raises(ValueError, match="another occupancy network"):
        RankedCheckedPlanner(check, other)


def test_the_shipped_ranker_reads_the_shipped_model():
    from inference.ranker import shipped_ranker

    trained = load_trained(None, model="packed_6dof")
    check = CollisionCheckedPlanner(MapPlanner(trained.occupancy, trained.ratios, trained.model))
    planner = RankedCheckedPlanner(check, shipped_ranker())
    assert planner.ranker.occupancy_digest is not None


def test_evaluate_ranker_rows_and_refusals(collected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SBI_GRASP_OBJECTS", raising=False)
    path = tmp_path / "r.pt"
    train_ranker(collected / "data", path, members=1, epochs=1, progress=False)

    def run(args):
        return CliRunner().invoke(main, ["evaluate", *args])

    res = run(["--planner", "map6", "--ranker", str(path)])
    assert res.exit_code == 2 and "--ranker is an option of --collision-check" in res.output
    res = run(["--planner", "heuristic", "--collision-check", "--ranker", str(path)])
    assert res.exit_code == 2 and "none is requested" in res.output
    junk = tmp_path / "junk.pt"
    torch.save({"a": 1}, junk)
    res = run(["--planner", "map6", "--collision-check", "--ranker", str(junk)])
    assert res.exit_code == 2 and "is not a ranking ensemble" in res.output
    res = run(["--planner", "map6", "--collision-check", "--ranker", str(tmp_path / "no.pt")])
    assert res.exit_code == 2 and "no ranker file" in res.output
    res = run(["--planner", "map6", "--collision-check", "--ranker-clearance", "0"])
    assert res.exit_code == 2 and "--ranker-clearance weighs a term of --ranker" in res.output
    out = tmp_path / "eval.json"
    res = run(["--planner", "map6", "--planner", "heuristic", "--collision-check",
               "--checked-only", "--ranker", str(path), "--rounds", "1", "--n-objects", "1",
               "--out", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(out.read_text())
    assert set(summary["results"]) == {"map6+cc+rank", "heuristic+cc"}
    assert summary["models"]["ranker"]["path"] == str(path.resolve())
    assert summary["models"]["ranker"]["clearance_weight"] == 0.3
    info = [a["info"] for r in summary["results"]["map6+cc+rank"]["seeds"][0]["rounds"]
            for a in r["attempts"]]
    assert info and all(isinstance(i["rank_pick"], int) for i in info)


def test_the_rows_a_ranker_adds():
    from sbi_grasp.cli import _evaluation_variants

    def keys(*flags):
        return [v.key for v in _evaluation_variants(("map6", "heuristic"), *flags)]

    assert keys(True, False, False, True, True) == [
        "map6", "map6+cc", "map6+cc+rank", "map6+cc+twin", "map6+cc+rank+twin", "heuristic",
        "heuristic+cc"]
    # the most checked rows: the ranker's (with and without the twin), else the twin's
    assert keys(True, False, True, True, True) == ["map6+cc+rank", "map6+cc+rank+twin",
                                                   "heuristic+cc"]
    assert keys(True, False, True, True, False) == ["map6+cc+twin", "heuristic+cc"]
    assert keys(True, False, True, False, True) == ["map6+cc+rank", "heuristic+cc"]
    ranked = _evaluation_variants(("map6",), True, False, True, True, True)
    assert [(v.rank, v.twin) for v in ranked] == [(True, False), (True, True)]


def test_a_min_score_declines_views_and_matches_the_cut_rounds(collected, tmp_path,
                                                              monkeypatch):
    """A run with --ranker-min-score gives the rounds that abstained_rounds cuts from a run
    without it: the same attempts up to the first declined view, then the round ends."""
    from inference.ranker import abstained_rounds

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("SBI_GRASP_OBJECTS", raising=False)
    path = tmp_path / "r.pt"
    train_ranker(collected / "data", path, members=1, epochs=1, progress=False)

    def run(out, *extra):
        res = CliRunner().invoke(main, ["evaluate", "--planner", "map6", "--collision-check",
                                        "--checked-only", "--ranker", str(path), "--rounds", "3",
                                        "--n-objects", "3", "--out", str(out), *extra])
        assert res.exit_code == 0, res.output
        summary = json.loads(out.read_text())
        return summary, summary["results"]["map6+cc+rank"]["seeds"][0]["rounds"]

    _, base = run(tmp_path / "base.json")
    scores = sorted(a["info"]["rank_score"] for r in base for a in r["attempts"])
    assert len(scores) >= 3
    threshold = float(np.median(scores))  # declines some views, not all
    summary, cut = run(tmp_path / "cut.json", "--ranker-min-score", str(threshold))
    assert summary["models"]["ranker"]["min_score"] == threshold
    expected = abstained_rounds(base, threshold)
    assert sum(r["n_attempts"] for r in expected) < sum(r["n_attempts"] for r in base)
    for got, want in zip(cut, expected, strict=True):
        assert got["stop"] == want["stop"]
        assert [a["grasp"] for a in got["attempts"]] == [a["grasp"] for a in want["attempts"]]
        assert [a["outcome"] for a in got["attempts"]] == [a["outcome"]
                                                           for a in want["attempts"]]
        assert (got["successes"], got["removed"]) == (want["successes"], want["removed"])
    assert all(a["info"]["rank_score"] >= threshold and not a["info"]["rank_abstained"]
               for r in cut for a in r["attempts"])
    # below every score: only views with no passed candidate are declined
    def first_unpassed(r):
        return next((i for i, a in enumerate(r["attempts"]) if a["info"]["rank_passed"] == 0),
                    len(r["attempts"]))

    assert [r["n_attempts"] for r in abstained_rounds(base, -np.inf)] == [
        first_unpassed(r) for r in base]
    unranked = [{**base[0], "attempts": [{**a, "info": {}} for a in base[0]["attempts"]]}]
    with pytest.raises(ValueError, match="rank_score"):
        abstained_rounds(unranked, threshold)
    res = CliRunner().invoke(main, ["evaluate", "--planner", "map6", "--collision-check",
                                    "--ranker-min-score", "1"])
    assert res.exit_code == 2 and "--ranker-min-score is a threshold on --ranker" in res.output


def test_a_min_score_above_every_score_declines_the_view(collected):
    points, trained, check = _first_view_and_check(collected)
    always = RankedCheckedPlanner(check, trained.ratios[-1])
    full = always.plan(points, np.random.default_rng(3))
    assert always.last["rank_abstained"] is False
    low = RankedCheckedPlanner(check, trained.ratios[-1], min_score=-1e9)
    kept = low.plan(points, np.random.default_rng(3))
    if always.last["rank_passed"]:  # a passed first choice scores above -1e9: kept as it is
        np.testing.assert_array_equal(kept, full)
    high = RankedCheckedPlanner(check, trained.ratios[-1], min_score=1e9)
    out = high.plan(points, np.random.default_rng(3))
    assert out.shape == (0, 7) and high.last["rank_abstained"] is True
    assert high.last["rank_score"] == pytest.approx(always.last["rank_score"])
    with pytest.raises(ValueError, match="min_score"):
        RankedCheckedPlanner(check, trained.ratios[-1], min_score=float("nan"))


def test_vertical_copies_join_the_candidates_the_ranker_orders(collected):
    from sbi_grasp.geometry import vertical_copies

    points, trained, _ = _first_view_and_check(collected)
    plain = MapPlanner(trained.occupancy, trained.ratios, trained.model)
    copied = MapPlanner(trained.occupancy, trained.ratios, trained.model, vertical_copies=60)
    a = plain.plan(points, np.random.default_rng(5))
    b = copied.plan(points, np.random.default_rng(5))
    copies, _ = vertical_copies(a, np.radians(60))
    assert len(copies) > 0  # the MAP candidates of a packed scene come from above
    np.testing.assert_allclose(b, np.concatenate([a, copies]), atol=1e-6)
    assert copied.last["vertical_copies"] == len(copies)
    ranked = RankedCheckedPlanner(CollisionCheckedPlanner(copied), trained.ratios[-1])
    out = ranked.plan(points, np.random.default_rng(5))
    assert len(out) == len(b)  # the ranker orders candidates and copies together
    with pytest.raises(ValueError, match="vertical_copies"):
        MapPlanner(trained.occupancy, trained.ratios, trained.model, vertical_copies=90)
    res = CliRunner().invoke(main, ["evaluate", "--planner", "map6", "--collision-check",
                                    "--vertical-copies", "25"])
    assert res.exit_code == 2 and "--vertical-copies adds candidates for --ranker" in res.output
    res = CliRunner().invoke(main, ["evaluate", "--planner", "sample6", "--collision-check",
                                    "--ranker", "shipped", "--vertical-copies", "25"])
    assert res.exit_code == 2 and "not to sample6" in res.output


def test_the_ranked_planner_leaves_empty_candidates_out_of_the_passed(collected):
    from sbi_grasp.collision import closing_counts
    from sbi_grasp.geometry import TOP_DOWN

    points, trained, _ = _first_view_and_check(collected)
    inner = MapPlanner(trained.occupancy, trained.ratios, trained.model)
    air = np.array([[x, 0.15, 0.28, *TOP_DOWN] for x in (0.1, 0.15, 0.2)])  # free, empty

    class _PlusAir:
        """The MAP planner's candidates, then three top-down grasps in free air."""

        name, occupancy = "map6 + air", inner.occupancy

        def plan(self, p, rng):
            return np.concatenate([inner.plan(p, rng), air])

        def encoded(self, p):
            return inner.encoded(p)

    check = CollisionCheckedPlanner(_PlusAir(), empty_points=1)
    planner = RankedCheckedPlanner(check, trained.ratios[-1])
    out = planner.plan(points, np.random.default_rng(3))
    assert check.last["empty"][-3:].all() and not check.last["collides"][-3:].any()
    n = planner.last["rank_passed"]
    assert n == check.last["passed"] >= 1
    assert closing_counts(points, out[:n]).min() >= 1  # no empty one among the ranked
    assert all((out[n:] == a).all(1).any() for a in air)  # the free-air ones after them
    assert planner.last["chosen"] != "empty"
