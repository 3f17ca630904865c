"""Post-processing: the best boxes of each sample, in the nuScenes submission format.

As DETR3D's NMS-free coder: sigmoid scores of every (query, class) pair, the top `max_boxes`
pairs, each a box of that class. Boxes move from the ego frame to the global frame with the ego
pose; the attribute is the class's usual one, moving or not by speed (mmdet3d's rule).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval import export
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
    """Ego-frame boxes `[n, 9]` of one sample as nuScenes submission dicts, global frame
    (`sparsekit.eval.export` does the conversion), with `attribute_for` attributes.

    Args:
        ego_pose: `[4, 4]` global-from-ego.
    """
    rows = boxes.detach().to(torch.float64).cpu().numpy()
    ids = labels.detach().cpu().numpy().astype(int)
    # A rotation keeps speeds, so the ego-frame speed decides the attribute.
    speed = np.hypot(rows[:, 7], rows[:, 8])
    attributes = [
        attribute_for(DETECTION_CLASSES[c], float(v)) for c, v in zip(ids, speed, strict=True)
    ]
    return export.submission_boxes(
        sample_token,
        rows,
        ids,
        scores.detach().float().cpu().numpy(),
        ego_pose.detach().to(torch.float64).cpu().numpy(),
        attributes,
    )


__all__ = ["MOVING_SPEED", "attribute_for", "submission_boxes", "top_boxes"]
