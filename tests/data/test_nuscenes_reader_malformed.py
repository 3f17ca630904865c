"""Malformed nuScenes datasets: each is a UserError naming the table file, the record and the
field, with the bad value and what is valid (never a traceback, never read silently wrong)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from test_data_nuscenes import copy_of, edit_table

from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_reader import nuscenes_split, read_nuscenes
from sparsekit.errors import UserError


def refused(root: Path) -> UserError:
    """The UserError reading `root` raises."""
    with pytest.raises(UserError) as err:
        read_nuscenes(root, "v1.0-mini")
    return err.value


def set_first(field: str, value: Any):
    def change(rows: list[dict[str, Any]]) -> None:
        rows[0][field] = value

    return change


@pytest.mark.parametrize(
    ("table", "field", "value", "valid"),
    [
        ("sample_annotation", "rotation", [1e-320, 0.0, 0.0, 0.0], "non-zero quaternion"),
        ("ego_pose", "rotation", [1e200, 1e200, 0.0, 0.0], "non-zero quaternion"),
        ("sample_annotation", "velocity", [float("inf"), 0.0, 0.0], "finite or NaN"),
        ("sample_data", "is_key_frame", "false", "true or false"),
        ("sample_annotation", "visibility_token", [4], "a string"),
        # Beyond 2^53 microseconds, float64 seconds no longer tell the frames apart.
        ("sample", "timestamp", 1e308, "microseconds since 1970"),
        ("sample", "timestamp", -1, "from 0 to 2^53"),
    ],
)
def test_a_field_of_the_wrong_kind_is_named(exported, tmp_path, table, field, value, valid):
    root = copy_of(exported, tmp_path)
    edit_table(root, table, set_first(field, value))
    err = refused(root)
    assert err.file.endswith(f"{table}.json") and err.key.endswith(f".{field}")
    assert f"got {value!r}" in err.message and valid in err.message


def twin(change=None):
    """Append a copy of the first record (changed by `change`) to a table."""

    def edit(rows: list[dict[str, Any]]) -> None:
        copy = dict(rows[0])
        if change is not None:
            change(copy)
        rows.append(copy)

    return edit


@pytest.mark.parametrize(
    ("table", "change", "field"),
    [
        ("sample", None, "token"),
        ("ego_pose", lambda r: r.update(translation=[99.0, 0.0, 0.0]), "token"),
        ("sample_annotation", None, "token"),
        ("calibrated_sensor", None, "token"),
        ("scene", lambda r: r.update(token="another"), "name"),
    ],
)
def test_a_token_or_scene_name_used_twice_is_named(exported, tmp_path, table, change, field):
    root = copy_of(exported, tmp_path)
    edit_table(root, table, twin(change))
    err = refused(root)
    assert err.file.endswith(f"{table}.json") and err.key.endswith(f"].{field}")
    assert f"is also that of {table}[0]" in err.message


@pytest.mark.parametrize(
    ("table", "field", "value", "target"),
    [
        ("sample_data", "calibrated_sensor_token", "nope", "calibrated_sensor"),
        ("sample_data", "sample_token", "nope", "sample"),
        ("sample_annotation", "sample_token", "nope", "sample"),
        ("sample_annotation", "next", "nope", "sample_annotation"),
        ("sample_annotation", "attribute_tokens", ["nope"], "attribute"),
    ],
)
def test_a_dangling_token_is_named_with_its_record(exported, tmp_path, table, field, value, target):
    """Before, such a sample_data was skipped (the sample then lacked a camera, or was read
    without it) and such an annotation was dropped or read without the link."""
    root = copy_of(exported, tmp_path)
    edit_table(root, table, set_first(field, value))
    err = refused(root)
    assert err.file.endswith(f"{target}.json") and err.key.endswith(f".{field}")
    assert err.key.startswith(f"{table} ") and f"refers to {target} 'nope'" in err.message


def test_two_keyframes_of_one_camera_in_one_sample_are_named(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    edit_table(root, "sample_data", twin(lambda r: r.update(token="again")))
    err = refused(root)
    assert err.file.endswith("sample_data.json") and err.key == "sample_data again"
    assert "is a second CAM_FRONT keyframe of sample" in err.message


def strip(*fields: str):
    def edit(rows: list[dict[str, Any]]) -> None:
        for r in rows:
            for f in fields:
                r.pop(f)

    return edit


@pytest.mark.parametrize(
    ("change", "stripped", "field", "message"),
    [
        # 0 -> 2, skipping 1: 2's prev says 1; without prev, 1 names scene 0 yet is unreached.
        (lambda r: r[0].update(next=r[2]["token"]), (), ".prev", "prev is "),
        (lambda r: r[0].update(next=r[2]["token"]), ("prev",), ".scene_token", "never reaches"),
        # 0 and 1 both claim 2 as their next.
        (lambda r: r[0].update(next=r[1]["next"]), (), ".prev", "prev is "),
        # Scene 0's last runs on into scene 1.
        (lambda r: r[3].update(next=r[4]["token"]), ("prev",), ".scene_token", "is in the chain"),
        (lambda r: r[3].update(next=r[4]["token"]), ("prev", "scene_token"), "", "of scenes"),
        # Time runs backwards, or stands still, along the chain.
        (lambda r: r[1].update(timestamp=r[0]["timestamp"] - 1), (), ".timestamp", "not after"),
        (lambda r: r[2].update(timestamp=r[1]["timestamp"]), (), ".timestamp", "not after"),
    ],
)
def test_a_broken_sample_chain_is_named(exported, tmp_path, change, stripped, field, message):
    root = copy_of(exported, tmp_path)
    edit_table(root, "sample", change)  # scene 0: samples 0-3, scene 1: samples 4-7
    if stripped:
        edit_table(root, "sample", strip(*stripped))
    err = refused(root)
    assert err.file.endswith("sample.json") and err.key.startswith("sample ")
    assert err.key.endswith(field) and message in err.message


def test_a_scene_without_samples_is_named(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    edit_table(root, "scene", set_first("first_sample_token", ""))
    err = refused(root)
    assert err.file.endswith("scene.json") and err.key.endswith(".first_sample_token")
    assert "needs at least one sample" in err.message


@pytest.mark.parametrize(
    "matrix",
    [
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
        [[250.0, 0.0, 88.0], [0.0, 250.0, 32.0], [0.0, 0.0, 0.0]],
        [[-250.0, 0.0, 88.0], [0.0, 250.0, 32.0], [0.0, 0.0, 1.0]],
    ],
)
def test_a_singular_or_mirrored_intrinsic_is_named(exported, tmp_path, matrix):
    """Before, it was read, and `train` and `eval` ran on it without a word."""
    root = copy_of(exported, tmp_path)
    edit_table(root, "calibrated_sensor", set_first("camera_intrinsic", matrix))
    err = refused(root)
    assert err.file.endswith("calibrated_sensor.json") and err.key.startswith("calibrated_sensor ")
    assert f"camera_intrinsic {matrix!r} is not a camera matrix" in err.message


def config(root: Path, **splits: str) -> DataConfig:
    return DataConfig(source="nuscenes", nuscenes_root=str(root), **splits)


@pytest.mark.parametrize("split", ["train", "val"])
def test_splits_that_share_a_scene_are_refused(exported, split):
    """Before, the scene was trained and validated on alike."""
    train = "synthetic-train-0000,synthetic-train-0001"
    cfg = config(exported, train_split=train, val_split="synthetic-train-0001")
    with pytest.raises(UserError, match="'synthetic-train-0001' is in the train and the val"):
        nuscenes_split(cfg, split)


def test_a_split_left_without_scenes_is_named(exported):
    """Before, `train` named the synthetic world's data.train_scenes, and `eval` on a dataset
    without scenes printed NaN metrics and exited 0."""
    cfg = config(exported, val_split="synthetic-train-0000,synthetic-train-0001")
    with pytest.raises(UserError, match="the train split holds none of the 2 scenes") as err:
        nuscenes_split(cfg, "train")
    # The recipe's value is wrong, not the table: the CLI names the recipe file.
    assert err.value.key == "data.train_split" and err.value.file is None
    assert str(exported / "v1.0-mini" / "scene.json") in err.value.message


@pytest.mark.parametrize("split", ["train", "val"])
@pytest.mark.parametrize("side", ["train_split", "val_split"])
def test_a_misspelt_scene_in_either_list_is_named(exported, split, side):
    """Before, it was named as a `scene` of scene.json; a misspelt val name silently moved the
    scene into the train split."""
    cfg = config(exported, **{side: "synthetic-train-0000, synthetic-train-00O1"})
    with pytest.raises(UserError, match="'synthetic-train-00O1' is not a scene of ") as err:
        nuscenes_split(cfg, split)
    assert err.value.key == f"data.{side}" and err.value.file is None
    assert "'synthetic-train-0000'" in err.value.message  # the names that are valid


def test_a_dataset_without_scenes_is_named(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    for table in (root / "v1.0-mini").glob("*.json"):
        table.write_text("[]")
    with pytest.raises(UserError, match="holds no scene") as err:
        nuscenes_split(config(root), "val")
    assert err.value.file.endswith("scene.json")
