"""Hand-computed cases of the nuScenes detection metrics."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from eval_builders import box, files

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError
from sparsekit.eval.detection import evaluate
from sparsekit.eval.filters import SkippedBoxesWarning


def test_one_perfect_prediction_scores_ap_1_for_its_class_and_0_elsewhere():
    b = box("s0", 10, 5, "pedestrian", attribute="pedestrian.moving", velocity=(1, 0))
    m = evaluate(*files([b | {"num_pts": 3}], [b | {"detection_score": 0.5}]))
    assert m["label_aps"]["pedestrian"] == {
        "0.5": pytest.approx(1),
        "1.0": pytest.approx(1),
        "2.0": pytest.approx(1),
        "4.0": pytest.approx(1),
    }
    assert all(m["mean_dist_aps"][c] == 0 for c in DETECTION_CLASSES if c != "pedestrian")
    assert m["mAP"] == pytest.approx(0.1)
    assert m["label_tp_errors"]["pedestrian"] == {k: 0.0 for k in m["tp_errors"]}
    # Classes without ground truth have TP errors 1, which count in the means.
    assert m["mATE"] == pytest.approx(0.9)
    assert m["NDS"] == pytest.approx((5 * 0.1 + 5 * 0.1) / 10 + 0.0, abs=0.02)


def test_known_precision_recall_curve_gives_the_hand_computed_ap():
    # 3 cars; ranked predictions TP, FP, TP, FP: recall 1/3, 1/3, 2/3, 2/3 and precision 1, 1/2,
    # 2/3, 1/2. On the grid: precision 1 up to recall 0.33, the line from (1/3, 1/2) to
    # (2/3, 2/3) from 0.34 to 0.66, 0 above. Points 11..100 of max(p - 0.1, 0): 23 x 0.9 +
    # sum over k = 34..66 of (0.4 + (k/100 - 1/3) / 2) = 20.7 + 15.95; AP = 36.65 / 90 / 0.9.
    gts = [box("s0", x, 0) for x in (0, 10, 20)]
    preds = [
        box("s0", 0, 0, score=0.9),
        box("s0", 5, 5, score=0.8),
        box("s0", 10, 0, score=0.7),
        box("s0", 30, 5, score=0.6),
    ]
    m = evaluate(*files(gts, preds))
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(36.65 / 81, abs=1e-12)


def test_match_is_strictly_below_the_threshold():
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 1.0, 0, score=0.5)]))
    assert m["label_aps"]["car"]["1.0"] == 0 and m["label_aps"]["car"]["2.0"] > 0.99


def test_barrier_orientation_has_period_pi_and_no_attribute_or_velocity_error():
    gt = box("s0", 5, 0, "barrier", yaw=0.0)
    m = evaluate(*files([gt], [box("s0", 5, 0, "barrier", yaw=math.pi - 0.1, score=0.9)]))
    assert m["label_tp_errors"]["barrier"]["orient_err"] == pytest.approx(0.1)
    assert math.isnan(m["label_tp_errors"]["barrier"]["vel_err"])
    assert math.isnan(m["label_tp_errors"]["barrier"]["attr_err"])
    car = evaluate(
        *files([box("s0", 5, 0, yaw=0.0)], [box("s0", 5, 0, yaw=math.pi - 0.1, score=0.9)])
    )
    assert car["label_tp_errors"]["car"]["orient_err"] == pytest.approx(math.pi - 0.1)


def test_traffic_cones_have_only_translation_and_scale_errors():
    m = evaluate(
        *files([box("s0", 5, 0, "traffic_cone")], [box("s0", 5.5, 0, "traffic_cone", score=0.9)])
    )
    errors = m["label_tp_errors"]["traffic_cone"]
    assert errors["trans_err"] == pytest.approx(0.5) and errors["scale_err"] == 0
    assert all(math.isnan(errors[k]) for k in ("orient_err", "vel_err", "attr_err"))


def test_scale_error_is_one_minus_the_aligned_iou():
    m = evaluate(
        *files([box("s0", 0, 0, size=(2, 4, 1))], [box("s0", 0, 0, size=(1, 4, 2), score=0.9)])
    )
    # Intersection 1 x 4 x 1 = 4, union 8 + 8 - 4 = 12.
    assert m["label_tp_errors"]["car"]["scale_err"] == pytest.approx(1 - 4 / 12)


def test_classes_without_predictions_or_ground_truth_score_ap_0():
    m = evaluate(*files([box("s0", 0, 0, "bus")], []))
    assert all(v == 0 for v in m["mean_dist_aps"].values())
    assert m["mAP"] == 0 and m["mATE"] == 1


def test_a_sample_may_hold_500_predictions_but_not_501():
    preds = [box("s0", i / 20, 0, score=0.5) for i in range(500)]
    evaluate(*files([box("s0", 0, 0)], preds))
    with pytest.raises(UserError, match="501 boxes; at most 500 per sample") as err:
        evaluate(*files([box("s0", 0, 0)], [*preds, box("s0", 0, 1, score=0.1)]))
    assert err.value.key == "results.s0"


def test_ground_truth_without_points_is_dropped_with_a_warning():
    gts = [box("s0", 0, 0, num_pts=0), box("s0", 10, 0, num_pts=4)]
    with pytest.warns(
        SkippedBoxesWarning, match="1 of 2 ground-truth boxes .* 1 with num_pts == 0"
    ):
        m = evaluate(*files(gts, [box("s0", 10, 0, score=0.9)]))
    assert m["num_gt"] == 1 and m["mean_dist_aps"]["car"] == pytest.approx(1)


def test_boxes_beyond_their_class_range_are_dropped_on_both_sides_with_a_warning():
    gts = [box("s0", 35, 0, "pedestrian"), box("s0", 49, 0, "car")]
    preds = [box("s0", 35, 0, "pedestrian", score=0.9), box("s0", 0, 45, "pedestrian", score=0.8)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = evaluate(*files(gts, preds))
    messages = [str(w.message) for w in caught]
    assert any(
        "1 of 2 predicted boxes" in s and "1 beyond their class range" in s for s in messages
    )
    assert m["num_gt"] == 2 and m["num_pred"] == 1
    assert m["mean_dist_aps"]["pedestrian"] == pytest.approx(1)


def test_box_ego_translation_gives_the_class_ranges_without_ego_poses():
    gt = box("s0", 100, 0, "traffic_cone", ego_translation=[29.9, 0, 0])
    far = box("s0", 100, 0, "traffic_cone", ego_translation=[30.0, 0, 0])
    gt_file, pred_file = files([gt, far], [gt | {"detection_score": 0.5}])
    del gt_file["ego_poses"]
    with pytest.warns(SkippedBoxesWarning, match="1 beyond their class range"):
        m = evaluate(gt_file, pred_file)
    assert m["num_gt"] == 1


def test_predictions_without_ego_translation_are_an_error_when_ground_truth_has_it():
    gt = box("s0", 1, 0, ego_translation=[1, 0, 0])
    gt_file, pred_file = files([gt], [box("s0", 1, 0, score=0.5)])
    del gt_file["ego_poses"]
    with pytest.raises(UserError, match="lack ego_translation"):
        evaluate(gt_file, pred_file)


def test_cycles_in_a_bike_rack_are_not_evaluated():
    rack = {
        "translation": [10.0, 0.0, 1.0],
        "size": [2.0, 6.0, 2.0],
        "rotation": [math.cos(0.25), 0, 0, math.sin(0.25)],
    }
    gt_file, pred_file = files(
        [box("s0", 12, 1, "bicycle"), box("s0", 12, 1, "car"), box("s0", 0, 5, "bicycle")], []
    )
    gt_file["bike_racks"] = {"s0": [rack]}
    with pytest.warns(SkippedBoxesWarning, match="1 cycles in a bike rack"):
        m = evaluate(gt_file, pred_file)
    assert m["num_gt"] == 2


def test_unnormalised_quaternions_give_the_same_yaw():
    gt = box("s0", 0, 0, yaw=0.3)
    pred = box("s0", 0, 0, score=0.9)
    pred["rotation"] = (3 * np.array(box("s0", 0, 0, yaw=0.5)["rotation"])).tolist()
    m = evaluate(*files([gt], [pred]))
    assert m["label_tp_errors"]["car"]["orient_err"] == pytest.approx(0.2)


def test_empty_files_score_zero_without_error():
    m = evaluate(*files([], [], tokens=("s0", "s1")))
    assert m["mAP"] == 0 and m["NDS"] == 0 and m["num_gt"] == 0


def test_predictions_on_a_set_without_ground_truth_score_zero():
    m = evaluate(*files([], [box("s0", 1, 0, score=0.5), box("s0", 3, 0, "bus", score=0.2)]))
    assert m["mAP"] == 0 and m["num_pred"] == 2
