"""Both ends of the pipeline against nuscenes-devkit: the on-disk reader's ground truth and
camera geometry against what `NuScenes`, `load_gt`, `box_velocity`, `add_center_dist` and
`get_sample_data` make of the same tables, and the submission against `load_prediction`.

The reference is restated here from the devkit's rules (python-sdk/nuscenes/nuscenes.py,
eval/common/loaders.py, eval/detection/{utils,constants,data_classes}.py,
eval/common/data_classes.py); no sparsekit code computes an expectation:
- `NuScenes.__make_reverse_index__`: a sample's `data[channel]` is its keyframe sample_data of
  that channel, its `anns` its annotations in table order; an annotation's `category_name`
  is its instance's category's.
- `load_gt`: the split's samples are those whose `scene_token` names a scene of the split; a
  box per annotation whose category `category_to_detection_name` maps (14 categories to the
  10 classes, the rest skipped), with the annotation's global translation, size [w, l, h],
  rotation, `box_velocity(...)[:2]`, `num_lidar_pts + num_radar_pts` and its one attribute's
  name ("" for none; more than one is an error, raised only for the boxes it loads).
- `box_velocity(max_time_diff=1.5)`: NaN without prev and next; otherwise the centre
  difference over `1e-6 * t_last - 1e-6 * t_first` (float seconds), NaN when that gap is over
  1.5 s, over 3 s for a centred difference; neighbours' samples are looked up in the whole
  table.
- `add_center_dist`: a box's ego translation is its translation minus the translation of the
  ego pose of its sample's LIDAR_TOP keyframe.
- `get_sample_data`: a global point goes to a camera through the ego pose of the camera's own
  sample_data (translate by -t, rotate by the inverse of the w-first quaternion), then through
  its calibrated_sensor (sensor-to-ego: the same with the sensor's t and q), then K.
- `quaternion_yaw`: arctan2 of the rotated x axis.
- `load_prediction` / `EvalBoxes.deserialize` / `DetectionBox`: `results` present, `meta`
  read, at most 500 boxes per sample; each box a sample_token string, 3 translation, 3 size,
  4 rotation, 2 velocity entries (NaN allowed only in velocity), a detection_name of the 10
  classes, an attribute_name of the 8 or "", a detection_score that float() takes and is not
  NaN; `NuScenesEval` then requires the results' samples to be the split's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from nuscenes_reference import rotation_of
from scipy.spatial.transform import Rotation

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data.ground_truth import ground_truth_results
from sparsekit.data.nuscenes_format import export_nuscenes
from sparsekit.data.nuscenes_reader import read_nuscenes
from sparsekit.eval.boxfile import ATTRIBUTE_NAMES, load_box_file
from sparsekit.eval.detection import evaluate
from sparsekit.eval.export import write_gt, write_submission
from sparsekit.model.postprocess import submission_boxes, top_boxes

VERSION = "v1.0-mini"
Tables = dict[str, list[dict[str, Any]]]

# --- the devkit's rules, restated -------------------------------------------------------

# eval/detection/utils.py category_to_detection_name (every other category: None).
DEVKIT_DETECTION_NAME = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
# nuScenes v1.0's 23 annotation categories.
CATEGORIES = sorted(
    [*DEVKIT_DETECTION_NAME, "animal", "human.pedestrian.personal_mobility"]
    + ["human.pedestrian.stroller", "human.pedestrian.wheelchair", "movable_object.debris"]
    + ["movable_object.pushable_pullable", "static_object.bicycle_rack"]
    + ["vehicle.emergency.ambulance", "vehicle.emergency.police"]
)
# eval/detection/constants.py
DEVKIT_CLASSES = ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian"]
DEVKIT_CLASSES += ["motorcycle", "bicycle", "traffic_cone", "barrier"]
DEVKIT_ATTRIBUTES = ["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"]
DEVKIT_ATTRIBUTES += ["cycle.with_rider", "cycle.without_rider", "vehicle.moving"]
DEVKIT_ATTRIBUTES += ["vehicle.parked", "vehicle.stopped"]
# detection_cvpr_2019's class ranges (metres).
CLASS_RANGE = dict.fromkeys(["car", "truck", "bus", "trailer", "construction_vehicle"], 50)
CLASS_RANGE |= dict.fromkeys(["pedestrian", "motorcycle", "bicycle"], 40)
CLASS_RANGE |= dict.fromkeys(["traffic_cone", "barrier"], 30)
META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")


def quaternion_yaw(q: list[float]) -> float:
    r = rotation_of(q)
    return math.atan2(r[1, 0], r[0, 0])


class Devkit:
    """The tables as the devkit's NuScenes holds them after its reverse index."""

    def __init__(self, root: Path) -> None:
        folder = root / VERSION
        names = ["attribute", "calibrated_sensor", "category", "ego_pose", "instance"]
        names += ["sample", "sample_annotation", "sample_data", "scene", "sensor"]
        self.t: Tables = {n: json.loads((folder / f"{n}.json").read_text()) for n in names}
        self.ix = {n: {r["token"]: r for r in rows} for n, rows in self.t.items()}
        for ann in self.t["sample_annotation"]:
            inst = self.ix["instance"][ann["instance_token"]]
            ann["category_name"] = self.ix["category"][inst["category_token"]]["name"]
        for sample in self.t["sample"]:
            sample["data"], sample["anns"] = {}, []
        for sd in self.t["sample_data"]:
            cs = self.ix["calibrated_sensor"][sd["calibrated_sensor_token"]]
            sd["channel"] = self.ix["sensor"][cs["sensor_token"]]["channel"]
            if sd["is_key_frame"]:
                self.ix["sample"][sd["sample_token"]]["data"][sd["channel"]] = sd["token"]
        for ann in self.t["sample_annotation"]:
            self.ix["sample"][ann["sample_token"]]["anns"].append(ann["token"])

    def box_velocity(self, ann: dict[str, Any], max_time_diff: float = 1.5) -> np.ndarray:
        has_prev, has_next = ann["prev"] != "", ann["next"] != ""
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        first = self.ix["sample_annotation"][ann["prev"]] if has_prev else ann
        last = self.ix["sample_annotation"][ann["next"]] if has_next else ann
        diff = np.array(last["translation"]) - np.array(first["translation"])
        t_last = 1e-6 * self.ix["sample"][last["sample_token"]]["timestamp"]
        t_first = 1e-6 * self.ix["sample"][first["sample_token"]]["timestamp"]
        gap = t_last - t_first
        if has_prev and has_next:
            max_time_diff *= 2
        return np.full(3, np.nan) if gap > max_time_diff else diff / gap

    def split_samples(self, scene_names: set[str]) -> list[str]:
        return [
            s["token"]
            for s in self.t["sample"]
            if self.ix["scene"][s["scene_token"]]["name"] in scene_names
        ]

    def load_gt(self, scene_names: set[str]) -> dict[str, list[dict[str, Any]]]:
        attribute = {a["token"]: a["name"] for a in self.t["attribute"]}
        out = {}
        for token in self.split_samples(scene_names):
            boxes = []
            for ann_token in self.ix["sample"][token]["anns"]:
                ann = self.ix["sample_annotation"][ann_token]
                name = DEVKIT_DETECTION_NAME.get(ann["category_name"])
                if name is None:
                    continue
                attrs = ann["attribute_tokens"]
                assert len(attrs) <= 1, "GT annotations must not have more than one attribute"
                boxes.append(
                    {
                        "translation": ann["translation"],
                        "size": ann["size"],
                        "rotation": ann["rotation"],
                        "velocity": self.box_velocity(ann)[:2],
                        "num_pts": ann["num_lidar_pts"] + ann["num_radar_pts"],
                        "detection_name": name,
                        "attribute_name": attribute[attrs[0]] if attrs else "",
                    }
                )
            out[token] = boxes
        return out

    def ego_translation(self, sample_token: str) -> list[float]:
        """add_center_dist's ego position: the LIDAR_TOP keyframe's ego pose."""
        lidar = self.ix["sample_data"][self.ix["sample"][sample_token]["data"]["LIDAR_TOP"]]
        return self.ix["ego_pose"][lidar["ego_pose_token"]]["translation"]

    def pixel(self, sd_token: str, point: np.ndarray) -> np.ndarray:
        """get_sample_data's chain for a global point: [u, v, depth] in that camera."""
        sd = self.ix["sample_data"][sd_token]
        pose = self.ix["ego_pose"][sd["ego_pose_token"]]
        cs = self.ix["calibrated_sensor"][sd["calibrated_sensor_token"]]
        p = rotation_of(pose["rotation"]).T @ (point - np.array(pose["translation"]))
        p = rotation_of(cs["rotation"]).T @ (p - np.array(cs["translation"]))
        uvw = np.array(cs["camera_intrinsic"]) @ p
        return np.array([uvw[0] / uvw[2], uvw[1] / uvw[2], p[2]])


def check_devkit_submission(data: dict[str, Any], split_samples: list[str]) -> None:
    """load_prediction, EvalBox/DetectionBox and NuScenesEval's sample check, restated."""
    assert "results" in data
    meta = data["meta"]
    assert all(isinstance(meta[k], bool) for k in META_KEYS)  # the submission format's meta
    for token, boxes in data["results"].items():
        assert len(boxes) <= 500
        for b in boxes:
            assert isinstance(b["sample_token"], str) and b["sample_token"] == token
            for field, n in (("translation", 3), ("size", 3), ("rotation", 4)):
                assert len(b[field]) == n and not np.isnan(b[field]).any(), field
            assert len(b["velocity"]) == 2
            assert b["detection_name"] in DEVKIT_CLASSES
            assert b["attribute_name"] in DEVKIT_ATTRIBUTES or b["attribute_name"] == ""
            score = float(b["detection_score"])
            assert not math.isnan(score)
    assert set(data["results"]) == set(split_samples)


# --- datasets -----------------------------------------------------------------------------

# Microseconds of scene 0's first keyframe; its next two are exactly 1.5 s and 3 s later. The
# devkit's float seconds make those gaps 1.5000000000000568 and 3.000000000000057 (over its
# limits: NaN), where the exact microseconds would give 1.5 and 3 (a velocity).
T0 = 511_136_479
SCENE0_TIMES = [T0, T0 + 1_500_000, T0 + 3_000_000, T0 + 3_500_000]
# Scene 1 at a real nuScenes time (2018-08-01), half a second apart.
SCENE1_TIMES = [1_533_151_603_547_590 + 500_000 * k for k in range(4)]


def edit(root: Path, table: str, change) -> None:
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    change(rows)
    path.write_text(json.dumps(rows))


def load(root: Path, table: str) -> list[dict[str, Any]]:
    return json.loads((root / VERSION / f"{table}.json").read_text())


def lidar_pose_tokens(root: Path) -> set[str]:
    sensors = {s["token"]: s["channel"] for s in load(root, "sensor")}
    channel = {c["token"]: sensors[c["sensor_token"]] for c in load(root, "calibrated_sensor")}
    return {
        sd["ego_pose_token"]
        for sd in load(root, "sample_data")
        if channel[sd["calibrated_sensor_token"]] == "LIDAR_TOP"
    }


def make_real_like(exported: Path, root: Path) -> Path:
    """The synthetic export made like real nuScenes where it matters to the devkit: no ride-along
    velocity (derived from the chains), ego poses pitched and rolled by a few degrees at a
    height, each camera's exposure at its own pose, timestamps giving exact 1.5 s and 3 s
    gaps, radar points, and instances of all 23 categories."""
    shutil.copytree(exported, root)
    lidar = lidar_pose_tokens(root)

    def tilt(rows: list[dict[str, Any]]) -> None:
        for i, pose in enumerate(rows):
            w, x, y, z = pose["rotation"]
            roll, pitch = 2.0 + 0.3 * (i % 5), -3.0 + 0.4 * (i % 3)
            turn = 0.0 if pose["token"] in lidar else 0.6 * ((i % 4) - 1.5)
            extra = Rotation.from_euler("xyz", [roll, pitch, turn], degrees=True)
            q = (Rotation.from_quat([x, y, z, w]) * extra).as_quat()
            pose["rotation"] = [q[3], q[0], q[1], q[2]]
            pose["translation"][2] = 0.5 + 0.1 * (i % 3)
            if pose["token"] not in lidar:  # the ego moved on between the sweep and exposure
                pose["translation"][0] += 0.4 * ((i % 3) - 1)
                pose["translation"][1] -= 0.3 * ((i % 2) - 0.5)

    def retime(rows: list[dict[str, Any]]) -> None:
        scenes: dict[str, list[dict[str, Any]]] = {}
        for s in rows:
            scenes.setdefault(s["scene_token"], []).append(s)
        for run, times in zip(scenes.values(), (SCENE0_TIMES, SCENE1_TIMES), strict=True):
            for s, t in zip(run, times, strict=True):
                s["timestamp"] = t

    def annotations(rows: list[dict[str, Any]]) -> None:
        for i, ann in enumerate(rows):
            del ann["velocity"]
            ann["num_radar_pts"] = i % 3  # counted with the lidar's for the zero-points filter
            if i % 4 == 0:
                ann["num_lidar_pts"] = 0

    categories = {c["name"]: c["token"] for c in load(root, "category")}

    def recategorise(rows: list[dict[str, Any]]) -> None:
        for i, inst in enumerate(rows):
            inst["category_token"] = categories[CATEGORIES[i % len(CATEGORIES)]]

    edit(root, "ego_pose", tilt)
    edit(root, "sample", retime)
    edit(root, "sample_annotation", annotations)
    edit(root, "instance", recategorise)
    return root


@pytest.fixture(scope="module")
def real_like(exported: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_real_like(exported, tmp_path_factory.mktemp("audit8") / "nusc")


def our_gt(root: Path, out: Path):
    """Our ground truth of every scene of `root`: read, written as the GT file, loaded."""
    scenes = read_nuscenes(root, VERSION)
    results, poses = ground_truth_results(scenes, with_relevance=False)
    return load_box_file(write_gt(out / "gt.json", results, poses), predictions=False)


def wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


# --- the reader against load_gt -----------------------------------------------------------


def test_ground_truth_boxes_are_the_devkits_load_gt_under_tilted_ego_poses(real_like, tmp_path):
    """Before, headings and velocities were the ego-frame rotation's cut to the ground, which the
    export does not invert under a tilted ego: written back under these 3.0 to 4.4 degrees of
    tilt, headings were up to 2.7 mrad and velocities up to 0.045 m/s off the annotation's
    (and 38 of the 166 velocities finite where the devkit's are NaN: the next test)."""
    devkit = Devkit(real_like)
    tilts = [math.acos(rotation_of(p["rotation"])[2, 2]) for p in devkit.t["ego_pose"]]
    assert math.degrees(min(tilts)) > 1.5 and math.degrees(max(tilts)) < 6.0
    assert {a["category_name"] for a in devkit.t["sample_annotation"]} == set(CATEGORIES)
    names = {s["name"] for s in devkit.t["scene"]}
    want = devkit.load_gt(names)
    gt = our_gt(real_like, tmp_path)
    b = gt.boxes
    assert sorted(b.tokens) == sorted(devkit.split_samples(names))
    counted = 0
    for s, token in enumerate(b.tokens):
        rows = np.flatnonzero(b.sample == s)
        assert len(rows) == len(want[token])
        for i, ref in zip(rows, want[token], strict=True):
            np.testing.assert_allclose(b.translation[i], ref["translation"], atol=1e-4)
            np.testing.assert_array_equal(b.size[i], ref["size"])
            assert abs(wrap(b.yaw[i] - quaternion_yaw(ref["rotation"]))) < 1e-6
            v = ref["velocity"]
            assert np.isnan(b.velocity[i]).tolist() == np.isnan(v).tolist()
            if not np.isnan(v).any():
                np.testing.assert_allclose(b.velocity[i], v, atol=1e-5)
                counted += 1
            assert DETECTION_CLASSES[b.label[i]] == ref["detection_name"]
            attribute = ATTRIBUTE_NAMES[b.attribute[i]] if b.attribute[i] >= 0 else ""
            assert attribute == ref["attribute_name"]
            assert b.num_pts[i] == ref["num_pts"]
    assert counted > 50


def test_velocities_at_gaps_of_exactly_1_5_and_3_seconds_follow_the_devkits_float_times(
    real_like, tmp_path
):
    """Before, times were `timestamp / 1e6`, which makes these gaps exactly 1.5 s and 3 s (a
    velocity); the devkit's `1e-6 * timestamp` makes them longer than its limits (NaN)."""
    assert SCENE0_TIMES[1] - SCENE0_TIMES[0] == 1_500_000
    assert SCENE0_TIMES[2] - SCENE0_TIMES[0] == 3_000_000
    assert 1e-6 * SCENE0_TIMES[1] - 1e-6 * SCENE0_TIMES[0] > 1.5
    assert 1e-6 * SCENE0_TIMES[2] - 1e-6 * SCENE0_TIMES[0] > 3.0
    devkit = Devkit(real_like)
    first, second = (s["token"] for s in devkit.t["sample"][:2])
    gt = our_gt(real_like, tmp_path)
    anns = [devkit.ix["sample_annotation"][a] for a in devkit.ix["sample"][first]["anns"]]
    boxed = [a for a in anns if a["category_name"] in DEVKIT_DETECTION_NAME]
    rows = np.flatnonzero(gt.boxes.sample == gt.boxes.tokens.index(first))
    one_sided = [i for i, a in zip(rows, boxed, strict=True) if a["next"]]
    assert one_sided and np.isnan(gt.boxes.velocity[one_sided]).all()
    anns = [devkit.ix["sample_annotation"][a] for a in devkit.ix["sample"][second]["anns"]]
    boxed = [a for a in anns if a["category_name"] in DEVKIT_DETECTION_NAME]
    rows = np.flatnonzero(gt.boxes.sample == gt.boxes.tokens.index(second))
    centred = [i for i, a in zip(rows, boxed, strict=True) if a["prev"] and a["next"]]
    assert centred and np.isnan(gt.boxes.velocity[centred]).all()


def test_the_ego_position_of_the_class_ranges_is_the_lidar_keyframes_pose(real_like, tmp_path):
    # Each camera's exposure has its own pose, up to 0.5 m from the sweep's here.
    devkit = Devkit(real_like)
    gt = our_gt(real_like, tmp_path)
    for token in gt.boxes.tokens:
        np.testing.assert_array_equal(gt.ego_poses[token][0], devkit.ego_translation(token))


def test_camera_geometry_is_get_sample_datas_chain_through_each_cameras_own_pose(real_like):
    devkit = Devkit(real_like)
    compared = 0
    for scene in read_nuscenes(real_like, VERSION):
        for f, token in enumerate(scene.sample_tokens):
            sample = devkit.ix["sample"][token]
            ego_from_world = np.linalg.inv(scene.ego_pose[f])
            for ann_token in sample["anns"]:
                point = np.array(devkit.ix["sample_annotation"][ann_token]["translation"])
                local = ego_from_world @ np.append(point, 1.0)
                for v, cam in enumerate(scene.camera_names):
                    want = devkit.pixel(sample["data"][cam], point)
                    cam_point = scene.extrinsics[f, v] @ local
                    assert cam_point[2] == pytest.approx(want[2], abs=1e-6)
                    if want[2] < 1.0:
                        continue
                    uvw = scene.intrinsics[f, v] @ cam_point[:3]
                    np.testing.assert_allclose(uvw[:2] / uvw[2], want[:2], atol=1e-6)
                    compared += 1
    assert compared > 100


def test_an_instance_whose_chain_runs_on_into_the_next_scene_gets_the_devkits_velocity(
    real_like, tmp_path
):
    """Consecutive scenes of one log may share an object. Before, its velocity across the scene
    boundary raised a KeyError (a traceback): the neighbour's sample was looked up in the
    scene's own samples only."""
    root = tmp_path / "nusc"
    shutil.copytree(real_like, root)
    samples, scenes = load(root, "sample"), load(root, "scene")
    last0 = next(s for s in samples if s["token"] == scenes[0]["last_sample_token"])
    first1 = next(s for s in samples if s["token"] == scenes[1]["first_sample_token"])
    rows = Devkit(root).t["sample_annotation"]
    before = next(
        r
        for r in rows
        if r["sample_token"] == last0["token"]
        and not r["next"]
        and r["category_name"] in DEVKIT_DETECTION_NAME
    )
    after = next(r for r in rows if r["sample_token"] == first1["token"] and not r["prev"])
    joined = {after["instance_token"]}

    def join(rows: list[dict[str, Any]]) -> None:
        for r in rows:
            if r["instance_token"] in joined:
                r["instance_token"] = before["instance_token"]
            if r["token"] == before["token"]:
                r["next"] = after["token"]
            if r["token"] == after["token"]:
                r["prev"] = before["token"]

    # Scene 1 starts 0.5 s after scene 0 ends.
    times = [last0["timestamp"] + 500_000 * (k + 1) for k in range(4)]

    def retime(rows: list[dict[str, Any]]) -> None:
        run = [s for s in rows if s["scene_token"] == scenes[1]["token"]]
        for s, t in zip(run, times, strict=True):
            s["timestamp"] = t

    edit(root, "sample_annotation", join)
    edit(root, "sample", retime)
    devkit = Devkit(root)
    gt = our_gt(root, tmp_path)
    for ann in (before, after):
        want = devkit.box_velocity(devkit.ix["sample_annotation"][ann["token"]])[:2]
        assert np.isfinite(want).all()
        sample = gt.boxes.tokens.index(ann["sample_token"])
        anns = devkit.ix["sample"][ann["sample_token"]]["anns"]
        boxed = [
            a
            for a in anns
            if devkit.ix["sample_annotation"][a]["category_name"] in DEVKIT_DETECTION_NAME
        ]
        i = np.flatnonzero(gt.boxes.sample == sample)[boxed.index(ann["token"])]
        np.testing.assert_allclose(gt.boxes.velocity[i], want, atol=1e-5)


def test_an_annotation_the_evaluation_skips_may_carry_two_attributes(real_like, tmp_path):
    """load_gt counts attributes only for the boxes it loads. Before, an animal with two
    attribute tokens made the whole dataset unreadable."""
    root = tmp_path / "nusc"
    shutil.copytree(real_like, root)
    devkit = Devkit(root)
    skipped = next(
        a for a in devkit.t["sample_annotation"] if a["category_name"] not in DEVKIT_DETECTION_NAME
    )
    two = [a["token"] for a in devkit.t["attribute"][:2]]
    edit(
        root,
        "sample_annotation",
        lambda rows: [
            r.update(attribute_tokens=two) for r in rows if r["token"] == skipped["token"]
        ],
    )
    names = {s["name"] for s in devkit.t["scene"]}
    want = Devkit(root).load_gt(names)  # the devkit loads it
    gt = our_gt(root, tmp_path)
    assert len(gt.boxes) == sum(map(len, want.values()))


def test_a_world_under_a_tilted_ego_round_trips_through_the_export(tiny_train, tmp_path):
    """A scene whose ego pose pitches and rolls (one read from real nuScenes, re-exported)
    reads back with its boxes' headings. Before, the export wrote the heading
    ego yaw + box yaw and the reader took the ego-frame rotation cut to the ground: these 2 to
    4 degrees of tilt brought headings back up to 1.9 mrad off."""
    scene = tiny_train[0]
    tilted = scene.ego_pose.copy()
    for f in range(len(scene)):
        extra = Rotation.from_euler("xy", [3.0 - f, 2.0 + 0.5 * f], degrees=True).as_matrix()
        tilted[f, :3, :3] = tilted[f, :3, :3] @ extra
        tilted[f, 2, 3] = 0.8
    world = dataclasses.replace(scene, ego_pose=tilted)
    export_nuscenes([world], tmp_path / "nusc", VERSION)
    back = read_nuscenes(tmp_path / "nusc", VERSION)[0]
    np.testing.assert_allclose(back.ego_pose, tilted, atol=1e-12)
    for f in range(len(scene)):
        want = scene.boxes[f]
        assert len(want) and len(back.boxes[f]) == len(want)
        # The reader lists a frame's boxes in table order (instance by instance): match by centre.
        xy = back.boxes[f][:, :2]
        got = back.boxes[f][[int(np.abs(xy - w[:2]).sum(axis=1).argmin()) for w in want]]
        np.testing.assert_allclose(got[:, :6], want[:, :6], atol=1e-4)
        np.testing.assert_allclose(wrap(got[:, 6] - want[:, 6]), 0.0, atol=1e-6)
        # Velocities come back as the devkit derives them: the load_gt test above checks them.


# --- the submission against load_prediction -----------------------------------------------


def test_a_submission_for_the_split_passes_the_devkits_load_prediction(real_like, tmp_path):
    devkit = Devkit(real_like)
    split = json.loads((real_like / VERSION / "splits.json").read_text())
    names = set(split["synthetic_train"])
    generator = torch.Generator().manual_seed(0)
    results = {}
    for scene in read_nuscenes(real_like, VERSION, sorted(names)):
        for f, token in enumerate(scene.sample_tokens):
            logits = torch.randn(60, 10, generator=generator)
            encoded = torch.randn(60, 10, generator=generator) * 5
            encoded[7, 8:] = float("nan")  # a velocity the head could not give
            # The first sample at the 500 boxes load_prediction allows, the others fewer.
            scores, labels, boxes = top_boxes(logits, encoded, 500 if not results else 30)
            ego = torch.as_tensor(scene.ego_pose[f])
            results[token] = submission_boxes(scores, labels, boxes, ego, token)
    assert max(map(len, results.values())) == 500
    path = write_submission(tmp_path / "pred.json", results)
    check_devkit_submission(json.loads(path.read_text()), devkit.split_samples(names))


def test_a_devkit_serialised_perfect_submission_scores_perfectly_against_our_ground_truth(
    real_like, tmp_path
):
    """The devkit's own ground truth of the tilted dataset, written as its DetectionBox.serialize
    writes predictions, against the ground truth we read and write: every class present scores
    AP 1 and (nearly) no TP error. Before, it scored mAOE 0.1130 and mAVE 0.3977, where only
    the class without boxes (its errors 1) and the classes without the error (NaN) make them
    0.1111 and 0.1250."""
    devkit = Devkit(real_like)
    names = {s["name"] for s in devkit.t["scene"]}
    want = devkit.load_gt(names)
    results = {}
    for token, boxes in want.items():
        ego = np.array(devkit.ego_translation(token))
        results[token] = [
            {
                "sample_token": token,
                "translation": list(b["translation"]),
                "size": list(b["size"]),
                "rotation": list(b["rotation"]),
                "velocity": [0.0, 0.0] if np.isnan(b["velocity"]).any() else list(b["velocity"]),
                "ego_translation": list(np.array(b["translation"]) - ego),
                "num_pts": -1,
                "detection_name": b["detection_name"],
                "detection_score": 0.5 + 0.001 * k,
                "attribute_name": b["attribute_name"],
            }
            for k, b in enumerate(boxes)
            if b["num_pts"] != 0
        ]
    submission = {"meta": dict.fromkeys(META_KEYS, False) | {"use_camera": True}}
    submission["results"] = results
    check_devkit_submission(submission, devkit.split_samples(names))
    pred = tmp_path / "pred.json"
    pred.write_text(json.dumps(submission))
    gt = our_gt(real_like, tmp_path).name
    metrics = evaluate(gt, pred)
    # The classes filter_eval_boxes leaves ground truth of (class range, zero points).
    present = {
        b["detection_name"]
        for token, boxes in want.items()
        for b in boxes
        if b["num_pts"] != 0
        and math.dist(b["translation"][:2], devkit.ego_translation(token)[:2])
        < CLASS_RANGE[b["detection_name"]]
    }
    assert len(present) >= 4
    for name in present:
        assert list(metrics["label_aps"][name].values()) == pytest.approx([1.0] * 4), name
        errors = metrics["label_tp_errors"][name]
        assert errors["trans_err"] < 1e-4 and errors["scale_err"] < 1e-9
        for metric, bound in (("orient_err", 1e-6), ("vel_err", 1e-5), ("attr_err", 0.0)):
            assert math.isnan(errors[metric]) or errors[metric] <= bound, (name, metric)
