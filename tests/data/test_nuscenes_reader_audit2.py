"""The nuScenes reader against what real nuScenes data looks like and what nuscenes-devkit does
with it, on hand-edited copies of the synthetic export.

The rules, restated from the devkit (python-sdk/nuscenes/nuscenes.py, utils/splits.py,
eval/common/loaders.py); no sparsekit code computes an expectation:
- `NuScenes.__make_reverse_index__`: a sample's `data[channel]` is its sample_data of that
  channel with `is_key_frame` true (sweeps under `sweeps/`, non-keyframes, carry a
  sample_token too); radar keyframes are channels of their own. Its `anns` are its annotations
  in the order of sample_annotation.json; a scene's samples are the chain of `next` links from
  its `first_sample_token`, whatever the order of the tables' records (nuScenes' own tables
  are not in time order).
- `box_velocity`: NaN for an annotation without prev and next; a one-sided difference
  `(next - this) / (1e-6 * t_next - 1e-6 * t_this)` within 1.5 s otherwise.
- `add_center_dist` and `get_sample_data` work in the ego frame of the LIDAR_TOP keyframe's
  ego pose (w-first quaternion, sensor-to-ego calibration): where the lidar is mounted, and
  how it is turned, does not move a box.
- `splits.py`: v1.0-mini's `mini_train` holds scene-0061, 0553, 0655, 0757, 0796, 1077, 1094
  and 1100; its `mini_val` scene-0103 and 0916; of them, 0103, 0553, 0796 and 0916 are in
  v1.0-trainval's `val`, which holds 150 scenes from scene-0003 to scene-1073.
- A split setting is a comma-separated list of scene names: "scene-0103, scene-0916" names
  the same two scenes as "scene-0103,scene-0916".
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from malformed import TINY, one_error_line
from nuscenes_reference import rotation_of

from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_reader import nuscenes_split, read_nuscenes
from sparsekit.data.nuscenes_splits import VAL_SCENES, official_val_scenes, split_scene_names

VERSION = "v1.0-mini"
MINI_TRAIN = ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796"]
MINI_TRAIN += ["scene-1077", "scene-1094", "scene-1100"]
MINI_VAL = ["scene-0103", "scene-0916"]
# v1.0-mini's scenes as its scene.json lists them (not in name order).
MINI = ["scene-0061", "scene-0103", "scene-0655", "scene-0553", "scene-0757"]
MINI += ["scene-0796", "scene-0916", "scene-1077", "scene-1094", "scene-1100"]
# The categories nuScenes-lidarseg added to category.json; no instance has one.
LIDARSEG_ONLY = ["noise", "flat.driveable_surface", "flat.other", "flat.sidewalk"]
LIDARSEG_ONLY += ["flat.terrain", "static.manmade", "static.other", "static.vegetation"]
LIDARSEG_ONLY += ["vehicle.ego"]
CAMERAS = ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"]
CAMERAS += ["CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def copy(exported: Path, tmp_path: Path) -> Path:
    root = tmp_path / "nusc"
    shutil.copytree(exported, root)
    return root


def load(root: Path, table: str) -> list[dict[str, Any]]:
    return json.loads((root / VERSION / f"{table}.json").read_text())


def save(root: Path, table: str, rows: list[dict[str, Any]]) -> None:
    (root / VERSION / f"{table}.json").write_text(json.dumps(rows))


def channels(root: Path) -> dict[str, str]:
    """calibrated_sensor token -> its sensor's channel."""
    sensor = {s["token"]: s["channel"] for s in load(root, "sensor")}
    return {c["token"]: sensor[c["sensor_token"]] for c in load(root, "calibrated_sensor")}


def keyframes(root: Path) -> dict[tuple[str, str], dict[str, Any]]:
    """(sample token, channel) -> its keyframe sample_data, as the reverse index makes it."""
    channel = channels(root)
    return {
        (sd["sample_token"], channel[sd["calibrated_sensor_token"]]): sd
        for sd in load(root, "sample_data")
        if sd["is_key_frame"]
    }


def chain(root: Path, scene: dict[str, Any]) -> list[str]:
    """A scene's sample tokens along the next links from its first sample."""
    by_token = {s["token"]: s for s in load(root, "sample")}
    tokens, token = [], scene["first_sample_token"]
    while token:
        tokens.append(token)
        token = by_token[token]["next"]
    return tokens


def config(root: Path, **splits: str) -> DataConfig:
    return DataConfig(source="nuscenes", nuscenes_root=str(root), **splits)


# --- splits -------------------------------------------------------------------------------


def test_a_val_split_written_with_blanks_after_its_commas_trains_on_the_other_scenes(exported):
    """Before, the train split took the val split's names unstripped: "scene-0103, scene-0916"
    left scene-0916 training too, and reading the train split refused the recipe ("scene
    'scene-0916' is in the train and the val split")."""
    cfg = config(exported, val_split="scene-0103, scene-0916")
    assert split_scene_names(MINI, cfg, "val") == MINI_VAL
    assert split_scene_names(MINI, cfg, "train") == [n for n in MINI if n in MINI_TRAIN]
    cfg = config(exported, val_split="synthetic-train-0001 ,")
    assert [s.name for s in nuscenes_split(cfg, "train")] == ["synthetic-train-0000"]
    assert [s.name for s in nuscenes_split(cfg, "val")] == ["synthetic-train-0001"]


def test_the_command_line_reads_both_splits_of_a_blank_padded_val_split(cli, exported):
    """Before: exit 2, "error: RECIPE: data.train_split: scene 'synthetic-train-0001' is in the
    train and the val split (1 shared)"."""
    code, out, err = cli(
        "data",
        "prepare",
        str(TINY),
        "--set",
        "data.source=nuscenes",
        "--set",
        f"data.nuscenes_root={exported}",
        "--set",
        "data.val_split=synthetic-train-0001 ,",
    )
    assert code == 0, err
    assert "train: 1 scenes, 4 frames" in out and "val: 1 scenes, 4 frames" in out


def test_a_val_split_of_only_blanks_and_commas_lists_no_scene(exported):
    """It is unset: v1.0-mini validates on the devkit's mini_val. Before, it counted as set and
    empty: every scene trained, and the val split held none."""
    cfg = config(exported, val_split=" , ")
    assert split_scene_names(MINI, cfg, "val") == MINI_VAL
    assert split_scene_names(MINI, cfg, "train") == [n for n in MINI if n in MINI_TRAIN]


def test_v1_0_trainval_scenes_validate_on_the_devkits_val_in_its_order():
    """mini_val is only for v1.0-mini's ten scenes: with one more scene (0001, in the devkit's
    train) the set is not the mini, and its official val scenes are those of `val`."""
    assert len(VAL_SCENES) == len(set(VAL_SCENES)) == 150
    assert (VAL_SCENES[0], VAL_SCENES[-1]) == ("scene-0003", "scene-1073")
    names = ["scene-0001", *reversed(MINI)]
    assert official_val_scenes(names) == ["scene-0103", "scene-0553", "scene-0796", "scene-0916"]
    assert official_val_scenes(MINI) == MINI_VAL


# --- keyframes, chains and frames ---------------------------------------------------------


def test_sweeps_and_radar_keyframes_are_not_read_as_camera_keyframes(exported, tmp_path):
    """Each camera sample_data gets a non-keyframe sweep of the same sample listed before it
    (its image under sweeps/, its ego pose 5 m off), and each sample a RADAR_FRONT keyframe
    whose calibration has no intrinsic: the images and geometry are the keyframes' still."""
    root = copy(exported, tmp_path)
    before = read_nuscenes(root, VERSION)
    frames = keyframes(root)
    channel = channels(root)
    rows, poses = load(root, "sample_data"), load(root, "ego_pose")
    pose_of = {p["token"]: p for p in poses}
    sweeps = []
    for sd in rows:
        if not channel[sd["calibrated_sensor_token"]].startswith("CAM_"):
            continue
        sweep = dict(sd, token=sd["token"] + "-sweep", is_key_frame=False)
        sweep["ego_pose_token"] = sweep["token"]
        sweep["filename"] = sd["filename"].replace("samples/", "sweeps/", 1)
        sweep["timestamp"] = sd["timestamp"] - 41_667
        (root / sweep["filename"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(root / sd["filename"], root / sweep["filename"])
        sweeps.append(sweep)
        pose = dict(pose_of[sd["ego_pose_token"]], token=sweep["token"])
        pose["translation"] = [v + 5.0 for v in pose["translation"][:2]] + [0.0]
        poses.append(pose)
    sensors = load(root, "sensor") + [{"token": "radar", "channel": "RADAR_FRONT"}]
    calibration = load(root, "calibrated_sensor")
    calibration.append(
        {
            "token": "radar-front",
            "sensor_token": "radar",
            "translation": [3.41, 0.0, 0.5],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        }
    )
    radar = []
    for sample in load(root, "sample"):
        token = "radar-" + sample["token"]
        radar.append(
            {
                "token": token,
                "sample_token": sample["token"],
                "ego_pose_token": token,
                "calibrated_sensor_token": "radar-front",
                "filename": f"samples/RADAR_FRONT/{token}.pcd",
                "fileformat": "pcd",
                "width": 0,
                "height": 0,
                "timestamp": sample["timestamp"],
                "is_key_frame": True,
            }
        )
        poses.append({"token": token, "translation": [0.0, 0.0, 0.0], "rotation": [1, 0, 0, 0]})
    save(root, "sample_data", sweeps + rows + radar)
    save(root, "ego_pose", poses)
    save(root, "sensor", sensors)
    save(root, "calibrated_sensor", calibration)
    after = read_nuscenes(root, VERSION)
    for old, new in zip(before, after, strict=True):
        assert new.camera_names == tuple(CAMERAS)
        want = [
            [str(root / frames[(s, cam)]["filename"]) for cam in CAMERAS] for s in new.sample_tokens
        ]
        assert new.image_paths == want
        np.testing.assert_array_equal(new.extrinsics, old.extrinsics)
        np.testing.assert_array_equal(new.ego_pose, old.ego_pose)
        for f in range(len(new)):
            np.testing.assert_array_equal(new.boxes[f], old.boxes[f])


def test_tables_in_any_record_order_read_along_the_chains(exported, tmp_path):
    """The tables shuffled (sample_annotation.json reversed), and category.json with the
    categories nuScenes-lidarseg added: the scenes come in scene.json's order, each along its
    next links, each sample's boxes in the order of sample_annotation.json."""
    root = copy(exported, tmp_path)
    before = read_nuscenes(root, VERSION)
    box_of = {
        token: s.boxes[f][k]
        for s in before
        for f, tokens in enumerate(s.annotation_tokens)
        for k, token in enumerate(tokens)
    }
    rng = random.Random(3)
    for table in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor"):
        rows = load(root, table)
        rng.shuffle(rows)
        save(root, table, rows)
    save(root, "sample_annotation", load(root, "sample_annotation")[::-1])
    save(root, "instance", load(root, "instance")[::-1])
    extra = [{"token": f"seg-{n}", "name": n, "description": n} for n in LIDARSEG_ONLY]
    save(root, "category", extra[:1] + load(root, "category") + extra[1:])
    scenes = load(root, "scene")
    after = read_nuscenes(root, VERSION)
    assert [s.name for s in after] == [s["name"] for s in scenes]
    annotations = load(root, "sample_annotation")
    time_of = {s["token"]: s["timestamp"] for s in load(root, "sample")}
    for scene, record in zip(after, scenes, strict=True):
        assert scene.sample_tokens == chain(root, record)
        assert scene.timestamps.tolist() == [time_of[s] / 1e6 for s in scene.sample_tokens]
        for f, sample in enumerate(scene.sample_tokens):
            want = [a["token"] for a in annotations if a["sample_token"] == sample]
            assert want and scene.annotation_tokens[f] == want
            np.testing.assert_array_equal(scene.boxes[f], np.stack([box_of[t] for t in want]))


def test_a_scene_of_one_sample_beside_a_scene_of_another_log(exported, tmp_path):
    """Scene 0's first sample becomes a scene of its own; its other three a new scene
    "scene-0002" of another log, listed after it; the annotation links between the two are
    cut. The one-sample scene's velocities are NaN (no prev, no next); the new scene's first
    sample has one-sided differences to its next annotations."""
    root = copy(exported, tmp_path)
    scenes, samples = load(root, "scene"), load(root, "sample")
    annotations, logs = load(root, "sample_annotation"), load(root, "log")
    first = scenes[0]
    tokens = chain(root, first)
    by_token = {s["token"]: s for s in samples}
    by_token[tokens[0]]["next"] = by_token[tokens[1]]["prev"] = ""
    first.update(nbr_samples=1, last_sample_token=tokens[0])
    new = dict(first, token="scene-two", name="scene-0002", log_token="log-two")
    new.update(nbr_samples=3, first_sample_token=tokens[1], last_sample_token=tokens[-1])
    for t in tokens[1:]:
        by_token[t]["scene_token"] = "scene-two"
    logs.append(dict(logs[0], token="log-two", logfile="n008-2018-08-01-15-16-36-0400"))
    ann = {a["token"]: a for a in annotations}
    for a in annotations:
        if a["sample_token"] == tokens[0] and a["next"]:
            ann[a["next"]]["prev"] = ""
            a["next"] = ""
    save(root, "scene", scenes[:1] + [new] + scenes[1:])
    save(root, "sample", samples)
    save(root, "sample_annotation", annotations)
    save(root, "log", logs)
    read = read_nuscenes(root, VERSION)
    assert [(s.name, len(s)) for s in read] == [
        (first["name"], 1),
        ("scene-0002", 3),
        (scenes[1]["name"], 4),
    ]
    alone, second = read[0], read[1]
    assert alone.timestamps.tolist() == [by_token[tokens[0]]["timestamp"] / 1e6]
    assert len(alone.boxes[0]) == sum(a["sample_token"] == tokens[0] for a in annotations) > 0
    assert np.isnan(alone.boxes[0][:, 7:9]).all()
    # The new scene's first sample: (next - this) over the devkit's float seconds, in its ego
    # frame (the export's ego poses are level: the rotation's transpose).
    lidar = keyframes(root)[(tokens[1], "LIDAR_TOP")]
    pose = next(p for p in load(root, "ego_pose") if p["token"] == lidar["ego_pose_token"])
    ground = rotation_of(pose["rotation"])[:2, :2].T
    checked = 0
    for k, token in enumerate(second.annotation_tokens[0]):
        a = ann[token]
        assert not a["prev"]
        if not a["next"]:
            assert np.isnan(second.boxes[0][k, 7:9]).all()
            continue
        b = ann[a["next"]]
        gap = (
            1e-6 * by_token[b["sample_token"]]["timestamp"]
            - 1e-6 * by_token[tokens[1]]["timestamp"]
        )
        assert gap <= 1.5
        v = (np.array(b["translation"][:2]) - np.array(a["translation"][:2])) / gap
        np.testing.assert_allclose(second.boxes[0][k, 7:9], ground @ v, rtol=1e-5, atol=1e-5)
        checked += 1
    assert checked > 10


def test_the_sample_frame_is_the_lidar_keyframes_ego_pose_not_the_lidar_sensor(exported, tmp_path):
    """LIDAR_TOP mounted as on nuScenes' cars (0.94 m ahead, 1.84 m up, turned -90 degrees):
    boxes are in the ego frame of the LIDAR_TOP keyframe's ego pose, R^T (c - t)."""
    root = copy(exported, tmp_path)
    calibration, channel = load(root, "calibrated_sensor"), channels(root)
    for c in calibration:
        if channel[c["token"]] == "LIDAR_TOP":
            c["translation"] = [0.943713, 0.0, 1.84023]
            c["rotation"] = [0.7077955119163518, -0.006492242056004365, 0.010646, -0.70630731]
    save(root, "calibrated_sensor", calibration)
    frames = keyframes(root)
    pose_of = {p["token"]: p for p in load(root, "ego_pose")}
    centre_of = {a["token"]: a["translation"] for a in load(root, "sample_annotation")}
    compared = 0
    for scene in read_nuscenes(root, VERSION):
        for f, sample in enumerate(scene.sample_tokens):
            pose = pose_of[frames[(sample, "LIDAR_TOP")]["ego_pose_token"]]
            r, t = rotation_of(pose["rotation"]), np.array(pose["translation"])
            for k, token in enumerate(scene.annotation_tokens[f]):
                want = r.T @ (np.array(centre_of[token]) - t)
                np.testing.assert_allclose(scene.boxes[f][k, :3], want, atol=2e-4)
                compared += 1
    assert compared > 100


# --- a dataroot without some of its tables or images --------------------------------------


@pytest.mark.parametrize("missing", ["sample_data.json", "samples/CAM_BACK"])
def test_a_dataroot_missing_a_table_or_a_cameras_images_is_one_error_line(
    cli, exported, tmp_path, missing
):
    """A table the reader needs names the file and the tables that must be there (before:
    "missing nuScenes table" alone); a camera folder not unpacked names its first image."""
    root = copy(exported, tmp_path)
    gone = (root / VERSION / missing) if missing.endswith(".json") else root / missing
    if gone.is_dir():
        shutil.rmtree(gone)
    else:
        gone.unlink()
    nuscenes = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={root}"]
    nuscenes += ["--set", "data.val_split=synthetic-train-0001"]
    code, _, err = cli("data", "prepare", str(TINY), *nuscenes)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {gone}")
    if gone.suffix == ".json":
        needs = "attribute.json, calibrated_sensor.json, category.json, ego_pose.json, "
        needs += "instance.json, log.json, sample.json, sample_annotation.json, "
        needs += "sample_data.json, scene.json, sensor.json"
        assert line.endswith(
            f"missing nuScenes table; a dataset version's folder holds a JSON "
            f"file per table, and the reader needs {needs}"
        )
    else:
        first = next(s for s in load(root, "sample_data") if "/CAM_BACK/" in s["filename"])
        assert f"missing image; sample_data {first['token']}.filename" in line
