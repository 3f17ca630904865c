"""A seventh audit of the nuScenes devkit's detection evaluation: rounding of the heading,
submissions the devkit refuses, and the recall point where the TP errors end.

Each case restates one rule of nuscenes-devkit: `eval/common/utils.py` (`quaternion_yaw`,
which goes through pyquaternion's `rotation_matrix`; `angle_diff`), `eval/detection/algo.py`
(accumulate's interpolation, calc_ap, calc_tp), `eval/detection/data_classes.py`
(`DetectionMetricData`'s assertion that confidences never rise, `DetectionMetrics.nd_score`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from eval_builders import box, files

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError
from sparsekit.eval.detection import TP_METRICS, evaluate, summarize
from sparsekit.eval.quaternion import yaw_from_quaternion


def devkit_yaw(q) -> float:
    """pyquaternion's arithmetic, one quaternion at a time: divide by the norm unless the
    squared norm is within 1e-14 of 1, multiply the left- and (transposed) right-multiplication
    matrices, and take arctan2 of the rotated x axis."""
    q = np.array(q, dtype=float)
    square = np.dot(q, q)
    if not abs(1.0 - square) < 1e-14:
        q = q / math.sqrt(square)
    w, x, y, z = q
    left = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    right = np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])
    v = np.dot(np.dot(left, right.T)[1:][:, 1:], np.array([1, 0, 0]))
    return float(np.arctan2(v[1], v[0]))


# --- quaternion_yaw: the heading rounds as pyquaternion's rotation matrix --------------------


def test_the_heading_of_a_quaternion_rounds_as_the_devkits_rotation_matrix():
    # The rotated x axis is (w^2 + x^2 - y^2 - z^2, 2 (xy + wz)) on paper; the devkit gets it
    # from a 4x4 matrix product and so rounds differently from 1 - 2 (y^2 + z^2): for the
    # quarter-turn family [cos(t/2), 0, 0, sin(t/2)] it differs in the last bit at t = 1.2.
    rng = np.random.default_rng(7)
    turns = [[math.cos(t / 20), 0.0, 0.0, math.sin(t / 20)] for t in range(-60, 61)]
    tilted = np.round(rng.normal(size=(60, 4)), 2).tolist()
    quaternions = [q for q in turns + tilted if any(q)]
    expected = [devkit_yaw(q) for q in quaternions]
    assert yaw_from_quaternion(np.array(quaternions)).tolist() == expected


def test_the_orientation_error_of_a_car_turned_by_1_2_rad_is_the_devkits_to_the_last_bit():
    # One car of yaw 0, found with yaw 1.2 (its quaternion's heading is 1.2 in the devkit's
    # rounding, 1.2 + 2.2e-16 from the closed form): the one match holds on points 11..100.
    yaw = devkit_yaw([math.cos(0.6), 0.0, 0.0, math.sin(0.6)])
    error = abs((0.0 - yaw + math.pi) % (2 * math.pi) - math.pi)
    m = evaluate(*files([box("s0", 5, 0)], [box("s0", 5, 0, yaw=1.2, score=0.9)]))
    assert m["label_tp_errors"]["car"]["orient_err"] == float(np.mean(np.full(90, error)))


# --- DetectionMetricData: confidences never rise; negative scores can make them -------------


def test_a_negative_score_at_recall_below_1_is_refused_as_the_devkit_refuses_it():
    # Two cars, one found with score -0.5: recall 0.5, the interpolated confidence is -0.5 up
    # to point 50 and 0 after it, a rise that DetectionMetricData's assertion stops at.
    gts = [box("s0", 0, 0), box("s0", 10, 0)]
    with pytest.raises(UserError, match=r"results\.s0\[0\]\.detection_score: -0\.5 is below 0"):
        evaluate(*files(gts, [box("s0", 0.3, 0, score=-0.5)]))


def test_a_negative_false_positive_at_the_largest_recall_is_refused_too():
    # Two cars; a match of score 0.9 and a false positive of -0.1 ranked after it, at the same
    # recall 0.5: np.interp at recall 0.5, the last point of the curve, takes the last value
    # (-0.1), and point 51 is 0.
    gts = [box("s0", 0, 0), box("s0", 10, 0)]
    preds = [box("s0", 0.3, 0, score=0.9), box("s0", 30, 0, score=-0.1)]
    with pytest.raises(UserError, match=r"results\.s0\[1\]\.detection_score: -0\.1 is below 0"):
        evaluate(*files(gts, preds))


def test_a_negative_score_the_recall_grid_never_reaches_is_evaluated():
    # Three cars; a match of 0.9 (0.3 m off) and a false positive of -0.1, both at recall 1/3,
    # which lies between grid points 33 and 34: points 0..33 take the first value (precision 1,
    # confidence 0.9) and 34..100 are 0, so no confidence is negative and the devkit goes on.
    # AP = 23 points (11..33) x (1 - 0.1) / 90 / 0.9 = 23 / 90 at each threshold; the TP
    # errors are the match's on points 11..33.
    gts = [box("s0", 0, 0), box("s0", 10, 0), box("s0", 20, 0)]
    preds = [box("s0", 0.3, 0, score=0.9), box("s0", 30, 0, score=-0.1)]
    m = evaluate(*files(gts, preds))
    assert m["mean_dist_aps"]["car"] == pytest.approx(23 / 90, abs=1e-12)
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.3, abs=1e-12)


# --- calc_tp: a false positive of score 0 at the largest recall ends the range early --------


@pytest.mark.parametrize(("last_score", "expected"), [(0.0, 10.2 / 39), (0.1, 10.6 / 40)])
def test_a_false_positive_scored_0_at_the_largest_recall_ends_the_tp_errors_a_point_early(
    last_score, expected
):
    # Four cars; matches 0.2 m (score 0.9) and 0.6 m (0.8) off, then a false positive at the
    # same recall 0.5. Confidence: 0.9 to point 25, linear to 0.8 short of 50, and at point
    # 50 (the last of the curve) the false positive's score. The error curve is 0.2 to point
    # 25, then 0.2 + 0.008 (k - 25). Score 0 makes point 50's confidence 0, so the range is
    # 11..49: (39 x 0.2 + 0.008 x 300) / 39 = 10.2 / 39; score 0.1 keeps point 50:
    # (40 x 0.2 + 0.008 x 325) / 40 = 10.6 / 40.
    gts = [box("s0", x, 0) for x in (0, 10, 20, 30)]
    preds = [
        box("s0", 0.2, 0, score=0.9),
        box("s0", 10.6, 0, score=0.8),
        box("s0", 45, 0, score=last_score),
    ]
    m = evaluate(*files(gts, preds))
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(expected, abs=1e-12)


# --- DetectionMetrics.nd_score: the TP scores are added as np.sum adds them -----------------


def test_nds_adds_the_tp_scores_in_order_as_numpy_does():
    # Scores 1, 2^-53, 2^-53, 0, 0: added in order, each 2^-53 is half an ulp of 1 and rounds
    # away (to even), so the total is 1 and NDS = 1 / 10 exactly. A compensated sum (Python's
    # built-in `sum` of floats from 3.12 on) keeps them: 1 + 2^-52, NDS 0.1 + 1 ulp.
    tiny = 2.0**-53
    per_metric = {
        "trans_err": 0.0,
        "scale_err": 1.0 - tiny,
        "orient_err": 1.0 - tiny,
        "vel_err": 1.0,
        "attr_err": 1.0,
    }
    # One class carries each error; the others are NaN, left out of the class means.
    tp_errors = {c: dict.fromkeys(TP_METRICS, math.nan) for c in DETECTION_CLASSES}
    tp_errors["car"] = per_metric
    aps = {c: {"2.0": 0.0} for c in DETECTION_CLASSES}
    m = summarize(aps, tp_errors)
    assert [m["tp_scores"][k] for k in per_metric] == [1.0, tiny, tiny, 0.0, 0.0]
    assert m["NDS"] == 1.0 / 10
