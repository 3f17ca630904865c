"""A sixth audit of the nuScenes devkit's detection evaluation: corner cases not pinned before.

Each case restates one rule of nuscenes-devkit with numbers worked out by hand:
`eval/detection/algo.py` (accumulate, calc_ap, calc_tp and `DetectionMetricData.max_recall_ind`),
`eval/common/utils.py` (cummean, velocity_l2), `eval/common/loaders.py` (load_prediction's box
limit, add_center_dist), `eval/detection/data_classes.py` (DetectionMetrics) and the summary
that `evaluate.py` prints.
"""

from __future__ import annotations

import math
import warnings

import pytest
from eval_builders import box, files

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval.detection import TP_METRICS, evaluate
from sparsekit.eval.filters import SkippedBoxesWarning


def quiet_evaluate(gt, pred):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        return evaluate(gt, pred)


# --- calc_tp: the last recall point is the last non-zero confidence -------------------------


def test_a_match_with_score_0_scores_ap_1_but_every_tp_error_1():
    # max_recall_ind is the last grid point whose interpolated confidence is non-zero; a match
    # of score 0 leaves every confidence 0, so calc_tp returns 1.0, while the precision is 1.
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 0.3, 0, score=0.0)]))
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(1.0, abs=1e-12)
    assert m["label_tp_errors"]["car"] == {k: 1.0 for k in TP_METRICS}


def test_a_match_with_a_negative_score_keeps_its_tp_errors():
    # A negative confidence is non-zero: the one match's error holds on points 11..100.
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 0.3, 0, score=-0.5)]))
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.3, abs=1e-12)
    assert m["label_tp_errors"]["car"]["scale_err"] == 0.0


def test_a_prediction_exactly_2_m_off_misses_at_dist_th_tp_so_its_errors_are_1():
    # is_match = min_dist < dist_th: at 2 m a match only at the 4 m threshold; the TP errors
    # come from the 2 m accumulation, which has none (no_predictions).
    m = evaluate(*files([box("s0", 0, 0)], [box("s0", 2.0, 0, score=0.5)]))
    assert m["label_aps"]["car"] == {"0.5": 0.0, "1.0": 0.0, "2.0": 0.0, "4.0": pytest.approx(1)}
    assert m["label_tp_errors"]["car"] == {k: 1.0 for k in TP_METRICS}


# --- velocity_l2 with NaN and cummean -------------------------------------------------------


def test_a_class_whose_matched_ground_truth_all_lack_velocity_has_velocity_error_1():
    # velocity_l2 is NaN for each match; cummean of all NaN is all ones.
    nan = (math.nan, math.nan)
    m = evaluate(*files([box("s0", 0, 0, velocity=nan)], [box("s0", 0, 0, score=0.9)]))
    assert m["label_tp_errors"]["car"]["vel_err"] == 1.0


def test_a_velocity_error_before_the_first_known_velocity_counts_as_0():
    # Two cars, the first without velocity; matches of score 0.9 (NaN) and 0.8 (2 m/s off):
    # cummean [0, 2]. Confidence 0.9 to point 50, then linear to 0.8 at 100, so the curve is 0
    # up to point 50 and (k - 50) / 25 after: sum 1275 / 25 = 51 over points 11..100.
    gts = [box("s0", 0, 0, velocity=(math.nan, math.nan)), box("s0", 10, 0)]
    preds = [box("s0", 0, 0, score=0.9), box("s0", 10, 0, velocity=(2.0, 0.0), score=0.8)]
    m = evaluate(*files(gts, preds))
    assert m["label_tp_errors"]["car"]["vel_err"] == pytest.approx(51 / 90, abs=1e-12)


# --- accumulate: distance ties --------------------------------------------------------------


@pytest.mark.parametrize(("first_x", "expected"), [(1.0, (39 * 0.9 + 0.4) / 81), (-1.0, 1.0)])
def test_an_exact_distance_tie_goes_to_the_ground_truth_listed_first(first_x, expected):
    # Cars at x = first_x and -first_x; a prediction at the origin, exactly 1 m from both
    # (score 0.9), takes the one listed first (the later `this_distance < min_dist` is false).
    # A second at x = 1.6 (score 0.8) is 0.6 m from the car at +1 and 2.6 m from the one at -1.
    gts = [box("s0", first_x, 0), box("s0", -first_x, 0)]
    preds = [box("s0", 0, 0, score=0.9), box("s0", 1.6, 0, score=0.8)]
    m = evaluate(*files(gts, preds))
    # At 2 m: with +1 taken, the second misses (TP, FP): precision 1 on points 11..49, 1/2 at
    # point 50, 0 above. With -1 taken, both match.
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(expected, abs=1e-12)


# --- DetectionMetrics: a full summary by hand -----------------------------------------------


def test_the_summary_of_classes_with_and_without_ground_truth_or_predictions():
    # A car 0.3 m off with the right attribute, a cone 0.2 m off, a truck predicted where there
    # is none; the other seven classes have neither. AP 1 for car and cone, 0 elsewhere: mAP 0.2.
    # Class errors 1 where there is no match, NaN where the devkit has none (cone: attribute,
    # velocity, orientation; barrier: attribute, velocity): mATE (0.3 + 0.2 + 8) / 10,
    # mASE 8 / 10, mAOE 8 / 9, mAVE 7 / 8, mAAE 7 / 8 (the car's is 0).
    parked = "vehicle.parked"
    gts = [box("s0", 0, 0, attribute=parked), box("s0", 5, 0, "traffic_cone")]
    preds = [
        box("s0", 0.3, 0, attribute=parked, score=0.5),
        box("s0", 5.2, 0, "traffic_cone", score=0.4),
        box("s0", 20, 0, "truck", attribute=parked, score=0.9),
    ]
    m = evaluate(*files(gts, preds))
    assert m["mean_dist_aps"] == {
        c: pytest.approx(1.0 if c in ("car", "traffic_cone") else 0.0, abs=1e-12)
        for c in DETECTION_CLASSES
    }
    assert m["label_tp_errors"]["truck"] == {k: 1.0 for k in TP_METRICS}
    barrier = m["label_tp_errors"]["barrier"]
    assert [barrier[k] for k in ("trans_err", "scale_err", "orient_err")] == [1.0, 1.0, 1.0]
    assert math.isnan(barrier["vel_err"]) and math.isnan(barrier["attr_err"])
    errors = {
        "trans_err": 8.5 / 10,
        "scale_err": 0.8,
        "orient_err": 8 / 9,
        "vel_err": 7 / 8,
        "attr_err": 7 / 8,
    }
    assert m["tp_errors"] == pytest.approx(errors, abs=1e-12)
    assert m["mAP"] == pytest.approx(0.2, abs=1e-12)
    nds = (5 * 0.2 + sum(1 - e for e in errors.values())) / 10
    assert m["NDS"] == pytest.approx(nds, abs=1e-12)


def test_the_printed_summary_rounds_as_the_devkit_prints(cli, write_json):
    # evaluate.py prints '%.4f' for the means and '%.3f' per class, NaN as 'nan'.
    gts = [box("s0", 0, 0), box("s0", 5, 0, "traffic_cone")]
    preds = [box("s0", 0.3, 0, score=0.5), box("s0", 5.2, 0, "traffic_cone", score=0.4)]
    gt, pred = files(gts, preds)
    code, out, _ = cli(
        "metrics", "--gt", write_json("gt.json", gt), "--pred", write_json("pred.json", pred)
    )
    lines = out.splitlines()
    assert code == 0 and "mAOE: 0.8889" in lines and "mAVE: 0.8750" in lines
    cone = next(line for line in lines if line.startswith("traffic_cone"))
    assert cone.split() == ["traffic_cone", "1.000", "0.200", "0.000", "nan", "nan", "nan"]


# --- load_gt / load_prediction / add_center_dist --------------------------------------------


def test_the_ego_poses_replace_the_ego_translation_a_devkit_dump_carries():
    # DetectionBox.serialize writes ego_translation, (0, 0, 0) until add_center_dist sets it;
    # add_center_dist overwrites it from the sample's pose. Cars at 10 m and 60 m from the ego
    # both carry (0, 0, 0): the 60 m one is beyond the 50 m car range all the same.
    zero = {"ego_translation": [0.0, 0.0, 0.0]}
    gts = [box("s0", 10, 0) | zero, box("s0", 60, 0) | zero]
    preds = [box("s0", 10, 0, score=0.9) | zero, box("s0", 60, 0, score=0.8) | zero]
    m = quiet_evaluate(*files(gts, preds))
    assert m["num_gt"] == 1 and m["num_pred"] == 1


def test_the_500_box_limit_is_the_submissions_not_the_ground_truths():
    # Only load_prediction asserts max_boxes_per_sample; load_gt reads every annotation.
    gts = [box("s0", i % 21, i // 21) for i in range(501)]
    m = evaluate(*files(gts, [box("s0", 0, 0, score=0.9)]))
    assert m["num_gt"] == 501
