"""Rules of the nuScenes detection evaluation that a mutation audit found no test pinning.

Each case restates one rule of nuscenes-devkit (python-sdk/nuscenes/eval/...) with numbers
worked out by hand; no sparsekit code computes an expectation:
- `common/utils.py` angle_diff / yaw_diff: the difference is `(x - y + period / 2) % period -
  period / 2` in absolute value, so a car facing exactly the other way has orientation error
  pi (the largest), not 0, and a barrier (period pi) facing the other way has error 0.
- `detection/algo.py` calc_ap / calc_tp: the first recall point used is `round(100 *
  min_recall) + 1`; Python's `round`, not truncation, which differs for a configured
  `min_recall` such as 0.29 (`100 * 0.29` is 28.999999999999996 in floats).
- `detection/algo.py` accumulate: a prediction matches the nearest untaken ground truth if
  it is nearer than the threshold, whatever the threshold of the config (8 m here).
- `detection/data_classes.py` DetectionMetrics.nd_score: NDS divides by `mean_ap_weight +
  the number of TP metrics`, with the configured `mean_ap_weight`, not by a fixed 10.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from eval_builders import box, files

from sparsekit.eval.detection import DETECTION_CVPR_2019, evaluate
from sparsekit.eval.filters import SkippedBoxesWarning

# Quaternions [w, x, y, z] whose rotation matrices have only entries 0 and +-1, so that the
# devkit's quaternion_yaw (arctan2 of the rotated x axis) is exactly 0 or +-pi.
FACING_X = [1.0, 0.0, 0.0, 0.0]
FACING_BACK = [0.0, 0.0, 0.0, 1.0]


def quiet_evaluate(gt, pred, config=DETECTION_CVPR_2019):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        return evaluate(gt, pred, config)


def one_match_mean(value: float) -> float:
    """calc_tp of a single match at recall 1: its error at the 90 recall points 11..100."""
    return float(np.mean(np.full(90, value)))


# --- angle_diff: an opposite heading is the largest error, not 0 ------------------------------


def test_a_car_facing_exactly_the_other_way_has_orientation_error_pi():
    # yaw_gt = atan2(0, 1) = 0; yaw_est = atan2(+-0, -1) = +-pi. angle_diff(0, pi, 2 pi) =
    # (0 - pi + pi) % 2pi - pi = -pi; angle_diff(0, -pi, 2 pi) = (2 pi) % 2 pi - pi = -pi: the
    # absolute value is pi either way (the `diff > pi` shift never applies).
    gt = box("s0", 1.0, 0.0, rotation=FACING_X)
    pred = box("s0", 1.0, 0.0, rotation=FACING_BACK, score=0.5)
    m = quiet_evaluate(*files([gt], [pred]))
    assert m["label_tp_errors"]["car"]["orient_err"] == pytest.approx(
        one_match_mean(math.pi), rel=1e-15
    )


def test_a_barrier_facing_exactly_the_other_way_has_orientation_error_0():
    # Period pi for barriers (accumulate): (0 - (+-pi) + pi/2) % pi - pi/2 is 0 up to rounding.
    gt = box("s0", 1.0, 0.0, "barrier", size=(2.0, 0.5, 1.0), rotation=FACING_X)
    pred = box("s0", 1.0, 0.0, "barrier", size=(2.0, 0.5, 1.0), rotation=FACING_BACK, score=0.5)
    m = quiet_evaluate(*files([gt], [pred]))
    assert m["label_tp_errors"]["barrier"]["orient_err"] == pytest.approx(0.0, abs=1e-15)


# --- calc_ap / calc_tp: round(100 * min_recall) + 1 ------------------------------------------


def ten_cars_three_found():
    """Ten cars 5 m apart (no prediction is within 4 m of two), three of them found with
    scores 0.9, 0.8, 0.7 at 0.1, 0.2, 0.3 m: recall 0.1, 0.2, 0.3 at precision 1."""
    gts = [box("s0", 5.0 * i, 0.0) for i in range(10)]
    preds = [box("s0", 5.0 * i + 0.1 * (i + 1), 0.0, score=0.9 - 0.1 * i) for i in range(3)]
    return files(gts, preds)


def test_a_configured_min_recall_is_rounded_as_the_devkit_rounds_it_for_ap():
    # min_recall 0.29: round(28.999999999999996) + 1 = 30, so AP averages the precision at
    # recall points 30..100 (71 points). Precision is 1 up to recall 0.3 (point 30, where the
    # interpolation reaches the last recall exactly) and 0 above: one point of 71 at 1 - 0.1.
    config = dataclasses.replace(DETECTION_CVPR_2019, min_recall=0.29)
    m = quiet_evaluate(*ten_cars_three_found(), config)
    expected = 0.9 / 71 / 0.9
    for th in ("0.5", "1.0", "2.0", "4.0"):
        assert m["label_aps"]["car"][th] == pytest.approx(expected, abs=1e-12)


def test_a_configured_min_recall_is_rounded_as_the_devkit_rounds_it_for_tp_errors():
    # calc_tp from point round(28.999999999999996) + 1 = 30 to the last non-zero confidence,
    # point 30 (recall 0.3, confidence 0.7): only point 30, where the running mean of the
    # translation errors 0.1, 0.2, 0.3 is 0.2. (From point 29 it would be (0.195 + 0.2) / 2:
    # at recall 0.29 the confidence is 0.71, between the matches at 0.8 and 0.7, whose running
    # means are 0.15 and 0.2.)
    config = dataclasses.replace(DETECTION_CVPR_2019, min_recall=0.29)
    m = quiet_evaluate(*ten_cars_three_found(), config)
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.2, abs=1e-12)


# --- accumulate: the configured thresholds, however large --------------------------------------


def test_a_configured_threshold_above_4_m_matches_boxes_farther_than_4_m():
    # One car and one prediction 5 m from it: a false positive at 0.5, 1 and 2 m (AP 0), a
    # match at 8 m (precision 1 at every recall point: AP (1 - 0.1) / 0.9 = 1).
    config = dataclasses.replace(DETECTION_CVPR_2019, dist_ths=(0.5, 1.0, 2.0, 8.0))
    m = quiet_evaluate(*files([box("s0", 1.0, 0.0)], [box("s0", 6.0, 0.0, score=0.5)]), config)
    aps = m["label_aps"]["car"]
    assert [aps[k] for k in ("0.5", "1.0", "2.0")] == [0.0, 0.0, 0.0]
    assert aps["8.0"] == pytest.approx(1.0, abs=1e-12)
    assert m["mean_dist_aps"]["car"] == pytest.approx(0.25, abs=1e-12)


# --- DetectionMetrics.nd_score: the configured mean_ap_weight -------------------------------------


def test_nds_weighs_map_with_the_configured_mean_ap_weight():
    # One car found exactly: car AP 1 and TP errors 0; the nine other classes have no ground
    # truth: AP 0 and TP errors 1, except NaN for the cone's orientation, velocity and
    # attribute and the barrier's velocity and attribute. mAP 0.1; mATE = mASE = 9/10,
    # mAOE = 8/9, mAVE = mAAE = 7/8; scores 1 - those. With mean_ap_weight 3:
    # NDS = (3 * 0.1 + 0.1 + 0.1 + 1/9 + 1/8 + 1/8) / (3 + 5).
    car = dict(velocity=(1.0, -2.0), attribute="vehicle.parked")
    gt, pred = files([box("s0", 1.0, 0.0, **car)], [box("s0", 1.0, 0.0, **car, score=0.5)])
    config = dataclasses.replace(DETECTION_CVPR_2019, mean_ap_weight=3)
    m = quiet_evaluate(gt, pred, config)
    assert m["mAP"] == pytest.approx(0.1, abs=1e-12)
    expected = (3 * 0.1 + 0.1 + 0.1 + 1 / 9 + 1 / 8 + 1 / 8) / 8
    assert m["NDS"] == pytest.approx(expected, abs=1e-12)
    assert m["nd_score"] == m["NDS"]
