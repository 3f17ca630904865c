"""Post-processing: the best boxes of each sample, in the nuScenes submission format.

As DETR3D's NMS-free coder: sigmoid scores of every (query, class) pair, the top `max_boxes`
pairs, each a box of that class. Boxes move from the ego frame to the global frame with the ego
pose; the attribute is the class's usual one, moving or not by speed (mmdet3d's rule).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.model.boxes import decode_boxes

# Above this speed (m/s) a vehicle counts as moving and a cycle as ridden.
MOVING_SPEED = 0.2

_VEHICLES = {"car", "truck", "bus", "trailer", "construction_vehicle"}
_CYCLES = {"bicycle", "motorcycle"}
_DEFAULT_ATTRIBUTE = {
    "car": "vehicle.parked",
    "truck": "vehicle.parked",
    "bus": "vehicle.moving",
    "trailer": "vehicle.parked",
    "construction_vehicle": "vehicle.parked",
    "pedestrian": "pedestrian.moving",
    "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider",
    "traffic_cone": "",
    "barrier": "",
}


def attribute_for(name: str, speed: float) -> str:
    """The attribute nuScenes detectors conventionally report for a class at a speed."""
    if speed > MOVING_SPEED:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _CYCLES:
            return "cycle.with_rider"
    else:
        if name == "pedestrian":
            return "pedestrian.standing"
        if name == "bus":
            return "vehicle.stopped"
    return _DEFAULT_ATTRIBUTE[name]


def yaw_quaternion(yaw: float) -> list[float]:
    """Quaternion `[w, x, y, z]` of a rotation by `yaw` about +z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def matrix_quaternion(rot: Tensor) -> list[float]:
    """Unit quaternion `[w, x, y, z]` (w >= 0) of a rotation matrix `[3, 3]`."""
    m = rot.tolist()
    # Take the largest of the four squared components for a stable division.
    w2 = 1 + m[0][0] + m[1][1] + m[2][2]
    x2 = 1 + m[0][0] - m[1][1] - m[2][2]
    y2 = 1 - m[0][0] + m[1][1] - m[2][2]
    z2 = 1 - m[0][0] - m[1][1] + m[2][2]
    big = max(w2, x2, y2, z2)
    if big == w2:
        w = math.sqrt(w2) / 2
        q = [
            w,
            (m[2][1] - m[1][2]) / (4 * w),
            (m[0][2] - m[2][0]) / (4 * w),
            (m[1][0] - m[0][1]) / (4 * w),
        ]
    elif big == x2:
        x = math.sqrt(x2) / 2
        q = [
            (m[2][1] - m[1][2]) / (4 * x),
            x,
            (m[0][1] + m[1][0]) / (4 * x),
            (m[0][2] + m[2][0]) / (4 * x),
        ]
    elif big == y2:
        y = math.sqrt(y2) / 2
        q = [
            (m[0][2] - m[2][0]) / (4 * y),
            (m[0][1] + m[1][0]) / (4 * y),
            y,
            (m[1][2] + m[2][1]) / (4 * y),
        ]
    else:
        z = math.sqrt(z2) / 2
        q = [
            (m[1][0] - m[0][1]) / (4 * z),
            (m[0][2] + m[2][0]) / (4 * z),
            (m[1][2] + m[2][1]) / (4 * z),
            z,
        ]
    return q if q[0] >= 0 else [-v for v in q]


def quaternion_product(a: list[float], b: list[float]) -> list[float]:
    """Hamilton product `a * b` of quaternions `[w, x, y, z]` (rotation b, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def top_boxes(logits: Tensor, boxes: Tensor, max_boxes: int) -> tuple[Tensor, Tensor, Tensor]:
    """The best (query, class) pairs of one sample: scores `[n]`, labels `[n]`, boxes `[n, 9]`.

    Args:
        logits: `[Q, K]` class logits.
        boxes: `[Q, 10]` encoded boxes, ego frame.
    """
    q, k = logits.shape
    scores = logits.sigmoid().flatten()
    top = scores.topk(min(max_boxes, scores.numel()))
    return top.values, top.indices % k, decode_boxes(boxes[top.indices // k])


def submission_boxes(
    scores: Tensor, labels: Tensor, boxes: Tensor, ego_pose: Tensor, sample_token: str
) -> list[dict[str, Any]]:
    """Ego-frame boxes `[n, 9]` of one sample as nuScenes submission dicts, global frame.

    Args:
        ego_pose: `[4, 4]` global-from-ego.
    """
    pose = ego_pose.detach().to(torch.float64).cpu()
    b = boxes.detach().to(torch.float64).cpu()
    rot = pose[:3, :3]
    centre = b[:, :3] @ rot.T + pose[:3, 3]
    ego_rotation = matrix_quaternion(rot)
    vel = torch.cat([b[:, 7:9], torch.zeros(len(b), 1, dtype=b.dtype)], 1) @ rot.T
    out = []
    for i in range(len(b)):
        name = DETECTION_CLASSES[int(labels[i])]
        vx, vy = float(vel[i, 0]), float(vel[i, 1])
        out.append(
            {
                "sample_token": sample_token,
                "translation": [float(v) for v in centre[i]],
                "size": [float(b[i, 4]), float(b[i, 3]), float(b[i, 5])],
                "rotation": quaternion_product(ego_rotation, yaw_quaternion(float(b[i, 6]))),
                "velocity": [vx, vy],
                "detection_name": name,
                "detection_score": float(scores[i]),
                "attribute_name": attribute_for(name, math.hypot(vx, vy)),
            }
        )
    return out


__all__ = [
    "MOVING_SPEED",
    "attribute_for",
    "matrix_quaternion",
    "quaternion_product",
    "submission_boxes",
    "top_boxes",
    "yaw_quaternion",
]
