"""A tenth audit of the nuScenes devkit's detection evaluation: rules no earlier audit pinned
by hand, and crowded scenes against the ninth audit's restatement of its algorithm.

Rules, each read from nuscenes-devkit (python-sdk/nuscenes/eval/...) and worked out by hand:
- `common/utils.py` center_distance: the norm of the difference of `translation[:2]`; height
  takes no part in matching or in the translation error.
- `detection/algo.py` accumulate: the TP errors are aligned to the 101 recall points through
  the interpolated confidence (`np.interp(conf[::-1], match_conf[::-1], cummean[::-1])`), so a
  false positive between two matches makes the error a line in confidence, not a step in
  recall; precision is interpolated as is (no monotone envelope), and at a recall reached
  by several predictions the last of them counts (np.interp's rule for repeated abscissae).
- `common/utils.py` quaternion_yaw: the heading is that of the rotated x axis in the ground
  plane, so roll and pitch of a box do not count as orientation error.
- `common/loaders.py` filter_eval_boxes: `ego_dist < class_range[name]`, each class with its
  own range (50 m vehicles, 40 m pedestrians and cycles, 30 m cones and barriers), on both
  files.

The ninth audit's restatement (`evaluate_ref`, written from the devkit's source, box by box
and in its order of operations; no sparsekit code computes an expectation) is compared to the
last bit on scenes of a few square metres: ground truth on a 0.5 m grid and predictions on a
0.25 m grid (many equal distances, many predictions per object), scores on four levels
(many ties), several classes at once, barriers and cones among them.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from eval_builders import box, files
from test_devkit_fidelity_audit9 import RANGE, SUMMARY_KEYS, differences, run_both

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval.detection import evaluate
from sparsekit.eval.filters import SkippedBoxesWarning

TP = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def quiet(gt, pred):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        return evaluate(gt, pred)


def hamilton(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]


# --- center_distance: the ground plane only ----------------------------------------------


def test_matching_and_the_translation_error_ignore_the_height():
    # 0.3 m off in the plane, 10 m above: a match at every threshold, error 0.3 (a 3-D
    # distance, 10.004 m, would match nothing).
    gt = box("s0", 5, 0) | {"translation": [5.0, 0.0, 1.0]}
    pred = box("s0", 5.3, 0, score=0.7) | {"translation": [5.3, 0.0, 11.0]}
    m = evaluate(*files([gt], [pred]))
    assert all(v == pytest.approx(1.0, abs=1e-12) for v in m["label_aps"]["car"].values())
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.3, abs=1e-12)


# --- accumulate: precision and TP errors between matches -----------------------------------


def test_a_false_positive_between_two_matches_makes_the_tp_error_linear_in_confidence():
    # Cars at x = 0 and 20. Ranked: a match 0.2 m off (0.9), a false positive (0.8), a match
    # 1.0 m off (0.6). At 2 m: recall 1/2, 1/2, 1 and precision 1, 1/2, 2/3.
    # Grid: up to point 49 precision 1 and confidence 0.9; point 50 (recall 0.5, reached by
    # the first two) takes the later: precision 1/2, confidence 0.8; then lines to 2/3 and 0.6
    # at point 100. AP: 39 x 0.9 + 0.4 + sum over j = 1..50 of (0.4 + j / 300) = 59.75, / 81.
    # Errors: cumulative means 0.2, 0.6 at confidences 0.9, 0.6, so err(c) = 0.6 - 4/3 (c -
    # 0.6): 0.2 up to point 49, 1/3 at 50, 1/3 + 8/15 (r - 1/2) above: 7.8 + 1/3 + 50/3 + 6.8
    # = 31.6 over 90 points. (A step in recall, 0.2 then 0.6, would give 38 / 90.)
    gts = [box("s0", 0, 0), box("s0", 20, 0)]
    preds = [
        box("s0", 0.2, 0, score=0.9),
        box("s0", 40, 0, score=0.8),
        box("s0", 21, 0, score=0.6),
    ]
    m = evaluate(*files(gts, preds))
    assert m["label_aps"]["car"]["2.0"] == pytest.approx(59.75 / 81, abs=1e-12)
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx(31.6 / 90, abs=1e-12)
    # At 0.5 m the third misses too: recall 1/2 three times, precision 1, 1/2, 1/3; point 50
    # takes the last (1/3), not the best (1): AP (39 x 0.9 + 1/3 - 0.1) / 81.
    assert m["label_aps"]["car"]["0.5"] == pytest.approx((35.1 + 1 / 3 - 0.1) / 81, abs=1e-12)


# --- quaternion_yaw: the heading of the rotated x axis ------------------------------------


def test_roll_and_pitch_are_not_orientation_error():
    # Yaw 0.3 composed with a roll of 0.7 (pedestrian), or with a pitch of 0.4 and then that
    # roll (car): the x axis still points at 0.3 in the plane, so the error against yaw 0 is
    # 0.3. The full angle of the relative rotation would be 0.76 and 0.80; 2 atan2(z, w),
    # right for the first, gives 0.15 for the second.
    yaw = [math.cos(0.15), 0.0, 0.0, math.sin(0.15)]
    roll = [math.cos(0.35), math.sin(0.35), 0.0, 0.0]
    pitch = [math.cos(0.2), 0.0, math.sin(0.2), 0.0]
    gts = [box("s0", 5, 0), box("s0", 0, 5, "pedestrian")]
    preds = [
        box("s0", 5, 0, score=0.9) | {"rotation": hamilton(hamilton(yaw, pitch), roll)},
        box("s0", 0, 5, "pedestrian", score=0.9) | {"rotation": hamilton(yaw, roll)},
    ]
    m = evaluate(*files(gts, preds))
    assert m["label_tp_errors"]["car"]["orient_err"] == pytest.approx(0.3, abs=1e-12)
    assert m["label_tp_errors"]["pedestrian"]["orient_err"] == pytest.approx(0.3, abs=1e-12)


# --- filter_eval_boxes: each class its own range --------------------------------------------


@pytest.mark.parametrize("name", DETECTION_CLASSES)
def test_each_class_keeps_boxes_just_inside_its_range_and_drops_those_at_it(name):
    r = RANGE[name]
    inside = float(np.nextafter(r, 0))  # sqrt(x * x) == x: the ego distance is x itself
    gts = [box("s0", 0, inside, name), box("s0", r, 0, name)]
    preds = [b | {"detection_score": 0.5} for b in gts]
    m = quiet(*files(gts, preds))
    assert (m["num_gt"], m["num_pred"]) == (1, 1)
    assert m["mean_dist_aps"][name] == pytest.approx(1.0, abs=1e-12)


# --- crowded scenes, against the devkit restated (audit 9) --------------------------------


def crowded_case(seed):
    rng = np.random.default_rng(seed)
    tokens = [f"c{seed}_{i}" for i in range(int(rng.integers(1, 4)))]
    names = list(rng.choice(DETECTION_CLASSES, size=int(rng.integers(1, 5)), replace=False))
    attrs = ["", "vehicle.moving", "vehicle.parked", "pedestrian.standing"]
    gt_res, pred_res = {}, {}

    def rotation():
        a = float(rng.uniform(-math.pi, math.pi))
        s = 1.0 if rng.random() < 0.8 else float(rng.uniform(0.5, 2))
        return [s * math.cos(a / 2), 0.0, 0.0, s * math.sin(a / 2)]

    for token in tokens:
        gts = []
        for _ in range(int(rng.integers(0, 25))):
            vel = [float(v) for v in rng.normal(0, 2, 2)] if rng.random() < 0.85 else [math.nan] * 2
            gts.append(
                {
                    "sample_token": token,
                    "translation": [
                        0.5 * float(rng.integers(0, 6)),
                        0.5 * float(rng.integers(0, 6)),
                        1.0,
                    ],
                    "size": [float(v) for v in np.round(rng.uniform(0.4, 4, 3), 1)],
                    "rotation": rotation(),
                    "velocity": vel,
                    "detection_name": str(rng.choice(names)),
                    "attribute_name": str(rng.choice(attrs)),
                }
            )
        preds = []
        for _ in range(int(rng.integers(0, 100))):
            level = rng.random() < 0.75
            preds.append(
                {
                    "sample_token": token,
                    "translation": [
                        0.25 * float(rng.integers(-2, 13)),
                        0.25 * float(rng.integers(-2, 13)),
                        float(rng.normal(1, 2)),
                    ],
                    "size": [float(v) for v in rng.uniform(0.4, 4, 3)],
                    "rotation": rotation(),
                    "velocity": [float(v) for v in rng.normal(0, 2, 2)],
                    "detection_name": str(rng.choice(names)),
                    "detection_score": float(rng.integers(0, 4)) / 3
                    if level
                    else float(rng.random()),
                    "attribute_name": str(rng.choice(attrs)),
                }
            )
        gt_res[token], pred_res[token] = gts, preds
    order = list(tokens)
    rng.shuffle(order)
    poses = {t: {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]} for t in tokens}
    gt = {"meta": {}, "results": gt_res, "ego_poses": poses}
    return gt, {"meta": {}, "results": {t: pred_res[t] for t in order}}


@pytest.mark.parametrize("seed", range(12))
def test_crowded_scenes_give_the_devkits_numbers_to_the_last_bit(seed):
    gt, pred = crowded_case(seed)
    ours, ref = run_both(gt, pred)
    assert ref is not None and ours is not None
    assert [d for k in SUMMARY_KEYS for d in differences(ours[k], ref[k], k)] == []


def test_the_crowded_scenes_exercise_ties_barriers_and_cones():
    # Guards the test above against a generator that stops making the cases it is for.
    tied = measured = 0
    for seed in range(12):
        gt, pred = crowded_case(seed)
        _, ref = run_both(gt, pred)
        scores = [b["detection_score"] for bs in pred["results"].values() for b in bs]
        tied += len(set(scores)) < len(scores)
        measured += sum(
            0 < ref["label_tp_errors"][c]["trans_err"] < 1 for c in ("barrier", "traffic_cone")
        )
    assert tied == 12 and measured >= 4
