"""Post-processing into the nuScenes submission format."""

from __future__ import annotations

import math

import torch

from sparsekit.model.boxes import encode_boxes
from sparsekit.model.postprocess import (
    attribute_for,
    submission_boxes,
    top_boxes,
)


def ego_pose(x: float, y: float, yaw: float) -> torch.Tensor:
    pose = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    pose[:2, :2] = torch.tensor([[c, -s], [s, c]])
    pose[:3, 3] = torch.tensor([x, y, 0.5])
    return pose


def test_boxes_move_to_the_global_frame_with_size_as_w_l_h() -> None:
    box = torch.tensor([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0, 3.0, 0.0]])
    [out] = submission_boxes(torch.tensor([0.9]), torch.tensor([0]), box,
                             ego_pose(100.0, 50.0, math.pi / 2), "tok")  # fmt: skip
    # 10 m ahead of an ego facing global +y at (100, 50): global (100, 60).
    assert out["translation"] == [100.0, 60.0, 1.5]
    assert out["size"] == [2.0, 4.0, 1.5]
    assert all(
        math.isclose(a, b, abs_tol=1e-9)
        for a, b in zip(
            out["rotation"], [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], strict=True
        )
    )
    assert all(
        math.isclose(a, b, abs_tol=1e-9) for a, b in zip(out["velocity"], [0.0, 3.0], strict=True)
    )
    assert out["detection_name"] == "car" and out["attribute_name"] == "vehicle.moving"
    assert out["sample_token"] == "tok" and math.isclose(out["detection_score"], 0.9, rel_tol=1e-6)


def test_top_boxes_rank_every_query_class_pair() -> None:
    logits = torch.full((3, 10), -9.0)
    logits[0, 4] = 2.0
    logits[2, 1] = 3.0
    logits[2, 7] = 1.0
    boxes = encode_boxes(torch.tensor([[float(i), 0, 0, 1, 1, 1, 0, 0, 0] for i in range(3)]))
    scores, labels, decoded = top_boxes(logits, boxes, max_boxes=3)
    assert labels.tolist() == [1, 4, 7]
    assert decoded[:, 0].tolist() == [2.0, 0.0, 2.0]
    assert torch.allclose(scores, torch.sigmoid(torch.tensor([3.0, 2.0, 1.0])))
    assert len(top_boxes(logits, boxes, max_boxes=300)[0]) == 30


def test_attributes_follow_speed_as_is_common_practice() -> None:
    assert attribute_for("car", 0.0) == "vehicle.parked"
    assert attribute_for("bus", 0.0) == "vehicle.stopped"
    assert attribute_for("pedestrian", 0.0) == "pedestrian.standing"
    assert attribute_for("pedestrian", 1.0) == "pedestrian.moving"
    assert attribute_for("bicycle", 2.0) == "cycle.with_rider"
    assert attribute_for("motorcycle", 0.0) == "cycle.without_rider"
    assert attribute_for("barrier", 5.0) == "" and attribute_for("traffic_cone", 0.0) == ""
