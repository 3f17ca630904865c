"""Post-processing into the nuScenes submission format."""

from __future__ import annotations

import math

import torch

from sparsekit.model.boxes import encode_boxes
from sparsekit.model.postprocess import (
    attribute_for,
    circle_nms,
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


def test_circle_nms_is_greedy_class_wise_and_includes_the_radius() -> None:
    # Sorted by score. Box 1 (car) is 1.0 m from box 0: dropped at radius 1 (<=). Box 2 is
    # 0.8 m from box 1 but 1.8 m from box 0: box 1 fell, so box 2 stays (a dropped box
    # suppresses nothing). Box 3 sits on box 0 but is a pedestrian. Box 4 is 1.2 m from 0.
    centres = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.8, 0.0], [0.0, 0.0], [0.0, 1.2]])
    labels = torch.tensor([0, 0, 0, 8, 0])
    assert circle_nms(centres, labels, 1.0).tolist() == [True, False, True, True, True]
    # At 0.99 m box 1 stays, and then it is box 1 that drops box 2.
    assert circle_nms(centres, labels, 0.99).tolist() == [True, True, False, True, True]
    # Radius 1.25: box 4 falls too; box 2 is 1.8 m from box 0 (the only car kept before it).
    assert circle_nms(centres, labels, 1.25).tolist() == [True, False, True, True, False]
    assert circle_nms(centres, labels, 0.0).tolist() == [True] * 5


def test_top_boxes_with_nms_fill_the_slots_suppressed_boxes_leave() -> None:
    # Queries 0 and 1 are one car found twice (0.5 m apart), query 2 another car 10 m away.
    logits = torch.full((3, 10), -9.0)
    logits[0, 0], logits[1, 0], logits[2, 0] = 3.0, 2.0, 1.0
    centres = [[0.0, 0.0], [0.5, 0.0], [10.0, 0.0]]
    boxes = encode_boxes(torch.tensor([[x, y, 0, 4, 2, 1.5, 0, 0, 0] for x, y in centres]))
    scores, labels, decoded = top_boxes(logits, boxes, max_boxes=2, nms_radius=1.5)
    assert decoded[:, 0].tolist() == [0.0, 10.0] and labels.tolist() == [0, 0]
    assert torch.allclose(scores, torch.sigmoid(torch.tensor([3.0, 1.0])))
    # Without NMS the duplicate takes the second slot.
    assert top_boxes(logits, boxes, max_boxes=2)[2][:, 0].tolist() == [0.0, 0.5]


def test_attributes_follow_speed_as_is_common_practice() -> None:
    assert attribute_for("car", 0.0) == "vehicle.parked"
    assert attribute_for("bus", 0.0) == "vehicle.stopped"
    assert attribute_for("pedestrian", 0.0) == "pedestrian.standing"
    assert attribute_for("pedestrian", 1.0) == "pedestrian.moving"
    assert attribute_for("bicycle", 2.0) == "cycle.with_rider"
    assert attribute_for("motorcycle", 0.0) == "cycle.without_rider"
    assert attribute_for("barrier", 5.0) == "" and attribute_for("traffic_cone", 0.0) == ""
