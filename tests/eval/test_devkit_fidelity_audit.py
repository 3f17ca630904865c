"""Small hand-computed cases pinning the nuScenes devkit's detection evaluation, line by line.

Each case restates one rule of nuscenes-devkit (`eval/detection/algo.py` accumulate, calc_ap,
calc_tp; `eval/common/utils.py`; `eval/common/loaders.py` filter_eval_boxes;
`eval/detection/data_classes.py` DetectionMetrics) with numbers worked out by hand, plus the
geometry of the nuScenes-R corridors.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from eval_builders import box, files

from sparsekit.eval.corridor import box_corners, corridor_distance
from sparsekit.eval.detection import DETECTION_CVPR_2019, TP_SUMMARY_NAMES, evaluate
from sparsekit.eval.filters import SkippedBoxesWarning
from sparsekit.eval.nuscenes_r import RelevantArea, evaluate_all
from sparsekit.eval.relevance import sample_corridor_distance


def quiet_evaluate(gt, pred):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        return evaluate(gt, pred)


# --- center_distance / velocity_l2: np.linalg.norm of the 2-vector difference ---------------


def test_the_nearest_ground_truth_is_chosen_by_the_devkits_norm():
    # Two cars equally far from the prediction on paper, 0.1 and 0.4 m off each axis. The devkit
    # compares np.linalg.norm(pred - gt), a dot product whose rounding (fused multiply-adds in
    # the BLAS) can make one of them nearer by an ulp; exact ties go to the earlier box. A second
    # prediction, within 0.5 m of `a` only, shows which one the first took.
    b_first, a = box("s0", 0.4, 0.1), box("s0", 0.1, 0.4)
    preds = [box("s0", 0.0, 0.0, score=0.9), box("s0", 0.1, 0.75, score=0.8)]
    d_b = np.linalg.norm(np.subtract([0.0, 0.0], [0.4, 0.1]))
    d_a = np.linalg.norm(np.subtract([0.0, 0.0], [0.1, 0.4]))
    m = evaluate(*files([b_first, a], preds))
    # If the first takes `a`, the second misses: TP then FP, recall 1/2 at precision 1 then
    # 1/2; grid points 11..49 at 1, point 50 at 1/2, none above. Otherwise both match.
    expected = (39 * 0.9 + 0.4) / 90 / 0.9 if d_a < d_b else 1.0
    assert m["label_aps"]["car"]["0.5"] == pytest.approx(expected, abs=1e-12)


def test_translation_and_velocity_errors_are_the_devkits_norm_to_the_last_bit():
    gt = box("s0", 0.0, 0.0, attribute="vehicle.parked")
    pred = box("s0", 0.4, 0.7, velocity=(0.4, 0.7), attribute="vehicle.parked", score=0.5)
    m = evaluate(*files([gt], [pred]))
    # One match at recall 1: the error curve is that match's error at all 90 points 11..100.
    expected = float(np.mean(np.full(90, np.linalg.norm(np.array([0.4, 0.7])))))
    assert m["label_tp_errors"]["car"]["trans_err"] == expected
    assert m["label_tp_errors"]["car"]["vel_err"] == expected


# --- accumulate: ranking and greedy matching -------------------------------------------------


def test_equal_scores_are_walked_last_listed_first():
    # sorted((score, index))[::-1]: of two predictions with one score, the later one goes first
    # and takes the car, 1.5 m off; the earlier one, 0.5 m off, is left a false positive.
    preds = [box("s0", 0.5, 0, score=0.5), box("s0", 1.5, 0, score=0.5)]
    m = evaluate(*files([box("s0", 0, 0)], preds))
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(1.5, abs=1e-12)


def test_matching_is_greedy_by_score_not_optimal():
    # Cars at x = 0 and 2. The first prediction (x = 0.9) takes the nearer car at 0; the second
    # (x = 0.2) is then 1.8 m from the free one: a false positive at 1 m, a match at 2 m.
    preds = [box("s0", 0.9, 0, score=0.9), box("s0", 0.2, 0, score=0.8)]
    m = evaluate(*files([box("s0", 0, 0), box("s0", 2, 0)], preds))
    assert m["label_aps"]["car"]["1.0"] == pytest.approx((39 * 0.9 + 0.4) / 81, abs=1e-12)
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(1.0, abs=1e-12)


def test_ranking_runs_across_samples_and_a_leading_false_positive_starts_at_precision_0():
    # A false positive in s1 (0.9) outranks the true positive in s0 (0.3): the points are
    # (recall 0, precision 0) and (1, 1/2), no extra point at recall 0. Precision r / 2 on the
    # grid; sum over k = 21..100 of (k / 200 - 0.1) = 16.2; AP = 16.2 / 90 / 0.9 = 0.2.
    gt, pred = files(
        [box("s0", 0, 0)],
        [box("s0", 0, 0, score=0.3), box("s1", 0, 0, score=0.9)],
        tokens=("s0", "s1"),
    )
    assert evaluate(gt, pred)["label_aps"]["car"]["2.0"] == pytest.approx(0.2, abs=1e-12)


# --- calc_tp ------------------------------------------------------------------------------


def test_tp_error_averages_from_recall_0_11_to_the_last_nonzero_confidence_inclusive():
    # 4 cars, matches 0.2 m (score 0.9) and 0.6 m (0.8) off: recall 1/4, 1/2. Confidence 0.9 up
    # to point 25, linear to 0.8 at point 50, 0 above. Cumulative mean 0.2, 0.4, so the curve is
    # 0.2 to point 25, then 0.2 + 0.008 (k - 25). Points 11..50: (15 x 0.2 + 5 + 2.6) / 40.
    gts = [box("s0", x, 0) for x in (0, 10, 20, 30)]
    preds = [box("s0", 0.2, 0, score=0.9), box("s0", 10.6, 0, score=0.8)]
    m = evaluate(*files(gts, preds))
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(10.6 / 40, abs=1e-9)


@pytest.mark.parametrize(("n_cars", "expected"), [(9, 0.5), (10, 1.0)])
def test_tp_errors_need_a_recall_above_0_1(n_cars, expected):
    # One match among 9 cars reaches recall 0.111 (grid point 11): the error counts. Among 10 it
    # reaches exactly 0.1, the last point with confidence is 10 < 11: error 1 and AP 0.
    gts = [box("s0", 5 * i, 0) for i in range(n_cars)]
    m = evaluate(*files(gts, [box("s0", 0.5, 0, score=0.9)]))
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(expected, abs=1e-12)
    if n_cars == 10:
        assert m["label_aps"]["car"]["2.0"] == 0


def test_an_attribute_error_before_the_first_known_attribute_counts_as_0():
    # cummean of [NaN, 1] is [0, 1] (a NaN-only prefix divides by a zero count into 0). Two
    # cars: recall 1/2 at confidence 0.9, 1 at 0.8; the curve is 0 to point 50, then
    # (k - 50) / 50: sum 25.5 over points 11..100.
    gts = [box("s0", 0, 0), box("s0", 10, 0, attribute="vehicle.parked")]
    preds = [
        box("s0", 0, 0, attribute="vehicle.moving", score=0.9),
        box("s0", 10, 0, attribute="vehicle.moving", score=0.8),
    ]
    m = evaluate(*files(gts, preds))
    assert m["label_tp_errors"]["car"]["attr_err"] == pytest.approx(25.5 / 90, abs=1e-12)


def test_a_class_whose_matches_all_lack_attributes_has_attribute_error_1():
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 0, 0, score=0.9)]))
    assert m["label_tp_errors"]["car"]["attr_err"] == 1.0


# --- DetectionMetrics: means and NDS ----------------------------------------------------------


def test_nds_uses_nan_free_class_means_and_clips_each_error_at_1():
    # One car found exactly with the right attribute but a velocity 2.5 m/s off; nine classes
    # without ground truth score AP 0 and errors 1, except the undefined ones (NaN): cones have
    # no orientation (9 classes count), cones and barriers no velocity or attribute (8 count).
    gt = box("s0", 0, 0, attribute="vehicle.parked")
    pred = box("s0", 0, 0, attribute="vehicle.parked", velocity=(1.5, 2.0), score=0.9)
    m = evaluate(*files([gt], [pred]))
    assert m["mAP"] == pytest.approx(0.1, abs=1e-12)
    expected_errors = {
        "trans_err": 9 / 10,
        "scale_err": 9 / 10,
        "orient_err": 8 / 9,
        "vel_err": (2.5 + 7) / 8,
        "attr_err": 7 / 8,
    }
    assert m["tp_errors"] == pytest.approx(expected_errors, abs=1e-12)
    assert m["tp_scores"]["vel_err"] == 0.0
    scores = 1 / 10 + 1 / 10 + 1 / 9 + 0 + 1 / 8
    assert m["NDS"] == pytest.approx((5 * 0.1 + scores) / 10, abs=1e-12)


def test_summary_names_follow_the_devkit():
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 0, 0, score=0.9)]))
    assert TP_SUMMARY_NAMES == {
        "trans_err": "mATE",
        "scale_err": "mASE",
        "orient_err": "mAOE",
        "vel_err": "mAVE",
        "attr_err": "mAAE",
    }
    assert list(m["tp_errors"]) == list(TP_SUMMARY_NAMES)
    assert all(m[short] == m["tp_errors"][long] for long, short in TP_SUMMARY_NAMES.items())
    assert list(m["label_aps"]["car"]) == ["0.5", "1.0", "2.0", "4.0"]
    # DetectionMetrics.serialize's keys are there too, so its readers read our summary.
    devkit = {"label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores"}
    assert devkit | {"nd_score"} <= set(m)
    assert (m["mean_ap"], m["nd_score"]) == (m["mAP"], m["NDS"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"dist_th_tp": 3.0}, "dist_th_tp 3.0 must be one of dist_ths"),
        ({"class_range": {"car": 50}}, "class_range must give exactly the classes"),
        ({"min_precision": 1.0}, "min_precision in"),
    ],
)
def test_the_config_is_checked_as_the_devkit_asserts(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(DETECTION_CVPR_2019, **change)


# --- filter_eval_boxes ----------------------------------------------------------------------


def test_the_class_range_is_the_distance_in_the_ground_plane():
    # 30, 39.9 from the ego is 49.92 m in the plane (car range 50), 58 m with the 30 m height.
    high = box("s0", 30, 39.9) | {"translation": [30.0, 39.9, 30.0]}
    m = quiet_evaluate(*files([high], [high | {"detection_score": 0.5}]))
    assert m["num_gt"] == 1 and m["num_pred"] == 1


def test_predictions_with_num_pts_0_are_dropped_too():
    # The devkit reads num_pts from the submission as well and filters both files alike.
    pred = box("s0", 0, 0, score=0.9, num_pts=0)
    m = quiet_evaluate(*files([box("s0", 0, 0)], [pred]))
    assert m["num_pred"] == 0 and m["mean_dist_aps"]["car"] == 0


def test_the_bike_rack_test_is_three_dimensional_with_the_length_along_the_rack():
    # A rack at (10, 0, 1), size [w, l, h] = [2, 6, 2], turned 90 degrees: it spans
    # x in [9, 11], y in [-3, 3], z in [0, 2]. Both files lose the cycles inside it.
    rack = {
        "translation": [10.0, 0.0, 1.0],
        "size": [2.0, 6.0, 2.0],
        "rotation": [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)],
    }

    def at(x, y, z, name, **kw):
        return box("s0", x, y, name, **kw) | {"translation": [x, y, z]}

    gts = [
        at(10, 2.5, 1, "bicycle"),  # inside, near the end of the rack's length
        at(10, -2.5, 0.5, "motorcycle"),  # inside
        at(12.5, 0, 1, "bicycle"),  # 2.5 m across: outside the 2 m width
        at(10, 0, 3, "bicycle"),  # above the rack
        at(10, 0, 1, "pedestrian"),  # not a cycle
    ]
    preds = [at(10, 2.5, 1, "bicycle", score=0.9), at(12.5, 0, 1, "bicycle", score=0.8)]
    gt, pred = files(gts, preds)
    gt["bike_racks"] = {"s0": [rack]}
    m = quiet_evaluate(gt, pred)
    assert m["num_gt"] == 3 and m["num_pred"] == 1


# --- nuScenes-R -------------------------------------------------------------------------------


def test_relevant_area_metrics_are_the_standard_metrics_of_the_files_cut_to_the_disc():
    gts = [box("s0", 5, 0, relevant=True), box("s0", 0, 14.9, relevant=False)]
    gts += [box("s0", 15, 0, relevant=False), box("s0", 30, 0, relevant=True)]
    preds = [box("s0", 5.2, 0, score=0.9), box("s0", 15.1, 0, score=0.8)]
    preds += [box("s0", 30, 0, score=0.7), box("s0", 0, -14, score=0.6)]
    m = evaluate_all(*files(gts, preds), area=RelevantArea(radius=15.0))

    def inside(b):
        return math.hypot(*b["translation"][:2]) < 15.0

    cut = evaluate(*files([b for b in gts if inside(b)], [b for b in preds if inside(b)]))
    assert m["mAP_RA"] == cut["mAP"] and m["NDS_RA"] == cut["NDS"]
    assert m["RA"]["num_gt"] == 2 and m["RA"]["num_pred"] == 2


# --- corridors ------------------------------------------------------------------------------


def test_a_box_turned_90_degrees_has_its_length_along_y():
    # l = 4, w = 2 at (10, 5), heading +y: x in [9, 11], y in [3, 7]; the first corner is the
    # front left, which for a heading of +y lies at -x.
    corners = box_corners(np.array([10.0, 5.0, 4.0, 2.0, math.pi / 2]))
    expected = [[9, 7], [11, 7], [11, 3], [9, 3]]
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_the_corridor_of_an_ego_driving_along_y_is_its_width_wide():
    # Ego 4 x 2 heading +y at 1 m/s for 5 s: x in [-1, 1], y in [-2, 7]. Parked agents 4 x 2
    # heading +x: one beside (x in [2, 6]), one ahead (y in [9, 11]).
    t = np.arange(11) * 0.5
    ego = np.stack([0 * t, t, np.full(11, 4.0), np.full(11, 2.0), np.full(11, math.pi / 2)], 1)
    beside = np.tile([4.0, 2.0, 4.0, 2.0, 0.0], (11, 1))
    ahead = np.tile([0.0, 10.0, 4.0, 2.0, 0.0], (11, 1))
    d = corridor_distance(ego, np.stack([beside, ahead]))
    np.testing.assert_allclose(d, [1.0, 2.0], atol=1e-12)


def test_the_ego_footprint_takes_its_length_along_its_heading():
    # The ego (4.08 x 1.73) parked heading +y spans x in [-0.865, 0.865]; an agent 4 x 2
    # heading +x at x = 3.865 starts at x = 1.865: 1 m apart.
    ego = np.tile([0.0, 0.0, math.pi / 2], (11, 1))
    agent = np.tile([3.865, 0.0, 0.0], (1, 11, 1))
    boxes = np.zeros((1, 9))
    boxes[0, 3:5] = [4.0, 2.0]
    d = sample_corridor_distance(boxes, agent, ego)
    np.testing.assert_allclose(d, [1.0], atol=1e-9)
