"""Post-processing: the best boxes of each sample, in the nuScenes submission format.

As DETR3D's NMS-free coder: sigmoid scores of every (query, class) pair, the top `max_boxes`
pairs, each a box of that class; optionally (`[model] nms_radius`) a class-wise circle NMS on
the bird's-eye-view centres first, as CenterPoint's. Boxes move from the ego frame to the global
frame with the ego pose; the attribute is the class's usual one, moving or not by speed
(mmdet3d's rule).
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


# With NMS, the candidates are this many times `max_boxes` best pairs, so that boxes it
# suppresses leave room for the next ones.
NMS_CANDIDATES = 3


def circle_nms(centres: Tensor, labels: Tensor, radius: float) -> Tensor:
    """Greedy class-wise NMS on bird's-eye-view centres, for boxes sorted by falling score.

    Walking down the scores, a box is dropped when a box of its class kept before it lies
    within `radius` metres (centre distance in x-y, `<=`); a dropped box suppresses nothing.
    This is CenterPoint's circle NMS, with the radius in metres (CenterPoint compares its
    `min_radius` with the squared distance).

    Args:
        centres: `[n, 2]` x-y centres, in falling order of score.
        labels: `[n]` class ids.

    Returns:
        `[n]` bool, True for the boxes kept.
    """
    n = centres.shape[0]
    if n < 2 or radius <= 0:
        return torch.ones(n, dtype=torch.bool, device=centres.device)
    c = centres.double()
    close = (torch.cdist(c, c) <= radius) & (labels[:, None] == labels[None, :])
    # The walk on the host: on a GPU each step's test would wait for the device (a few hundred
    # a frame). [i, j]: an earlier box i within reach of a later box j.
    close = close.triu(1).cpu()
    keep = torch.ones(n, dtype=torch.bool)
    # Only a box with an earlier neighbour can fall; when the walk reaches it, whether each
    # earlier box was kept is already final.
    for j in close.any(0).nonzero().flatten().tolist():
        if bool((close[:j, j] & keep[:j]).any()):
            keep[j] = False
    return keep.to(centres.device)


def top_boxes(
    logits: Tensor, boxes: Tensor, max_boxes: int, nms_radius: float = 0.0
) -> tuple[Tensor, Tensor, Tensor]:
    """The best (query, class) pairs of one sample: scores `[n]`, labels `[n]`, boxes `[n, 9]`,
    in falling order of score.

    Args:
        logits: `[Q, K]` class logits.
        boxes: `[Q, 10]` encoded boxes, ego frame.
        nms_radius: metres of `circle_nms` among the `NMS_CANDIDATES * max_boxes` best pairs
            before the `max_boxes` best survivors are kept; 0 for none.
    """
    q, k = logits.shape
    scores = logits.sigmoid().flatten()
    wanted = max_boxes * (NMS_CANDIDATES if nms_radius > 0 else 1)
    top = scores.topk(min(wanted, scores.numel()))
    values, labels, decoded = top.values, top.indices % k, decode_boxes(boxes[top.indices // k])
    if nms_radius > 0:
        keep = circle_nms(decoded[:, :2], labels, nms_radius).nonzero().flatten()[:max_boxes]
        values, labels, decoded = values[keep], labels[keep], decoded[keep]
    return values, labels, decoded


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


__all__ = [
    "MOVING_SPEED",
    "NMS_CANDIDATES",
    "attribute_for",
    "circle_nms",
    "submission_boxes",
    "top_boxes",
]
