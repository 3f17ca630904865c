"""A fifth audit of the nuScenes devkit's detection evaluation: rules not pinned before.

Each case restates one rule of nuscenes-devkit with numbers worked out by hand:
`eval/detection/data_classes.py` (DetectionConfig.serialize, DetectionMetrics.serialize,
tp_scores), `eval/detection/evaluate.py` (the metrics_summary.json layout),
`eval/detection/algo.py` (accumulate's sort, calc_ap, calc_tp), `eval/common/utils.py`
(angle_diff), `eval/common/loaders.py` (load_prediction's box limit, add_center_dist).
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import pytest
from eval_builders import box, files

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError
from sparsekit.eval.detection import DETECTION_CVPR_2019, TP_METRICS, evaluate
from sparsekit.eval.filters import SkippedBoxesWarning


def quiet_evaluate(gt, pred, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        return evaluate(gt, pred, **kw)


# --- metrics_summary.json: DetectionMetrics.serialize ---------------------------------------


def test_the_summary_carries_the_config_in_the_devkits_cfg_layout():
    # DetectionMetrics.serialize writes 'cfg': DetectionConfig.serialize(), the detection_cvpr_2019
    # settings, which DetectionMetrics.deserialize reads back; here the same keys and values.
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 0, 0, score=0.9)]))
    assert json.loads(json.dumps(m["cfg"])) == {
        "class_range": {
            "car": 50,
            "truck": 50,
            "bus": 50,
            "trailer": 50,
            "construction_vehicle": 50,
            "pedestrian": 40,
            "motorcycle": 40,
            "bicycle": 40,
            "traffic_cone": 30,
            "barrier": 30,
        },
        "dist_fcn": "center_distance",
        "dist_ths": [0.5, 1.0, 2.0, 4.0],
        "dist_th_tp": 2.0,
        "min_recall": 0.1,
        "min_precision": 0.1,
        "max_boxes_per_sample": 500,
        "mean_ap_weight": 5,
    }


def test_the_summary_cfg_is_the_config_the_metrics_were_computed_with():
    config = dataclasses.replace(DETECTION_CVPR_2019, min_recall=0.25, dist_ths=(1.0, 2.0))
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 0, 0, score=0.9)]), config)
    assert m["cfg"]["min_recall"] == 0.25 and m["cfg"]["dist_ths"] == [1.0, 2.0]
    assert list(m["label_aps"]["car"]) == ["1.0", "2.0"]


# --- DetectionMetrics.tp_scores: clip the class mean, not each class ------------------------


def test_nds_clips_the_mean_over_classes_not_each_class_error():
    # Nine classes found exactly, with the right attribute, all at (5, 0); only the car's
    # velocity is 3 m/s off. Barriers have no ground truth (AP 0, errors 1); cones and barriers
    # have no velocity or attribute error (NaN), cones no orientation error. mAVE = nanmean over
    # the eight classes with one = 3 / 8, score 0.625 (clipping each class error at 1 first
    # would give 1 / 8 and 0.875). mATE = mASE = 1 / 10 (barrier), mAOE = 1 / 9, mAAE = 0 / 8.
    # mAP = 9 / 10.
    attrs = {"pedestrian": "pedestrian.standing", "motorcycle": "cycle.with_rider"}
    attrs |= {"bicycle": "cycle.with_rider", "traffic_cone": ""}
    gts, preds = [], []
    for name in DETECTION_CLASSES[:9]:
        attr = attrs.get(name, "vehicle.parked")
        gts.append(box("s0", 5, 0, name, attribute=attr))
        vel = (3.0, 0.0) if name == "car" else (0.0, 0.0)
        preds.append(box("s0", 5, 0, name, attribute=attr, velocity=vel, score=0.5))
    m = evaluate(*files(gts, preds))
    assert m["mAP"] == pytest.approx(0.9, abs=1e-12)
    assert m["tp_errors"]["vel_err"] == pytest.approx(0.375, abs=1e-12)
    expected_scores = {
        "trans_err": 0.9,
        "scale_err": 0.9,
        "orient_err": 8 / 9,
        "vel_err": 0.625,
        "attr_err": 1.0,
    }
    assert m["tp_scores"] == pytest.approx(expected_scores, abs=1e-12)
    assert m["NDS"] == pytest.approx((5 * 0.9 + sum(expected_scores.values())) / 10, abs=1e-12)


# --- accumulate: the order of score ties ----------------------------------------------------


def test_score_ties_follow_the_submissions_order_of_samples_not_the_ground_truths():
    # The devkit ranks pred_boxes.all, which lists the samples in the submission's order, by
    # sorted((score, index))[::-1]: of equal scores the later listed goes first. Cars at the
    # origin of s0 and s1; predictions of score 0.5, 1.5 m off in s0 and 0.5 m off in s1. Both
    # match; all 101 confidences equal 0.5, so the error curve is the first match's error.
    gt, _ = files([box("s0", 0, 0), box("s1", 0, 0)], [], tokens=("s0", "s1"))
    in_s0, in_s1 = box("s0", 1.5, 0, score=0.5), box("s1", 0.5, 0, score=0.5)
    s1_first = {"meta": {}, "results": {"s1": [in_s1], "s0": [in_s0]}}
    s0_first = {"meta": {}, "results": {"s0": [in_s0], "s1": [in_s1]}}
    assert evaluate(gt, s1_first)["label_tp_errors"]["car"]["trans_err"] == pytest.approx(1.5)
    assert evaluate(gt, s0_first)["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.5)


# --- calc_ap / calc_tp with other min_recall and min_precision ------------------------------


def test_min_recall_and_min_precision_move_the_ap_and_tp_ranges():
    # 4 cars, matches 0.2 m (score 0.9) and 0.6 m (0.8) off: precision 1 up to recall 0.5 (grid
    # point 50), 0 above. min_recall 0.25: AP over points 26..100 (75 points), 25 of them at
    # 1 - 0.2; AP = 25 x 0.8 / 75 / 0.8 = 1/3. The error curve is 0.2 up to point 25, then
    # 0.2 + 0.008 (k - 25) to point 50, the last with a confidence: over 26..50 its mean is
    # 0.2 + 0.008 x 13 = 0.304 (point 25, the min-recall point, is left out).
    config = dataclasses.replace(DETECTION_CVPR_2019, min_recall=0.25, min_precision=0.2)
    gts = [box("s0", x, 0) for x in (0, 10, 20, 30)]
    preds = [box("s0", 0.2, 0, score=0.9), box("s0", 10.6, 0, score=0.8)]
    m = evaluate(*files(gts, preds), config)
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(1 / 3, abs=1e-12)
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.304, abs=1e-12)


def test_a_class_whose_predictions_all_miss_has_every_tp_error_1():
    # Ground truth but no match (no_predictions): AP 0 and each calc_tp 1.0, as for a class
    # without ground truth.
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 10, 0, score=0.9)]))
    assert m["mean_dist_aps"]["car"] == 0
    assert m["label_tp_errors"]["car"] == {k: 1.0 for k in TP_METRICS}


# --- angle_diff: the smallest angle, period 2 pi (pi for barriers) --------------------------


@pytest.mark.parametrize(
    ("name", "gt_yaw", "pred_yaw", "expected"),
    [
        # 3 - (-3) = 6 rad is -(2 pi - 6) the other way round.
        ("car", 3.0, -3.0, 2 * math.pi - 6.0),
        # Period pi: 6 rad is 6 - 2 pi modulo pi as well.
        ("barrier", 3.0, -3.0, 2 * math.pi - 6.0),
        # Period pi: a barrier turned by 3 pi / 4 is pi / 4 from its reverse.
        ("barrier", 0.0, 3 * math.pi / 4, math.pi / 4),
        # Period 2 pi: a car turned by 3 pi / 4 is 3 pi / 4 off.
        ("car", 0.0, 3 * math.pi / 4, 3 * math.pi / 4),
    ],
)
def test_the_orientation_error_is_the_smallest_angle_in_the_class_period(
    name, gt_yaw, pred_yaw, expected
):
    gt = box("s0", 5, 0, name, yaw=gt_yaw)
    m = evaluate(*files([gt], [box("s0", 5, 0, name, yaw=pred_yaw, score=0.9)]))
    assert m["label_tp_errors"][name]["orient_err"] == pytest.approx(expected, abs=1e-9)


# --- load_prediction and add_center_dist ----------------------------------------------------


def test_the_500_box_limit_counts_the_submission_before_the_class_ranges():
    # load_prediction asserts the limit on the file as read; the range filter comes later.
    # 1 box near the ego and 500 at 100 m (beyond every class range) are 501.
    preds = [box("s0", 100, i / 10, score=0.5) for i in range(500)]
    with pytest.raises(UserError, match="501 boxes; at most 500 per sample"):
        quiet_evaluate(*files([box("s0", 0, 0)], [box("s0", 0, 0, score=0.9), *preds]))


def test_the_class_range_is_measured_along_the_global_axes_not_the_ego_axes():
    # add_center_dist: ego_translation = box - ego position, in global axes (the ego's rotation
    # is not applied); ego_dist is its x-y norm. The ego is pitched by 90 degrees about y: its
    # x axis points along -z, its z axis along +x. A car at (30, 0, 60) is 30 m away in the
    # global x-y plane, kept, though at x = -60 in the ego's frame; one at (55, 0, 0) is 55 m
    # away, dropped, though on the ego's own z axis (0 m in its x-y plane). Their predictions
    # are 0.3 and 0.7 m off: the error says which one was evaluated.
    pitched = {"translation": [0.0, 0.0, 0.0], "rotation": [math.sqrt(0.5), 0, math.sqrt(0.5), 0]}

    def at(x, y, z, **kw):
        return box("s0", x, y, **kw) | {"translation": [x, y, z]}

    gt, pred = files(
        [at(30, 0, 60), at(55, 0, 0)], [at(30, 0.3, 60, score=0.9), at(55, 0.7, 0, score=0.8)]
    )
    gt["ego_poses"] = {"s0": pitched}
    m = quiet_evaluate(gt, pred)
    assert m["num_gt"] == 1 and m["num_pred"] == 1
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.3, abs=1e-9)
