"""The nuScenes v1.0 on-disk format: its vocabulary, and writing scenes out in it.

`export_nuscenes` writes SceneRecords (synthetic ones, typically) as a dataset the nuScenes
devkit and `nuscenes_reader` can read: JSON tables under `<root>/<version>/` and images
under `<root>/samples/CAM_*/`. Field meanings follow the devkit's schema
(docs/schema_nuscenes.md). Fields beyond the schema ride along where the schema cannot say
what the world knows (the devkit ignores fields it does not know): in sample_annotation,
`velocity` (global, m/s, the world's instantaneous one), which nuScenes derives from
neighbouring annotations instead (so the devkit and `nuscenes_reader` ignore it), and
`future`, the agent's [x, y, yaw] now and at the next ten keyframes in the ego frame of its
sample, null where its annotations give them (it is simulated beyond the annotated range and
the scene's last keyframe); in sample, `ego_future` likewise for the ego after the scene's
last keyframe. The reader's futures, and so the relevance labels, are then the world's. The
train/val split goes to `<version>/splits.json`, where the devkit looks for custom splits. The
world has no lidar, yet each keyframe gets a LIDAR_TOP sample_data (an empty point cloud at
the ego origin): the devkit's detection eval takes each sample's ego pose from it.

An export is whole or reads as absent: it makes `<root>/.sparsekit-export-incomplete/` first,
writes the images (each atomically), then the tables into that folder, and renames them to
`<root>/<version>/` last; a rerun into a folder an interrupted export left knows by that
folder that the images there belong to no tables, and writes them again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from sparsekit.atomic import atomic_write_bytes, remove_stale_temps
from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data.loader import read_image
from sparsekit.data.poses import invert, matrix_quaternion, yaw_quaternion
from sparsekit.data.scene import ATTRIBUTES, FUTURE_STEPS, SceneRecord
from sparsekit.progress import progress_bar

# Every nuScenes v1.0 category, and the detection class it counts as (None: not evaluated).
CATEGORY_TO_CLASS: dict[str, str | None] = {
    "animal": None,
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.personal_mobility": None,
    "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.stroller": None,
    "human.pedestrian.wheelchair": None,
    "movable_object.barrier": "barrier",
    "movable_object.debris": None,
    "movable_object.pushable_pullable": None,
    "movable_object.trafficcone": "traffic_cone",
    "static_object.bicycle_rack": None,
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.emergency.ambulance": None,
    "vehicle.emergency.police": None,
    "vehicle.motorcycle": "motorcycle",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
# The category each detection class is exported as.
CLASS_TO_CATEGORY: dict[str, str] = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction",
    "pedestrian": "human.pedestrian.adult",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}
# Synthetic validation scenes are named so; the rest train.
VAL_PREFIX = "synthetic-val-"
# The export's scene split as the devkit's custom splits (<version>/splits.json, read for an
# eval_set that is not one of its own: train, val, mini_val, ...).
SPLITS_FILE = "splits.json"
SPLIT_NAMES = {"train": "synthetic_train", "val": "synthetic_val"}
LIDAR = "LIDAR_TOP"
VISIBILITY_LEVELS = {"1": "v0-40", "2": "v40-60", "3": "v60-80", "4": "v80-100"}
TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
# In a dataset folder whose export has begun and not finished (its images, if any, belong to
# no tables yet): made before the first image, it holds the tables until they are renamed into
# place, and is removed then. Below it, a reader looking for table folders does not see them.
INCOMPLETE = ".sparsekit-export-incomplete"


def _tok(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def timestamp_us(seconds: float) -> int:
    """A time in seconds as the tables' integer microseconds."""
    return int(round(seconds * 1e6))


def _vocabulary() -> dict[str, list[dict]]:
    # nuScenes numbers its categories as nuScenes-lidarseg's labels do: 0 is `noise` (no
    # annotation category), then these 23 in alphabetical order from 1.
    categories = [
        {"token": _tok("category", name), "name": name, "description": name, "index": i}
        for i, name in enumerate(CATEGORY_TO_CLASS, start=1)
    ]
    attributes = [
        {"token": _tok("attribute", a), "name": a, "description": a} for a in ATTRIBUTES if a
    ]
    visibility = [
        {"token": k, "level": v, "description": f"visibility of whole object is {v}"}
        for k, v in VISIBILITY_LEVELS.items()
    ]
    return {"category": categories, "attribute": attributes, "visibility": visibility}


def _link(records: list[dict]) -> None:
    """Fill `prev`/`next` of records listed in time order."""
    for i, r in enumerate(records):
        r["prev"] = records[i - 1]["token"] if i > 0 else ""
        r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""


def _sample_data(
    sample_token: str, channel: str, calib: str, filename: str, fileformat: str, us: int
) -> dict:
    """A keyframe sample_data record; its ego pose shares its token, as in nuScenes."""
    token = _tok("sample_data", sample_token, channel)
    return {
        "token": token,
        "sample_token": sample_token,
        "ego_pose_token": token,
        "calibrated_sensor_token": calib,
        "filename": filename,
        "fileformat": fileformat,
        "width": 0,
        "height": 0,
        "timestamp": us,
        "is_key_frame": True,
        "channel": channel,
    }


def _ride_along(future: np.ndarray, given: list[bool]) -> list[list[float] | None] | None:
    """A future `[T, 3]` as the `future` field: null where `given` (the keyframes give the
    step) or unknown; None when no step is left."""
    out = [
        None if known or np.isnan(pose).any() else [float(v) for v in pose]
        for pose, known in zip(future, given, strict=True)
    ]
    return out if any(p is not None for p in out) else None


def _scene_tables(scene: SceneRecord, t: dict[str, list[dict]], root: Path) -> None:
    """Append one scene's records to the tables and copy its images under `root`."""
    log_token = _tok("log", scene.token)
    t["log"].append(
        {
            "token": log_token,
            "logfile": scene.name,
            "vehicle": "sparsekit",
            "date_captured": datetime.fromtimestamp(float(scene.timestamps[0]), UTC)
            .date()
            .isoformat(),
            "location": "synthetic",
        }
    )
    t["scene"].append(
        {
            "token": scene.token,
            "name": scene.name,
            "description": "",
            "log_token": log_token,
            "nbr_samples": len(scene),
            "first_sample_token": scene.sample_tokens[0],
            "last_sample_token": scene.sample_tokens[-1],
        }
    )
    samples = [
        {"token": tok, "timestamp": timestamp_us(ts), "scene_token": scene.token}
        for tok, ts in zip(scene.sample_tokens, scene.timestamps, strict=True)
    ]
    n = len(samples)
    for f, sample in enumerate(samples):
        ego_future = _ride_along(scene.ego_future[f], [f + k < n for k in range(FUTURE_STEPS)])
        if ego_future is not None:
            sample["ego_future"] = ego_future
    # Which instances each keyframe annotates: the reader takes those steps from the chain.
    annotated = [set(scene.instance[f].tolist()) for f in range(n)]
    _link(samples)
    t["sample"] += samples
    calib_tokens = []
    for v, cam in enumerate(scene.camera_names):
        # Calibration is per scene here; nuScenes also shares it across a log's frames.
        pose = invert(scene.extrinsics[0, v])
        token = _tok("calibrated_sensor", scene.token, cam)
        calib_tokens.append(token)
        t["calibrated_sensor"].append(
            {
                "token": token,
                "sensor_token": _tok("sensor", cam),
                "translation": pose[:3, 3].tolist(),
                "rotation": matrix_quaternion(pose[:3, :3]).tolist(),
                "camera_intrinsic": scene.intrinsics[0, v].tolist(),
            }
        )
    lidar_calib = _tok("calibrated_sensor", scene.token, LIDAR)
    t["calibrated_sensor"].append(
        {
            "token": lidar_calib,
            "sensor_token": _tok("sensor", LIDAR),
            "translation": [0.0, 0.0, 0.0],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        }
    )
    cat_token = {c: _tok("category", CLASS_TO_CATEGORY[c]) for c in DETECTION_CLASSES}
    chains: dict[int, list[dict]] = {}
    category_of: dict[int, str] = {}
    per_channel: dict[str, list[dict]] = {ch: [] for ch in (*scene.camera_names, LIDAR)}
    for f, sample_token in enumerate(scene.sample_tokens):
        ego, us = scene.ego_pose[f], timestamp_us(scene.timestamps[f])
        name = f"samples/{LIDAR}/{scene.name}__{LIDAR}__{us}.pcd.bin"
        atomic_write_bytes(root / name, b"")
        per_channel[LIDAR].append(_sample_data(sample_token, LIDAR, lidar_calib, name, "pcd", us))
        for v, cam in enumerate(scene.camera_names):
            src = Path(scene.image_paths[f][v])
            name = f"samples/{cam}/{scene.name}__{cam}__{us}{src.suffix}"
            # Atomically: a kill mid-copy leaves no truncated image for the tables to name.
            atomic_write_bytes(root / name, src.read_bytes())
            per_channel[cam].append(
                _sample_data(
                    sample_token,
                    cam,
                    calib_tokens[v],
                    name,
                    src.suffix.lstrip("."),
                    us,
                )
            )
        for channel in per_channel:
            t["ego_pose"].append(
                {
                    "token": per_channel[channel][-1]["ego_pose_token"],
                    "timestamp": us,
                    "translation": ego[:3, 3].tolist(),
                    "rotation": matrix_quaternion(ego[:3, :3]).tolist(),
                }
            )
        for k, box in enumerate(scene.boxes[f]):
            inst = int(scene.instance[f][k])
            centre = ego @ np.array([box[0], box[1], box[2], 1.0], dtype=np.float64)
            vel = ego[:3, :3] @ np.array([box[7], box[8], 0.0], dtype=np.float64)
            # The global heading `sparsekit.eval.export` gives the box (R_ego @ Rz(yaw), its x
            # axis on the ground), as a rotation about z: the reader's yaw comes back under a
            # tilted ego too, where ego yaw + yaw would not.
            heading = ego[:2, :2] @ np.array([np.cos(box[6]), np.sin(box[6])], dtype=np.float64)
            attr = scene.attributes[f][k]
            ann = {
                "token": _tok("sample_annotation", sample_token, inst),
                "sample_token": sample_token,
                "instance_token": _tok("instance", scene.token, inst),
                "visibility_token": str(int(scene.visibility[f][k]))
                if scene.visibility[f][k]
                else "",
                "attribute_tokens": [_tok("attribute", attr)] if attr else [],
                "translation": centre[:3].tolist(),
                "size": [float(box[4]), float(box[3]), float(box[5])],
                "rotation": yaw_quaternion(np.arctan2(heading[1], heading[0])).tolist(),
                "num_lidar_pts": int(scene.num_pts[f][k]),
                "num_radar_pts": 0,
                "velocity": vel.tolist(),
            }
            given = [f + j < n and inst in annotated[f + j] for j in range(FUTURE_STEPS)]
            future = _ride_along(scene.future[f][k], given)
            if future is not None:
                ann["future"] = future
            chains.setdefault(inst, []).append(ann)
            category_of[inst] = cat_token[DETECTION_CLASSES[int(scene.labels[f][k])]]
    for records in per_channel.values():
        _link(records)
        t["sample_data"] += records
    for inst, anns in chains.items():
        _link(anns)
        t["sample_annotation"] += anns
        t["instance"].append(
            {
                "token": anns[0]["instance_token"],
                "category_token": category_of[inst],
                "nbr_annotations": len(anns),
                "first_annotation_token": anns[0]["token"],
                "last_annotation_token": anns[-1]["token"],
            }
        )


def remove_stale_temps_of_export(root: Path) -> None:
    """Delete the temporary files a killed export left beside its images and mask."""
    samples = root / "samples"
    channels = sorted(samples.iterdir()) if samples.is_dir() else []
    for folder in [root / "maps", *(c for c in channels if c.is_dir())]:
        remove_stale_temps(folder)


def export_nuscenes(
    scenes: list[SceneRecord], root: Path, version: str = "v1.0-mini", progress: bool = False
) -> Path:
    """Write `scenes` as a nuScenes dataset under `root`; returns the table folder.

    `root/version` appears (renamed into place, with every table) only once the images are
    all written; a `root/version` that exists must be empty. `progress`: a bar over the scenes
    (`sparsekit.progress`).
    """
    root = Path(root)
    (root / INCOMPLETE).mkdir(parents=True, exist_ok=True)
    remove_stale_temps_of_export(root)  # of an export killed in this folder before
    t: dict[str, list] = {name: [] for name in TABLES}
    t.update(_vocabulary())
    t["sensor"] = [
        {"token": _tok("sensor", cam), "channel": cam, "modality": "camera"}
        for cam in (scenes[0].camera_names if scenes else ())
    ] + [{"token": _tok("sensor", LIDAR), "channel": LIDAR, "modality": "lidar"}]
    bar = progress_bar(iterable=scenes, desc="writing nuScenes", unit="scene", enabled=progress)
    for scene in bar:
        _scene_tables(scene, t, root)
    # Image sizes: every camera of a scene shares one size; a point cloud has none (0 x 0).
    sizes: dict[str, tuple[int, int]] = {}
    for sd in t["sample_data"]:
        if sd["channel"] == LIDAR:
            continue
        key = str(Path(sd["filename"]).parent) + sd["calibrated_sensor_token"]
        if key not in sizes:
            sizes[key] = read_image(str(root / sd["filename"]), key=sd["token"]).shape[:2]
        sd["height"], sd["width"] = sizes[key]
    for sd in t["sample_data"]:
        sd.pop("channel")
    # The devkit opens every map's mask when it renders; the synthetic world has no map, so its
    # mask is blank (no drivable surface or sidewalk known).
    map_token = _tok("map", "synthetic")
    mask = f"maps/{map_token}.png"
    atomic_write_bytes(root / mask, cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes())
    t["map"] = [
        {
            "token": map_token,
            "log_tokens": [r["token"] for r in t["log"]],
            "category": "semantic_prior",
            "filename": mask,
        }
    ]
    folder, staging = root / version, root / INCOMPLETE / version
    shutil.rmtree(staging, ignore_errors=True)  # an interrupted export's tables
    for name in TABLES:
        atomic_write_bytes(staging / f"{name}.json", json.dumps(t[name], indent=0).encode())
    val = [s.name for s in scenes if s.name.startswith(VAL_PREFIX)]
    splits = {
        SPLIT_NAMES["train"]: [s.name for s in scenes if s.name not in set(val)],
        SPLIT_NAMES["val"]: val,
    }
    atomic_write_bytes(staging / SPLITS_FILE, json.dumps(splits, indent=1).encode())
    # Every table at once, or none: a reader never finds some tables (or no splits.json).
    if folder.is_dir():
        folder.rmdir()  # empty (an OSError otherwise): no dataset's tables are replaced
    os.replace(staging, folder)
    shutil.rmtree(root / INCOMPLETE)
    return folder
