"""Planner presets: every shipped one loads and plans; bad ones are refused with one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from inference.models_store import SHIPPED, shipped_model_dir
from inference.pipeline import PASSED, load_planner, resolve_planner
from inference.presets import (
    DEFAULTS,
    PRESET_FORMAT,
    PresetError,
    heuristic_presets_path,
    read_presets,
)


def _shipped_presets():
    for model in (*SHIPPED, "heuristic"):
        path = heuristic_presets_path() if model == "heuristic" \
            else shipped_model_dir(model) / "planner.json"
        default, presets = read_presets(path)
        assert default in presets
        for name in presets:
            yield model, name


@pytest.mark.parametrize("model, name", list(_shipped_presets()))
def test_every_shipped_preset_loads_and_plans(model, name, packed_view):
    planner = load_planner(model, name)
    assert planner.name == f"{model}:{name}" and planner.preset.description
    res = planner.plan(packed_view, seed=1)
    n = len(res.candidates)
    assert n >= 1 and res.passed.shape == res.score.shape == res.reason.shape == (n,)
    if res.grasp is None:
        assert res.declined
    else:
        c = res.chosen
        np.testing.assert_array_equal(res.grasp, res.candidates[c])
        # the chosen one passed every check it met, unless none passed (the fallback)
        assert res.reason[c] == PASSED or not res.passed.any()
        if np.isfinite(res.score).any():
            assert res.score[c] == np.nanmax(res.score[res.passed])
    assert json.loads(res.preset_json)["proposer"] == planner.preset.proposer


def test_the_default_presets_are_the_measured_ones():
    default = resolve_planner("packed_6dof").preset
    assert default.name == "default" and default.ranker == "ranker.pt"
    assert default.width_check and default.empty_check and default.collision_check
    assert default.vertical_copies == 25
    pile = resolve_planner("packed_6dof", "pile").preset
    assert not pile.width_check and pile.ranker == default.ranker
    bare = resolve_planner("packed_6dof", "map").preset
    assert not (bare.collision_check or bare.empty_check or bare.width_check or bare.ranker)
    paper = resolve_planner("packed_6dof", "map-paper").preset
    assert (paper.map_proposal, paper.map_steps, paper.map_patience) == ("prior", 100, None)
    assert resolve_planner("heuristic").preset.proposer == "heuristic"


def test_the_digest_follows_the_configuration_not_the_words():
    a = resolve_planner("packed_6dof").preset
    same = type(a)(**{**a.to_dict(), "name": "x", "description": "other words"})
    other = type(a)(**{**a.to_dict(), "backoff": 0.02})
    assert a.digest() == same.digest() != other.digest()
    assert resolve_planner("packed_6dof").digest() != a.digest()  # the ranker's bytes count


def _file(tmp_path, body, name="mine.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"format": PRESET_FORMAT, **body}))
    return path


@pytest.mark.parametrize("body, message", [
    ({"extends": "default", "backof": 0.02}, "unknown key 'backof'"),
    ({"backoff": 0.5}, "key 'backoff': expected a number in [0, 0.1], got 0.5"),
    ({"backoff": "far"}, "key 'backoff': expected a number, got 'far'"),
    ({"collision_check": "yes"}, "key 'collision_check': expected true or false"),
    ({"proposer": "magic"}, "key 'proposer': expected one of map, sample"),
    ({"top_k": 2.5}, "key 'top_k': expected an integer"),
    ({"vertical_copies": 90}, "key 'vertical_copies': expected a number in [0, 90)"),
    ({"ranker_min_score": 1.0}, "the preset has no ranker"),
    ({"extends": "nothing"}, "key 'extends': no preset 'nothing' of the model"),
    ({"model": "heuristic", "proposer": "heuristic", "ranker": "ranker.pt"},
     "key 'ranker': reads the occupancy"),
    ({"model": "heuristic"}, "the proposer 'map' reads a trained model"),
    ({"extends": "default", "ranker": "missing.pt"}, "no ranker file"),
])
def test_bad_preset_files_are_refused_naming_the_key(tmp_path, body, message):
    path = _file(tmp_path, body)
    with pytest.raises(PresetError) as err:
        load_planner(preset_file=path)
    text = str(err.value)
    assert message in text and "\n" not in text
    assert str(path) in text or "ranker file" in message or "reads a trained" in message


def test_unreadable_preset_files_and_unknown_names_are_refused(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(PresetError, match="is not a readable JSON file"):
        load_planner(preset_file=bad)
    old = _file(tmp_path, {"backoff": 0.02}, "old.json")
    old.write_text(old.read_text().replace(PRESET_FORMAT, "sbi_grasp.planner/0"))
    with pytest.raises(PresetError, match="'format' must be"):
        load_planner(preset_file=old)
    with pytest.raises(PresetError, match=r"no preset 'nope' of packed_6dof \(presets: default"):
        load_planner("packed_6dof", "nope")
    with pytest.raises(PresetError, match="not both"):
        load_planner("packed_6dof", "map", preset_file=old)
    with pytest.raises(FileNotFoundError, match="no model 'nowhere'"):
        load_planner("nowhere")
    table = {"format": PRESET_FORMAT, "default": "a", "presets": {"a": {"extends": "a"}}}
    with pytest.raises(PresetError, match="extends itself"):
        read_presets(None, table)
    with pytest.raises(PresetError, match="the default preset 'b'"):
        read_presets(None, {**table, "default": "b", "presets": {"a": {}}})
    assert set(DEFAULTS) >= {"proposer", "collision_check", "ranker", "width_check"}


def test_a_preset_file_extends_the_models_presets(tmp_path, packed_view):
    path = _file(tmp_path, {"model": "packed_6dof", "name": "near", "extends": "default",
                            "backoff": 0.0, "width_check": False})
    planner = load_planner(preset_file=path)
    assert planner.name == "packed_6dof:near"
    assert planner.preset.ranker == "ranker.pt" and planner.preset.backoff == 0.0
    assert "width" not in planner.stages()
    res = planner.plan(packed_view, seed=0)
    assert (res.backoff[res.passed] == 0).all()  # nothing was moved


def test_a_run_directory_gets_the_generic_presets(smoke_run, packed_view):
    planner = load_planner(smoke_run)
    assert planner.preset.name == "default" and planner.preset.collision_check
    assert load_planner(smoke_run, "map").plan(packed_view, seed=0).grasp is not None


def test_the_command_line_names_a_bad_preset_in_one_line(tmp_path):
    from click.testing import CliRunner

    from sbi_grasp.cli import main

    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).uniform([0.12, 0.12, 0.07], [0.18, 0.16, 0.12],
                                                    (2048, 3)))
    for args, message in (
            (["--preset", "nope"], "no preset 'nope' of packed_6dof"),
            (["--planner-file", str(_file(tmp_path, {"backof": 1}))], "unknown key 'backof'")):
        res = CliRunner().invoke(main, ["plan", str(cloud), *args])
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 1 and len(lines) == 1 and lines[0].startswith("Error: ")
        assert message in lines[0]
    res = CliRunner().invoke(main, ["evaluate", "--planner", "packed_6dof:nope"])
    assert res.exit_code == 1 and "no preset 'nope'" in res.stderr
