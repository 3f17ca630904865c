"""nuScenes-R: relevant-area and relevant-motion metrics."""

from __future__ import annotations

import copy
import warnings

import pytest
from eval_builders import box, random_files

from sparsekit.errors import UserError
from sparsekit.eval.detection import evaluate
from sparsekit.eval.nuscenes_r import RelevantArea, evaluate_all

POSE = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}


def files(gt_boxes, pred_boxes):
    return (
        {"meta": {}, "ego_poses": {"s0": POSE}, "results": {"s0": gt_boxes}},
        {"meta": {}, "results": {"s0": pred_boxes}},
    )


def test_all_names_come_from_one_call():
    gt, pred = files([box("s0", 5, 0, relevant=True)], [box("s0", 5, 0, score=0.9)])
    m = evaluate_all(gt, pred)
    assert {"mAP", "NDS", "mAP_RA", "NDS_RA", "NDS_RM", "mAP_RM"} <= set(m)
    assert m["mAP"] == m["mAP_RA"] == m["mAP_RM"] == pytest.approx(0.1)
    assert m["standard"] == evaluate(gt, pred)


def test_relevant_area_cuts_both_sides_before_matching():
    far_gt, far_pred = box("s0", 0, 25, relevant=False), box("s0", 0, -25, score=0.95)
    gt, pred = files(
        [box("s0", 5, 0, relevant=True), far_gt], [box("s0", 5, 0, score=0.9), far_pred]
    )
    m = evaluate_all(gt, pred)
    assert m["RA"]["num_gt"] == 1 and m["RA"]["num_pred"] == 1
    assert m["RA"]["mean_dist_aps"]["car"] == pytest.approx(1)
    assert m["standard"]["mean_dist_aps"]["car"] < 0.5
    wide = evaluate_all(gt, pred, area=RelevantArea(radius=30.0))
    assert wide["mAP_RA"] == pytest.approx(wide["mAP"])


def test_a_detection_of_a_non_relevant_box_is_neither_true_nor_false_positive():
    gt, pred = files(
        [box("s0", 5, 0, relevant=True), box("s0", 15, 0, relevant=False)],
        [box("s0", 15, 0, score=0.9), box("s0", 5, 0, score=0.5)],
    )
    rm = evaluate_all(gt, pred)["RM"]
    assert rm["num_gt"] == 1
    assert rm["mean_dist_aps"]["car"] == pytest.approx(1)


def test_rm_equals_standard_metrics_on_relevant_truth_without_the_removed_detections():
    # Relevant box at 5, non-relevant at 15 (detected twice: the duplicate stays a false
    # positive), a relevant box at 25 never detected, a detection of nothing at 35.
    gts = [
        box("s0", 5, 0, relevant=True),
        box("s0", 15, 0, relevant=False),
        box("s0", 25, 0, relevant=True),
    ]
    preds = [
        box("s0", 15, 0, score=0.9),
        box("s0", 15.2, 0, score=0.8),
        box("s0", 35, 0, score=0.7),
        box("s0", 5.1, 0, score=0.6),
    ]
    m = evaluate_all(*files(gts, preds))
    same = evaluate(*files([gts[0], gts[2]], preds[1:]))
    assert m["NDS_RM"] == pytest.approx(same["NDS"]) and m["mAP_RM"] == pytest.approx(same["mAP"])
    assert m["RM"]["label_aps"] == same["label_aps"]


def test_a_detection_between_relevant_and_non_relevant_boxes_matches_the_relevant_one():
    gts = [box("s0", 5, 0, relevant=True), box("s0", 5.3, 0, relevant=False)]
    m = evaluate_all(*files(gts, [box("s0", 5.29, 0, score=0.9)]))
    assert m["RM"]["label_tp_errors"]["car"]["trans_err"] == pytest.approx(0.29)


def test_a_relevance_mapping_replaces_the_box_flags():
    gt, pred = random_files(3, n_samples=4)
    flags = {t: [i % 3 == 0 for i in range(len(b))] for t, b in gt["results"].items()}
    flagged = copy.deepcopy(gt)
    for t, boxes in flagged["results"].items():
        for b, f in zip(boxes, flags[t], strict=True):
            b["relevant"] = f
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        by_mapping = evaluate_all(gt, pred, flags)
        by_flags = evaluate_all(flagged, pred)
    assert by_mapping["RM"] == by_flags["RM"]
    assert by_mapping["NDS_RM"] != by_mapping["NDS"]


def test_rm_needs_a_flag_on_every_evaluated_box():
    gt, pred = files([box("s0", 5, 0, relevant=True), box("s0", 9, 0)], [])
    with pytest.raises(UserError, match="no relevance flag") as err:
        evaluate_all(gt, pred)
    assert err.value.key == "results.s0[1].relevant"


def test_ra_needs_ego_positions():
    gt, pred = files([box("s0", 5, 0, relevant=True)], [])
    del gt["ego_poses"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(UserError, match="RA metrics need ego positions"):
            evaluate_all(gt, pred)


def test_a_relevance_mapping_needs_one_flag_per_box_of_every_sample():
    gt, pred = files([box("s0", 5, 0), box("s0", 9, 0)], [])
    with pytest.raises(UserError, match="1 flags; give one flag per ground-truth box") as err:
        evaluate_all(gt, pred, {"s0": [True]})
    assert err.value.key == "s0"
    with pytest.raises(UserError, match="missing"):
        evaluate_all(gt, pred, {})
