"""Writing sparsekit boxes as nuScenes submission and ground-truth files.

sparsekit boxes are rows `[x, y, z, l, w, h, yaw, vx, vy]` in the ego frame (see
`sparsekit.classes`); the files are in the global frame: centre `global_from_ego @ [x, y, z, 1]`,
size `[w, l, h]`, rotation the quaternion `[w, x, y, z]` of `R_ego @ Rz(yaw)`, and velocity
`R_ego @ [vx, vy, 0]` cut to x, y (the velocity is over the ground, expressed in ego axes).
The nuScenes reader's ego-frame headings and velocities are those this maps back onto the
annotations' (`nuscenes_reader.ground_from_global`), also under a tilted ego pose.
Ground-truth files also get `ego_poses`, so the class ranges and RA metrics apply.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sparsekit.atomic import atomic_write_text
from sparsekit.classes import DETECTION_CLASSES

# Attribute of a box that moves faster than this (m/s) or not, the usual default for
# detectors without an attribute head.
MOVING_SPEED = 0.2
_MOVING = {
    "car": "vehicle.moving",
    "truck": "vehicle.moving",
    "bus": "vehicle.moving",
    "trailer": "vehicle.moving",
    "construction_vehicle": "vehicle.moving",
    "pedestrian": "pedestrian.moving",
    "motorcycle": "cycle.with_rider",
    "bicycle": "cycle.with_rider",
}
_STILL = {
    "car": "vehicle.parked",
    "truck": "vehicle.parked",
    "bus": "vehicle.stopped",
    "trailer": "vehicle.parked",
    "construction_vehicle": "vehicle.parked",
    "pedestrian": "pedestrian.standing",
    "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider",
}


def default_attributes(labels: np.ndarray, velocity: np.ndarray) -> list[str]:
    """An attribute per box from its class and speed ("" for cones and barriers)."""
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    names = [DETECTION_CLASSES[c] for c in np.asarray(labels, dtype=int)]
    return [
        (_MOVING if v > MOVING_SPEED else _STILL).get(n, "")
        for n, v in zip(names, speed, strict=True)
    ]


def to_global(boxes: np.ndarray, global_from_ego: np.ndarray) -> dict[str, np.ndarray]:
    """Global translation `(N, 3)`, size `[w, l, h]` `(N, 3)`, rotation `[w, x, y, z]` `(N, 4)`
    and velocity `(N, 2)` of ego-frame box rows `(N, 9)`."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 9)
    pose = np.asarray(global_from_ego, dtype=float)
    rot = pose[:3, :3]
    translation = boxes[:, :3] @ rot.T + pose[:3, 3]
    yaw = Rotation.from_euler("z", boxes[:, 6:7])
    quat = (Rotation.from_matrix(rot) * yaw).as_quat(scalar_first=True).reshape(-1, 4)
    velocity = np.column_stack([boxes[:, 7:9], np.zeros(len(boxes))]) @ rot.T
    return {
        "translation": translation,
        "size": boxes[:, [4, 3, 5]],
        "rotation": quat,
        "velocity": velocity[:, :2],
    }


def submission_boxes(
    sample_token: str,
    boxes: np.ndarray,
    labels: np.ndarray,
    scores: np.ndarray,
    global_from_ego: np.ndarray,
    attributes: Sequence[str] | None = None,
) -> list[dict]:
    """Submission boxes of one sample from ego-frame rows `(N, 9)`, class ids and scores.

    `attributes` defaults to `default_attributes` (moving or not by speed).
    """
    g = to_global(boxes, global_from_ego)
    labels = np.asarray(labels, dtype=int).reshape(-1)
    attrs = default_attributes(labels, g["velocity"]) if attributes is None else attributes
    return [
        {
            "sample_token": sample_token,
            "translation": g["translation"][i].tolist(),
            "size": g["size"][i].tolist(),
            "rotation": g["rotation"][i].tolist(),
            "velocity": g["velocity"][i].tolist(),
            "detection_name": DETECTION_CLASSES[labels[i]],
            "detection_score": float(scores[i]),
            "attribute_name": attrs[i],
        }
        for i in range(len(labels))
    ]


def gt_boxes(
    sample_token: str,
    boxes: np.ndarray,
    labels: np.ndarray,
    global_from_ego: np.ndarray,
    attributes: Sequence[str] | None = None,
    num_pts: Sequence[int] | np.ndarray | None = None,
    relevant: Sequence[bool] | np.ndarray | None = None,
) -> list[dict]:
    """Ground-truth boxes of one sample, as `submission_boxes` without scores and with the
    optional `num_pts` (0 means not evaluated) and nuScenes-R `relevant` flags."""
    out = submission_boxes(
        sample_token, boxes, labels, np.zeros(len(labels)), global_from_ego, attributes
    )
    for i, b in enumerate(out):
        del b["detection_score"]
        if num_pts is not None:
            b["num_pts"] = int(num_pts[i])
        if relevant is not None:
            b["relevant"] = bool(relevant[i])
    return out


def ego_pose_entry(global_from_ego: np.ndarray) -> dict[str, list[float]]:
    """The `ego_poses` entry of a sample: translation and quaternion `[w, x, y, z]`."""
    pose = np.asarray(global_from_ego, dtype=float)
    quat = Rotation.from_matrix(pose[:3, :3]).as_quat(scalar_first=True)
    return {"translation": pose[:3, 3].tolist(), "rotation": quat.tolist()}


def write_submission(
    path: str | Path, results: Mapping[str, list[dict]], meta: Mapping | None = None
) -> Path:
    """Write a submission file `{"meta", "results"}`; `meta` defaults to camera-only."""
    meta = (
        {
            "use_camera": True,
            "use_lidar": False,
            "use_radar": False,
            "use_map": False,
            "use_external": False,
        }
        if meta is None
        else dict(meta)
    )
    return _write(path, {"meta": meta, "results": dict(results)})


def write_gt(
    path: str | Path,
    results: Mapping[str, list[dict]],
    global_from_ego: Mapping[str, np.ndarray],
    meta: Mapping | None = None,
    bike_racks: Mapping[str, list[dict]] | None = None,
) -> Path:
    """Write a ground-truth file: boxes per sample, each sample's ego pose (4x4) and, where
    given, the samples' bicycle racks (`{"translation", "size", "rotation"}`, global; samples
    without one are left out)."""
    poses = {t: ego_pose_entry(global_from_ego[t]) for t in results}
    data = {"meta": dict(meta or {}), "results": dict(results), "ego_poses": poses}
    if bike_racks is not None:
        data["bike_racks"] = {t: list(r) for t, r in bike_racks.items() if r and t in results}
    return _write(path, data)


def _write(path: str | Path, obj: dict) -> Path:
    path = Path(path)
    # NaN velocities are legal in nuScenes files; json writes them as NaN, which json reads.
    # Atomically: a kill mid-write leaves the earlier file (or none), never a truncated one.
    atomic_write_text(path, json.dumps(obj))
    return path
