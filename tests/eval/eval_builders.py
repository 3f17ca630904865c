"""Builders of nuScenes-format boxes and files shared by the evaluation tests."""

from __future__ import annotations

import math

import numpy as np

from sparsekit.classes import DETECTION_CLASSES

ATTRS = {
    "car": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "pedestrian": ["pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
}


def box(
    token: str,
    x: float,
    y: float,
    name: str = "car",
    *,
    yaw: float = 0.0,
    size=(2.0, 4.0, 1.5),
    velocity=(0.0, 0.0),
    attribute: str = "",
    score=None,
    **extra,
):
    """One box dict; `score` makes it a prediction."""
    b = {
        "sample_token": token,
        "translation": [float(x), float(y), 1.0],
        "size": [float(s) for s in size],
        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
        "velocity": [float(v) for v in velocity],
        "detection_name": name,
        "attribute_name": attribute,
    }
    if score is not None:
        b["detection_score"] = float(score)
    return b | extra


def random_files(
    seed: int,
    n_samples: int = 12,
    gt_per_sample: int = 12,
    pred_per_sample: int = 30,
    ego: bool = True,
) -> tuple[dict, dict]:
    """Seeded GT and predictions with every hard case: duplicates, score and distance ties,
    classes with no ground truth, NaN velocities, missing attributes, tilted quaternions."""
    rng = np.random.default_rng(seed)
    # Classes 0..7 get ground truth; some seeds leave some of them out.
    gt_classes = list(DETECTION_CLASSES[:8]) if seed % 2 else list(DETECTION_CLASSES)
    gt_results, pred_results, poses = {}, {}, {}
    for s in range(n_samples):
        token = f"sample{s:03d}"
        ego_xy = rng.uniform(-500, 500, 2)
        poses[token] = {"translation": [*ego_xy.tolist(), 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
        gts = []
        for _ in range(gt_per_sample):
            name = str(rng.choice(gt_classes))
            # Coarse grid: many equal distances between boxes.
            xy = ego_xy + np.round(rng.uniform(-55, 55, 2) * 2) / 2
            attr = str(rng.choice([*ATTRS.get(name, [""]), ""]))
            vel = rng.normal(0, 3, 2) if rng.random() > 0.1 else [math.nan, math.nan]
            gts.append(
                box(
                    token,
                    *xy,
                    name,
                    yaw=rng.uniform(-math.pi, math.pi),
                    size=rng.uniform(0.5, 5, 3),
                    velocity=vel,
                    attribute=attr,
                    num_pts=int(rng.choice([0, 1, 5, 20], p=[0.1, 0.2, 0.3, 0.4])),
                )
            )
        preds = []
        for g in gts:
            for _ in range(int(rng.choice([0, 1, 1, 2]))):
                xy = np.array(g["translation"][:2]) + np.round(rng.normal(0, 1.2, 2) * 4) / 4
                name = (
                    g["detection_name"]
                    if rng.random() > 0.1
                    else str(rng.choice(DETECTION_CLASSES))
                )
                attr = str(rng.choice([*ATTRS.get(name, [""]), ""]))
                preds.append(
                    box(
                        token,
                        *xy,
                        name,
                        yaw=rng.uniform(-math.pi, math.pi),
                        size=np.array(g["size"]) * rng.uniform(0.7, 1.3, 3),
                        velocity=rng.normal(0, 3, 2),
                        attribute=attr,
                        score=round(rng.random(), 1),
                    )
                )
        while len(preds) < pred_per_sample:
            xy = ego_xy + rng.uniform(-55, 55, 2)
            preds.append(
                box(
                    token,
                    *xy,
                    str(rng.choice(DETECTION_CLASSES)),
                    score=round(rng.random(), 1),
                    size=rng.uniform(0.5, 5, 3),
                )
            )
        # A tilted, unnormalised quaternion: yaw must come from the rotated x axis.
        preds[0]["rotation"] = [2.0, 0.3, -0.2, 0.9]
        rng.shuffle(preds)
        gt_results[token], pred_results[token] = gts, preds
    gt = {"meta": {}, "results": gt_results}
    if ego:
        gt["ego_poses"] = poses
    return gt, {"meta": {"use_camera": True}, "results": pred_results}


POSE = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}


def files(gt_boxes, pred_boxes, tokens=("s0",)):
    """A ground-truth file (identity ego poses) and a submission of the boxes, per sample."""
    gt = {"meta": {}, "results": {t: [] for t in tokens}, "ego_poses": {t: POSE for t in tokens}}
    pred = {"meta": {}, "results": {t: [] for t in tokens}}
    for b in gt_boxes:
        gt["results"][b["sample_token"]].append(b)
    for b in pred_boxes:
        pred["results"][b["sample_token"]].append(b)
    return gt, pred
