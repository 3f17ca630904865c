"""Set losses: focal loss and cost against hand formulas, Hungarian matching, denoising."""

from __future__ import annotations

import math

import pytest
import torch

from sparsekit.model.boxes import decode_boxes, encode_boxes
from sparsekit.model.config import DETR3D_CODE_WEIGHTS, LossConfig
from sparsekit.model.losses import (
    Targets,
    denoise_loss,
    denoise_queries,
    focal_cost,
    hungarian_match,
    set_loss,
    sigmoid_focal_loss,
)

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def test_focal_loss_of_one_positive_and_one_negative_matches_the_formula() -> None:
    logits = torch.tensor([[0.5, -1.0]])
    targets = torch.tensor([[1.0, 0.0]])
    p1, p2 = 1 / (1 + math.exp(-0.5)), 1 / (1 + math.exp(1.0))
    positive = -0.25 * (1 - p1) ** 2 * math.log(p1)
    negative = -0.75 * p2**2 * math.log(1 - p2)
    value = sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0)
    assert math.isclose(float(value), positive + negative, rel_tol=1e-6)


def test_focal_cost_is_positive_minus_negative_focal_term_of_the_target_class() -> None:
    logits = torch.tensor([[2.0, -3.0]])
    p = torch.sigmoid(logits)[0, 1]
    pos = -0.25 * (1 - p) ** 2 * torch.log(p)
    neg = -0.75 * p**2 * torch.log(1 - p)
    cost = focal_cost(logits, torch.tensor([1]), alpha=0.25, gamma=2.0)
    assert torch.allclose(cost, (pos - neg).view(1, 1), atol=1e-6)


def box(x: float, y: float) -> list[float]:
    return [x, y, 0.5, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]


def test_matching_pairs_each_target_with_the_prediction_on_top_of_it() -> None:
    gt = Targets(
        labels=torch.tensor([0, 5]), boxes=encode_boxes(torch.tensor([box(10, 0), box(-5, 3)]))
    )
    pred = encode_boxes(torch.tensor([box(-5.2, 3.1), box(30, 30), box(10.1, 0.2)]))
    logits = torch.zeros(3, 10)
    rows, cols = hungarian_match(logits, pred, gt, LossConfig())
    assert rows.tolist() == [0, 2]
    assert cols.tolist() == [1, 0]


def test_matching_follows_the_class_when_boxes_are_equally_close() -> None:
    gt = Targets(labels=torch.tensor([3]), boxes=encode_boxes(torch.tensor([box(10, 0)])))
    pred = encode_boxes(torch.tensor([box(10, 0), box(10, 0)]))
    logits = torch.full((2, 10), -4.0)
    logits[1, 3] = 4.0
    rows, cols = hungarian_match(logits, pred, gt, LossConfig())
    assert rows.tolist() == [1] and cols.tolist() == [0]


def test_set_loss_of_a_perfect_box_is_zero_l1_and_normalised_by_the_targets() -> None:
    cfg = LossConfig()
    boxes = encode_boxes(torch.tensor([[box(10, 0), box(20, 20)]]))
    gt = Targets(labels=torch.tensor([2]), boxes=boxes[0, :1])
    logits = torch.full((1, 2, 10), -3.0)
    logits[0, 0, 2] = 3.0
    losses, matches = set_loss(logits, boxes, [gt], cfg, num_gt=1.0)
    assert matches[0][0].tolist() == [0]
    assert float(losses["l1"]) == 0.0
    targets = torch.zeros(2, 10)
    targets[0, 2] = 1.0
    expected = cfg.cls_weight * sigmoid_focal_loss(logits[0], targets, 0.25, 2.0)
    assert torch.allclose(losses["cls"], expected)


@pytest.mark.parametrize(("weights", "vx"), [(None, 1.0), (DETR3D_CODE_WEIGHTS, 0.2)])
def test_l1_loss_weighs_velocity_by_its_code_weight(weights, vx) -> None:
    """StreamPETR's weights (the default) count velocity fully, DETR3D's at a fifth."""
    cfg = LossConfig() if weights is None else LossConfig(code_weights=weights)
    gt_box = torch.tensor([box(10, 0)])
    pred_box = gt_box.clone()
    pred_box[0, 7] = 1.0  # 1 m/s off in vx
    gt = Targets(labels=torch.tensor([0]), boxes=encode_boxes(gt_box))
    losses, _ = set_loss(torch.zeros(1, 1, 10), encode_boxes(pred_box)[None], [gt], cfg, 1.0)
    assert math.isclose(float(losses["l1"]), cfg.l1_weight * vx, rel_tol=1e-6)


def test_samples_without_targets_give_a_background_only_loss() -> None:
    gt = Targets(labels=torch.zeros(0, dtype=torch.long), boxes=torch.zeros(0, 10))
    losses, matches = set_loss(
        torch.zeros(1, 3, 10), torch.zeros(1, 3, 10), [gt], LossConfig(), 1.0
    )
    assert matches[0][0].numel() == 0
    assert float(losses["l1"]) == 0.0 and float(losses["cls"]) > 0.0


def test_encoding_round_trips_boxes() -> None:
    boxes = torch.tensor([[1.0, -2.0, 0.5, 4.0, 2.0, 1.5, 2.5, 3.0, -1.0]])
    assert torch.allclose(decode_boxes(encode_boxes(boxes)), boxes, atol=1e-6)


def test_denoising_queries_stay_near_their_targets_in_separate_groups() -> None:
    targets = [
        Targets(
            labels=torch.tensor([1, 4]), boxes=encode_boxes(torch.tensor([box(10, 0), box(0, 8)]))
        ),
        Targets(labels=torch.tensor([7]), boxes=encode_boxes(torch.tensor([box(-3, -3)]))),
    ]
    gen = torch.Generator().manual_seed(0)
    ref, labels, boxes, mask = denoise_queries(targets, groups=3, noise=1.0, pc_range=PC_RANGE,
                                               generator=gen)  # fmt: skip
    assert ref.shape == (2, 6, 3) and labels.shape == (2, 6) and mask.shape == (6, 6)
    # Group g holds slots 2g and 2g + 1; the second sample pads its second slot of each group.
    assert labels[1, 1::2].tolist() == [-2, -2, -2]
    assert set(labels[0, 0::2].tolist()) <= {1, -1}
    offset = (ref[0, 0::2] - boxes[0, 0::2, :3]).abs()
    assert bool((offset <= torch.tensor([2.0, 1.0, 0.75]) + 1e-5).all())  # half of l, w, h
    assert not mask[0, 1] and mask[0, 2] and mask[5, 0]


def test_denoising_loss_ignores_padding_and_regresses_positives_only() -> None:
    labels = torch.tensor([[2, -1, -2]])
    target = torch.zeros(1, 3, 10)
    pred = torch.zeros(1, 3, 10)
    pred[0, 1, 0] = 5.0  # a negative's box error does not count
    logits = torch.zeros(1, 3, 10)
    losses = denoise_loss(logits, pred, labels, target, LossConfig())
    assert float(losses["dn_l1"]) == 0.0
    cls_targets = torch.zeros(2, 10)
    cls_targets[0, 2] = 1.0
    expected = 2.0 * sigmoid_focal_loss(torch.zeros(2, 10), cls_targets, 0.25, 2.0)
    assert torch.allclose(losses["dn_cls"], expected)


def test_crowded_scenes_get_fewer_denoising_groups_within_the_budget() -> None:
    boxes = encode_boxes(torch.tensor([box(float(i), 0.0) for i in range(8)]))
    targets = [Targets(labels=torch.zeros(8, dtype=torch.long), boxes=boxes)]
    ref, labels, _, mask = denoise_queries(targets, groups=10, noise=1.0, pc_range=PC_RANGE,
                                           budget=20)  # fmt: skip
    assert ref.shape == (1, 16, 3) and mask.shape == (16, 16)  # 2 groups of 8
