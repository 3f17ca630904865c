"""The nuScenes export against the devkit's schema (docs/schema_nuscenes.md) and against what
the devkit reads when it loads, indexes and evaluates a dataset (nuscenes.py, eval loaders)."""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import pytest

from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_format import TABLES, export_nuscenes
from sparsekit.data.nuscenes_splits import _warn_fallback_split, split_scene_names
from sparsekit.data.scene import SceneRecord
from sparsekit.data.synthetic import synthetic_split

Tables = dict[str, list[dict[str, Any]]]


def _text(v: Any) -> bool:
    return isinstance(v, str)


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _floats(n: int) -> Callable[[Any], bool]:
    return lambda v: (
        isinstance(v, list)
        and len(v) == n
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    )


def _texts(v: Any) -> bool:
    return isinstance(v, list) and all(map(_text, v))


def _intrinsic(v: Any) -> bool:
    return v == [] or (isinstance(v, list) and len(v) == 3 and all(map(_floats(3), v)))


# Every field the schema lists, with the JSON type it names.
SCHEMA: dict[str, dict[str, Callable[[Any], bool]]] = {
    "attribute": {"token": _text, "name": _text, "description": _text},
    "calibrated_sensor": {
        "token": _text,
        "sensor_token": _text,
        "translation": _floats(3),
        "rotation": _floats(4),
        "camera_intrinsic": _intrinsic,
    },
    "category": {"token": _text, "name": _text, "description": _text, "index": _int},
    "ego_pose": {
        "token": _text,
        "translation": _floats(3),
        "rotation": _floats(4),
        "timestamp": _int,
    },
    "instance": {
        "token": _text,
        "category_token": _text,
        "nbr_annotations": _int,
        "first_annotation_token": _text,
        "last_annotation_token": _text,
    },
    "log": {
        "token": _text,
        "logfile": _text,
        "vehicle": _text,
        "date_captured": _text,
        "location": _text,
    },
    "map": {"token": _text, "log_tokens": _texts, "category": _text, "filename": _text},
    "sample": {
        "token": _text,
        "timestamp": _int,
        "scene_token": _text,
        "next": _text,
        "prev": _text,
    },
    "sample_annotation": {
        "token": _text,
        "sample_token": _text,
        "instance_token": _text,
        "attribute_tokens": _texts,
        "visibility_token": _text,
        "translation": _floats(3),
        "size": _floats(3),
        "rotation": _floats(4),
        "num_lidar_pts": _int,
        "num_radar_pts": _int,
        "next": _text,
        "prev": _text,
    },
    "sample_data": {
        "token": _text,
        "sample_token": _text,
        "ego_pose_token": _text,
        "calibrated_sensor_token": _text,
        "filename": _text,
        "fileformat": _text,
        "width": _int,
        "height": _int,
        "timestamp": _int,
        "is_key_frame": lambda v: isinstance(v, bool),
        "next": _text,
        "prev": _text,
    },
    "scene": {
        "token": _text,
        "name": _text,
        "description": _text,
        "log_token": _text,
        "nbr_samples": _int,
        "first_sample_token": _text,
        "last_sample_token": _text,
    },
    "sensor": {
        "token": _text,
        "channel": _text,
        "modality": lambda v: v in ("camera", "lidar", "radar"),
    },
    "visibility": {"token": _text, "level": _text, "description": _text},
}


@pytest.fixture(scope="module")
def scenes(tiny_config: DataConfig, tiny_train: list[SceneRecord]) -> list[SceneRecord]:
    return tiny_train + synthetic_split(tiny_config, "val", workers=1)


@pytest.fixture(scope="module")
def root(scenes: list[SceneRecord], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nusc-audit")
    export_nuscenes(scenes, out, "v1.0-mini")
    return out


@pytest.fixture(scope="module")
def tables(root: Path) -> Tables:
    return {name: json.loads((root / "v1.0-mini" / f"{name}.json").read_text()) for name in TABLES}


def by_token(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {r["token"]: r for r in rows}


def channel_of(tables: Tables) -> dict[str, str]:
    """calibrated_sensor token -> sensor channel."""
    sensors = by_token(tables["sensor"])
    return {
        cs["token"]: sensors[cs["sensor_token"]]["channel"] for cs in tables["calibrated_sensor"]
    }


def chain(rows: dict[str, dict[str, Any]], first: str) -> list[dict[str, Any]]:
    """Records from `first` along `next`, checking each `prev` points back."""
    out, token, prev = [], first, ""
    while token:
        record = rows[token]
        assert record["prev"] == prev
        out.append(record)
        prev, token = token, record["next"]
    return out


def test_the_thirteen_tables_are_lists_of_records_with_unique_tokens(tables):
    assert sorted(tables) == sorted(SCHEMA)
    for name, rows in tables.items():
        assert rows, name
        assert len({r["token"] for r in rows}) == len(rows), name


@pytest.mark.parametrize("table", sorted(SCHEMA))
def test_every_schema_field_is_present_with_its_json_type(tables, table):
    for record in tables[table]:
        for field, valid in SCHEMA[table].items():
            assert field in record, f"{table}.{field}"
            assert valid(record[field]), f"{table}.{field} = {record[field]!r}"


def test_cameras_carry_a_3x3_intrinsic_and_the_lidar_an_empty_one(tables):
    channels = channel_of(tables)
    modality = {s["channel"]: s["modality"] for s in tables["sensor"]}
    for cs in tables["calibrated_sensor"]:
        is_camera = modality[channels[cs["token"]]] == "camera"
        assert (len(cs["camera_intrinsic"]) == 3) == is_camera
        assert (cs["camera_intrinsic"] == []) == (not is_camera)


def test_every_sample_has_a_lidar_top_keyframe_with_the_sample_ego_pose(tables):
    """The detection eval's add_center_dist reads sample['data']['LIDAR_TOP']'s ego pose."""
    channels = channel_of(tables)
    poses = by_token(tables["ego_pose"])
    lidar = {
        sd["sample_token"]: sd
        for sd in tables["sample_data"]
        if channels[sd["calibrated_sensor_token"]] == "LIDAR_TOP"
    }
    assert set(lidar) == {s["token"] for s in tables["sample"]}
    for sd in tables["sample_data"]:
        pose = poses[sd["ego_pose_token"]]
        assert pose["timestamp"] == sd["timestamp"]
        assert (
            pose["translation"] == poses[lidar[sd["sample_token"]]["ego_pose_token"]]["translation"]
        )
    assert {sd["fileformat"] for sd in lidar.values()} == {"pcd"}
    assert {(sd["width"], sd["height"]) for sd in lidar.values()} == {(0, 0)}


def test_files_exist_and_images_have_the_declared_size(root, tables):
    for sd in tables["sample_data"]:
        path = root / sd["filename"]
        assert path.is_file(), sd["filename"]
        if sd["fileformat"] == "jpg":
            assert cv2.imread(str(path)).shape[:2] == (sd["height"], sd["width"])


def test_sample_and_sample_data_chains_run_through_each_scene(tables):
    samples = by_token(tables["sample"])
    channels = channel_of(tables)
    for scene in tables["scene"]:
        run = chain(samples, scene["first_sample_token"])
        assert run[-1]["token"] == scene["last_sample_token"]
        assert len(run) == scene["nbr_samples"]
        assert {s["scene_token"] for s in run} == {scene["token"]}
        assert [s["timestamp"] for s in run] == sorted(s["timestamp"] for s in run)
    data = by_token(tables["sample_data"])
    firsts = [sd for sd in tables["sample_data"] if sd["prev"] == ""]
    assert len(firsts) == len(tables["scene"]) * len(tables["sensor"])
    seen = 0
    for first in firsts:
        run = chain(data, first["token"])
        assert len({channels[sd["calibrated_sensor_token"]] for sd in run}) == 1
        assert len({samples[sd["sample_token"]]["scene_token"] for sd in run}) == 1
        seen += len(run)
    assert seen == len(tables["sample_data"])


def test_instances_count_and_bound_their_annotation_chains(tables):
    anns = by_token(tables["sample_annotation"])
    covered = 0
    for inst in tables["instance"]:
        run = chain(anns, inst["first_annotation_token"])
        assert run[-1]["token"] == inst["last_annotation_token"]
        assert len(run) == inst["nbr_annotations"]
        assert {a["instance_token"] for a in run} == {inst["token"]}
        covered += len(run)
    assert covered == len(anns)


def test_annotation_foreign_keys_exist(tables):
    attributes = by_token(tables["attribute"])
    visibility = by_token(tables["visibility"])
    samples = by_token(tables["sample"])
    instances = by_token(tables["instance"])
    categories = by_token(tables["category"])
    for ann in tables["sample_annotation"]:
        assert ann["sample_token"] in samples
        assert categories[instances[ann["instance_token"]]["category_token"]]
        assert all(a in attributes for a in ann["attribute_tokens"])
        assert len(ann["attribute_tokens"]) <= 1  # load_gt rejects more than one
        # The schema's "not annotated" empty token, or a level of the visibility table.
        assert ann["visibility_token"] == "" or ann["visibility_token"] in visibility
    assert sorted(visibility) == ["1", "2", "3", "4"]


def test_a_devkit_style_reverse_index_builds_and_resolves_sample_data(tables):
    """What NuScenes.__make_reverse_index__, get_sample_data, box_velocity and list_scenes
    look up, re-derived: every lookup must find its record."""
    index = {name: by_token(rows) for name, rows in tables.items()}
    for ann in tables["sample_annotation"]:
        inst = index["instance"][ann["instance_token"]]
        ann["category_name"] = index["category"][inst["category_token"]]["name"]
    for sd in tables["sample_data"]:
        cs = index["calibrated_sensor"][sd["calibrated_sensor_token"]]
        sensor = index["sensor"][cs["sensor_token"]]
        sd["sensor_modality"], sd["channel"] = sensor["modality"], sensor["channel"]
    for sample in tables["sample"]:
        sample["data"], sample["anns"] = {}, []
    for sd in tables["sample_data"]:
        if sd["is_key_frame"]:
            index["sample"][sd["sample_token"]]["data"][sd["channel"]] = sd["token"]
    for ann in tables["sample_annotation"]:
        index["sample"][ann["sample_token"]]["anns"].append(ann["token"])
    assert "log_tokens" in tables["map"][0]
    map_of = {log: m["token"] for m in tables["map"] for log in m["log_tokens"]}
    assert {log["token"] for log in tables["log"]} <= set(map_of)

    for sample in tables["sample"]:
        assert set(sample["data"]) == {s["channel"] for s in tables["sensor"]}
        for sd_token in sample["data"].values():
            sd = index["sample_data"][sd_token]
            assert sd["ego_pose_token"] in index["ego_pose"]
            if sd["sensor_modality"] == "camera":
                cs = index["calibrated_sensor"][sd["calibrated_sensor_token"]]
                assert len(cs["camera_intrinsic"]) == 3 and sd["width"] > 0 and sd["height"] > 0
    for ann in tables["sample_annotation"]:
        for neighbour in (ann["prev"], ann["next"]):
            if neighbour:
                assert index["sample"][index["sample_annotation"][neighbour]["sample_token"]]
    for scene in tables["scene"]:
        assert index["log"][scene["log_token"]]["location"]
        assert index["sample"][scene["last_sample_token"]]["next"] == ""


def test_categories_are_the_official_ones_with_their_official_index(tables):
    index = {c["name"]: c["index"] for c in tables["category"]}
    assert len(index) == 23
    # nuScenes(-lidarseg) numbering: 0 is `noise`, then the categories alphabetically.
    assert index["animal"] == 1
    assert index["human.pedestrian.adult"] == 2
    assert index["movable_object.barrier"] == 9
    assert index["vehicle.bicycle"] == 14
    assert index["vehicle.car"] == 17
    assert index["vehicle.truck"] == 23
    assert sorted(index.values()) == list(range(1, 24))


def test_the_map_names_a_mask_image_that_exists(root, tables):
    """NuScenes() opens each map record's `filename` under the dataroot as a mask image."""
    (record,) = tables["map"]
    mask = cv2.imread(str(root / record["filename"]), cv2.IMREAD_GRAYSCALE)
    assert record["filename"].startswith("maps/") and mask is not None and mask.max() == 0


def test_each_log_is_dated_the_day_its_scene_starts(tables):
    logs = by_token(tables["log"])
    samples = by_token(tables["sample"])
    for scene in tables["scene"]:
        start = samples[scene["first_sample_token"]]["timestamp"] / 1e6
        day = datetime.fromtimestamp(start, UTC).date().isoformat()
        assert logs[scene["log_token"]]["date_captured"] == day
    assert len({log["date_captured"] for log in tables["log"]}) == 2  # train and val differ


def test_the_split_is_written_as_devkit_custom_splits_our_reader_agrees_with(
    root, scenes, tiny_config
):
    splits = json.loads((root / "v1.0-mini" / "splits.json").read_text())
    train = [s.name for s in scenes if s.name.startswith("synthetic-train-")]
    assert splits == {"synthetic_train": train, "synthetic_val": ["synthetic-val-0000"]}
    names = [s.name for s in scenes]
    assert split_scene_names(names, tiny_config, "train") == splits["synthetic_train"]
    assert split_scene_names(names, tiny_config, "val") == splits["synthetic_val"]


def test_real_v1_0_mini_splits_into_the_devkits_mini_train_and_mini_val(tiny_config):
    mini = ["scene-0061", "scene-0103", "scene-0655", "scene-0553", "scene-0757"]
    mini += ["scene-0796", "scene-0916", "scene-1077", "scene-1094", "scene-1100"]
    assert split_scene_names(mini, tiny_config, "val") == ["scene-0103", "scene-0916"]
    assert split_scene_names(mini, tiny_config, "train") == [
        n for n in mini if n not in ("scene-0103", "scene-0916")
    ]


def test_other_real_scene_sets_hold_out_their_last_fifth_by_name_with_a_warning(tiny_config):
    # Scenes 1, 2 and 4-11 are all in the devkit's train split: none is an official val scene.
    names = [f"scene-{n:04d}" for n in (1, 2, 4, 5, 6, 7, 8, 9, 10, 11)]
    _warn_fallback_split.cache_clear()
    with pytest.warns(UserWarning, match="none of them is in nuScenes' official val split"):
        assert split_scene_names(names, tiny_config, "val") == ["scene-0010", "scene-0011"]


def test_the_guessed_split_is_told_once_not_for_each_split(tiny_config):
    """A run reads the train split and the val split: before, each said the same."""
    names = [f"scene-{n:04d}" for n in (1, 2, 4, 5, 6, 7, 8, 9, 10, 11)]
    _warn_fallback_split.cache_clear()
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        split_scene_names(names, tiny_config, "train")
        split_scene_names(names, tiny_config, "val")
    assert [str(w.message).split(": ", 1)[1][:30] for w in seen] == [
        "data.val_split is empty: valid"
    ]


def test_the_official_val_scenes_among_them_validate_without_the_devkit(tiny_config):
    """Before, without nuscenes-devkit installed (it is not a dependency), v1.0-trainval
    validated on its last fifth of scenes by name. Scene 3 is in the devkit's `val`; 1, 2
    and 4-10 are in its `train`. (v1.0-mini keeps its own `mini_val`, above, though two of
    its `mini_train` scenes, 553 and 796, are in `val`.)"""
    names = [f"scene-{n:04d}" for n in range(1, 11)]
    assert split_scene_names(names, tiny_config, "val") == ["scene-0003"]
    assert split_scene_names(names, tiny_config, "train") == [n for n in names if n != "scene-0003"]
