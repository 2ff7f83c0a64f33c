"""Object splits: the committed held-out list, the train/heldout splits of a folder, and the
refusal to train on objects reserved for evaluation."""

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from sbi_grasp.cli import main
from sbi_grasp.data.generate import SimulationConfig, check_objects, simulate
from sbi_grasp.sim.assets import object_set
from sbi_grasp.sim.splits import (
    HELDOUT_FRACTION,
    HeldOutObjectError,
    check_trainable,
    choose_heldout,
    heldout_names,
    packed_test_names,
)

VGN = Path("/work/shared/assets/vgn")
needs_vgn = pytest.mark.skipif(not (VGN / "pile" / "train").is_dir(),
                               reason=f"VGN pile/train not available at {VGN}")
TINY = dict(scenes=1, grasps_per_scene=2, occupancy_uniform=8, occupancy_surface=8)


def _stems(folder: Path) -> set[str]:
    return {p.stem for p in folder.glob("*.urdf")}


def _box_object(folder: Path, name: str) -> None:
    """A 4 cm cube in VGN's layout (``name.urdf`` beside ``name_collision.obj``)."""
    folder.mkdir(parents=True, exist_ok=True)
    h = 0.02
    corners = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    obj = "".join(f"v {x} {y} {z}\n" for x, y, z in corners)
    obj += "".join(f"f {a} {b} {c}\nf {a} {c} {d}\n" for a, b, c, d in faces)
    (folder / f"{name}_collision.obj").write_text(obj)
    (folder / f"{name}.urdf").write_text(
        f'<robot name="{name}"><link name="base"><inertial><mass value="0.1"/>'
        '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
        f'<collision><geometry><mesh filename="{name}_collision.obj"/></geometry></collision>'
        '</link></robot>')


def test_committed_lists():
    held, test = heldout_names(), packed_test_names()
    assert len(held) == 38 and len(test) == 16
    assert not held & test


@needs_vgn
def test_heldout_list_is_the_seeded_draw_of_pile_objects_outside_packed_train():
    pile, packed_train = _stems(VGN / "pile" / "train"), _stems(VGN / "packed" / "train")
    held = heldout_names()
    assert held <= pile
    assert not held & packed_train
    assert not held & _stems(VGN / "packed" / "test")
    assert len(held) == round(HELDOUT_FRACTION * len(pile - packed_train))
    assert sorted(held) == choose_heldout(sorted(pile), packed_train)


@needs_vgn
def test_train_and_heldout_splits_of_pile_train_partition_it():
    pile = _stems(VGN / "pile" / "train")
    train = {o.name for o in object_set(VGN / "pile" / "train", "train").objects}
    held = {o.name for o in object_set(VGN / "pile", "heldout").objects}
    assert held == heldout_names()
    assert not train & held
    assert train | held == pile
    assert _stems(VGN / "packed" / "train") <= train
    check_trainable(train, "pile/train:train")  # the training split passes the guard


def test_heldout_split_keeps_only_listed_objects(tmp_path):
    listed = sorted(heldout_names())[:2]
    for name in [*listed, "my_cube"]:
        _box_object(tmp_path / "objs", name)
    assert {o.name for o in object_set(tmp_path / "objs", "heldout").objects} == set(listed)
    assert {o.name for o in object_set(tmp_path / "objs", "train").objects} == {"my_cube"}
    assert {o.name for o in object_set(tmp_path / "objs", "test").objects} == {*listed, "my_cube"}


def test_bad_splits():
    with pytest.raises(ValueError, match="unknown split 'val'"):
        object_set(None, "val")
    with pytest.raises(ValueError, match="no 'heldout' split"):
        object_set("pybullet_random", "heldout")
    with pytest.raises(ValueError, match="unknown split"):
        SimulationConfig(split="validation")


def test_heldout_split_of_a_folder_without_listed_objects_is_refused(tmp_path):
    _box_object(tmp_path, "my_cube")
    with pytest.raises(ValueError, match="none of the held-out objects"):
        object_set(tmp_path, "heldout")


def test_check_trainable_names_the_reserved_objects():
    held = sorted(heldout_names())[0]
    test = sorted(packed_test_names())[0]
    with pytest.raises(HeldOutObjectError, match=f"held-out objects \\({held}\\)"):
        check_trainable(["a", held], "mine")
    with pytest.raises(HeldOutObjectError, match=f"packed/test objects \\({test}\\)"):
        check_trainable([test, "b"], "mine")
    check_trainable(["a", "b"], "mine")


def test_training_on_packed_test_objects_is_refused_before_anything_is_written(tmp_path):
    name = sorted(packed_test_names())[0]
    _box_object(tmp_path / "objs", name)
    _box_object(tmp_path / "objs", "my_cube")
    config = SimulationConfig(objects=str(tmp_path / "objs"), split="train", **TINY)
    with pytest.raises(HeldOutObjectError, match=name):
        check_objects(config)
    with pytest.raises(HeldOutObjectError):
        simulate(config, tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "dataset.json").exists()
    # the same objects may be simulated for evaluation
    check_objects(SimulationConfig(objects=str(tmp_path / "objs"), split="test", **TINY))
    res = CliRunner().invoke(main, ["simulate", "--objects", str(tmp_path / "objs"),
                                    "--out", str(tmp_path / "cli"), "--scenes", "1"])
    assert res.exit_code != 0 and name in res.output and "reserved" in res.output


@needs_vgn
def test_vgn_packed_test_is_refused_as_training_data():
    with pytest.raises(HeldOutObjectError, match="16 packed/test objects"):
        check_objects(SimulationConfig(objects=str(VGN / "packed" / "test"), split="train"))


def test_simulated_heldout_dataset_records_its_split(tmp_path):
    """A dataset of the held-out split draws only listed objects and says so in dataset.json."""
    listed = sorted(heldout_names())[:2]
    for name in listed:
        _box_object(tmp_path / "objs", name)
    shutil.copytree(tmp_path / "objs", tmp_path / "copy")
    config = SimulationConfig(objects=str(tmp_path / "copy"), split="heldout",
                              n_objects=2, **TINY)
    root = simulate(config, tmp_path / "out", progress=False)
    manifest = json.loads((root / "dataset.json").read_text())
    assert manifest["config"]["split"] == "heldout"
    from sbi_grasp.data.generate import load_dataset

    latent = json.loads(load_dataset(root)["latent"][0])
    assert set(latent["object_names"]) <= set(listed) and latent["object_names"]


def test_evaluate_on_the_heldout_split_draws_only_listed_objects(tmp_path):
    listed = sorted(heldout_names())[:3]
    for name in [*listed, "my_cube"]:
        _box_object(tmp_path / "objs", name)
    out = tmp_path / "eval.json"
    res = CliRunner().invoke(main, ["evaluate", "--planner", "heuristic", "--rounds", "1",
                                    "--n-objects", "3", "--objects", str(tmp_path / "objs"),
                                    "--split", "heldout", "--out", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(out.read_text())
    assert summary["config"]["split"] == "heldout"
    placed = [o for s in summary["results"]["heuristic:default"]["seeds"] for r in s["rounds"]
              for o in r["objects"]]
    assert placed and set(placed) <= set(listed)


def test_train_refuses_packed_test_objects_before_writing_the_run(tmp_path):
    name = sorted(packed_test_names())[0]
    _box_object(tmp_path / "objs", name)
    run = tmp_path / "run"
    res = CliRunner().invoke(main, ["train", "--preset", "smoke", "--rounds", "1",
                                    "--objects", str(tmp_path / "objs"), "--run-dir", str(run)])
    assert res.exit_code != 0 and name in res.output and "reserved" in res.output
    assert not run.exists()
