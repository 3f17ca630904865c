"""nuScenes-R audit: mAP_RA, NDS_RA, mAP_RM, NDS_RM worked out by hand from the definitions.

The rules restated here (nuscenes-devkit detection_cvpr_2019; SToRe3D, "nuScenes-R"):
- per class and threshold (0.5, 1, 2, 4 m), predictions in descending score take the nearest
  untaken ground truth of their sample and class closer than the threshold; precision over
  recall `tp / npos` is interpolated *linearly* at 101 recall points (0 past the largest
  recall); AP = mean over the points 11..100 of max(precision - 0.1, 0) / 0.9;
- a class with no positive, or no true positive, has AP 0 and TP errors 1;
- TP errors at 2 m; cones have no attr/vel/orient error, barriers no attr/vel error (NaN,
  left out of the mean over classes); NDS = (5 mAP + sum of max(0, 1 - mTP)) / 10;
- RA: both sides cut to a disc of `radius` m around the ego position (ground plane, strict
  `<` as at the class ranges) before matching;
- RM: the relevant ground truth are the positives; a detection of non-relevant ground truth
  (same greedy rule and threshold, after the relevant matching) is left out of the curve; a
  prediction's own `relevant` key means nothing.

One precision curve used below: an FP ranked above the only TP of a class with one positive
gives points (recall 0, precision 0), (1, 0.5), so precision(r) = 0.5 r; the points k = 20..100
(r = k / 100) are above 0.1: sum of (0.005 k - 0.1) = 0.005 * 4860 - 8.1 = 16.2, so
AP = 16.2 / 90 / 0.9 = 0.2. A lone TP gives precision 1 at every recall point: AP 1.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from eval_builders import box, random_files

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval.nuscenes_r import RelevantArea, evaluate_all

IDENTITY = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}


def files(gt_boxes, pred_boxes, pose=IDENTITY):
    return (
        {"meta": {}, "ego_poses": {"s0": pose}, "results": {"s0": gt_boxes}},
        {"meta": {}, "results": {"s0": pred_boxes}},
    )


def at(b, z):
    b["translation"][2] = float(z)
    return b


def test_the_relevant_area_is_an_open_disc_around_the_ego_position_in_the_ground_plane():
    # Ego at (100, 50, 3), turned 90 degrees (a disc does not turn). Offsets from the ego:
    #   (12, 16): 20 m exactly -> outside (strict <, as the class ranges' ego_dist < range);
    #   (12, 15.99): 19.99... m -> inside;
    #   (0, 19.9) with the box 40 m above the ego -> inside (height is not distance);
    #   (15, 15): 21.2 m -> outside the disc, though inside a 20-m half-width square;
    #   (-19.9, 0): inside, behind the ego.
    yaw = math.pi / 2
    pose = {
        "translation": [100.0, 50.0, 3.0],
        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
    }
    offsets = [(12, 16, 1), (12, 15.99, 1), (0, 19.9, 43), (15, 15, 1), (-19.9, 0, 1)]
    gts = [at(box("s0", 100 + dx, 50 + dy, relevant=True), z) for dx, dy, z in offsets]
    preds = [at(box("s0", 100 + dx, 50 + dy, score=0.9), z) for dx, dy, z in offsets]
    m = evaluate_all(*files(gts, preds, pose))
    # Three cars inside, each detected exactly: car AP 1, the other nine classes 0.
    assert (m["RA"]["num_gt"], m["RA"]["num_pred"]) == (3, 3)
    assert m["mAP_RA"] == pytest.approx(0.1)
    # 20.001 m takes in the box at 20 m; 21.3 m the one at 21.21 m too.
    assert evaluate_all(*files(gts, preds, pose), area=RelevantArea(20.001))["RA"]["num_gt"] == 4
    assert evaluate_all(*files(gts, preds, pose), area=RelevantArea(21.3))["RA"]["num_gt"] == 5


def test_boxes_are_cut_at_the_area_border_on_each_side_before_matching():
    # Car A at 19.5 m (inside) is detected 1 m away at 20.5 m (outside): A is a miss and its
    # detection is not evaluated. Car B at 20.4 m (outside) is detected at 19.6 m (inside):
    # that detection has no ground truth left to match, a false positive. Car: npos 1, no TP
    # -> AP 0 and TP errors 1; every class then scores 0: mAP_RA = NDS_RA = 0.
    gts = [box("s0", 19.5, 0, relevant=True), box("s0", 0, 20.4, relevant=True)]
    preds = [box("s0", 20.5, 0, score=0.9), box("s0", 0, 19.6, score=0.8)]
    m = evaluate_all(*files(gts, preds))
    assert (m["RA"]["num_gt"], m["RA"]["num_pred"]) == (1, 1)
    assert m["mAP_RA"] == 0.0 and m["NDS_RA"] == 0.0
    assert m["RA"]["label_tp_errors"]["car"]["trans_err"] == 1.0
    # The standard metrics see both: B's detection (0.8 m) matches from 1 m on, A's (1.0 m,
    # not < 1) from 2 m on, so the car AP is above 0 there.
    assert m["standard"]["mean_dist_aps"]["car"] > 0


def rm_case():
    """Relevant car R, a non-relevant car N and a non-relevant pedestrian P (no class but
    the car has a relevant box), and three detections (see the tests)."""
    gts = [
        box("s0", 5, 0, relevant=True, velocity=(1, 0), attribute="vehicle.moving"),
        box("s0", 15, 0, relevant=False),
        box("s0", 0, 8, "pedestrian", relevant=False, attribute="pedestrian.moving"),
    ]
    preds = [
        # 0.1 m from N: a detection of non-relevant truth at every threshold, left out.
        box("s0", 15.1, 0, score=0.9),
        # 0.6 m from R: FP at 0.5 m (9.4 m from N, nothing to leave it out for), TP from 1 m.
        box("s0", 5.6, 0, yaw=0.3, velocity=(1.5, 0), attribute="vehicle.parked", score=0.8),
        # On P: left out of RM; the pedestrian has no positive, so AP 0 and errors 1 anyway.
        box("s0", 0, 8, "pedestrian", attribute="pedestrian.moving", score=0.7),
    ]
    return gts, preds


# RM of rm_case: car AP 0 at 0.5 m (its one counted prediction is an FP), 1 at 1, 2, 4 m
# (a lone TP): mean 0.75, mAP_RM = 0.075. Car TP errors at 2 m: trans 0.6, scale 0 (same
# size), orient 0.3, vel |1.5 - 1| = 0.5, attr 1 (parked vs moving); every other class 1.
# mATE = (0.6 + 9) / 10 = 0.96, mASE = 9 / 10 = 0.9, mAOE = (0.3 + 8) / 9 (no cone error),
# mAVE = (0.5 + 7) / 8 and mAAE = (1 + 7) / 8 = 1 (no cone or barrier error).
RM_MAP = 0.075
RM_NDS = (5 * 0.075 + (1 - 0.96) + (1 - 0.9) + (1 - 8.3 / 9) + (1 - 7.5 / 8) + 0.0) / 10
# RA at radius 10 m: N and its detection are cut; P (8 m) is inside and detected exactly
# (errors 0, attribute equal): pedestrian AP 1. mAP = (0.75 + 1) / 10 = 0.175;
# mATE = (0.6 + 0 + 8) / 10, mASE = (0 + 0 + 8) / 10, mAOE = (0.3 + 0 + 7) / 9,
# mAVE = (0.5 + 0 + 6) / 8, mAAE = (1 + 0 + 6) / 8.
RA10_MAP = 0.175
RA10_NDS = (5 * 0.175 + (1 - 0.86) + (1 - 0.8) + (1 - 7.3 / 9) + (1 - 6.5 / 8) + 1 / 8) / 10


def test_rm_metrics_of_a_hand_made_case():
    m = evaluate_all(*files(*rm_case()))
    rm = m["RM"]
    assert rm["num_gt"] == 1
    assert rm["label_aps"]["car"] == pytest.approx({"0.5": 0, "1.0": 1, "2.0": 1, "4.0": 1})
    assert rm["label_tp_errors"]["car"] == pytest.approx(
        {"trans_err": 0.6, "scale_err": 0, "orient_err": 0.3, "vel_err": 0.5, "attr_err": 1}
    )
    # A class with detections but no relevant ground truth: AP 0, every TP error 1.
    assert rm["mean_dist_aps"]["pedestrian"] == 0.0
    assert set(rm["label_tp_errors"]["pedestrian"].values()) == {1.0}
    assert math.isnan(rm["label_tp_errors"]["traffic_cone"]["orient_err"])
    assert rm["label_tp_errors"]["traffic_cone"]["trans_err"] == 1.0
    assert m["mAP_RM"] == pytest.approx(RM_MAP)
    assert m["NDS_RM"] == pytest.approx(RM_NDS)
    ra = evaluate_all(*files(*rm_case()), area=RelevantArea(10.0))
    assert ra["mAP_RA"] == pytest.approx(RA10_MAP)
    assert ra["NDS_RA"] == pytest.approx(RA10_NDS)


def test_a_detection_is_left_out_of_rm_only_at_thresholds_where_it_matches_non_relevant_truth():
    # Relevant R at 5 m, non-relevant N at 15 m. q1 (0.9) is 1.0 m from N, q2 (0.5) on R.
    # At 0.5 and 1 m q1 matches nothing (1.0 is not < 1): an FP above the TP, AP 0.2 (module
    # docstring). At 2 and 4 m q1 detects N and is left out: a lone TP, AP 1.
    # Car: (0.2 + 0.2 + 1 + 1) / 4 = 0.6, mAP_RM = 0.06.
    gts = [box("s0", 5, 0, relevant=True), box("s0", 15, 0, relevant=False)]
    preds = [box("s0", 16, 0, score=0.9), box("s0", 5, 0, score=0.5)]
    rm = evaluate_all(*files(gts, preds))["RM"]
    assert rm["label_aps"]["car"] == pytest.approx({"0.5": 0.2, "1.0": 0.2, "2.0": 1, "4.0": 1})
    assert rm["mAP"] == pytest.approx(0.06)


def test_a_predictions_own_relevant_key_does_not_make_it_relevant():
    # The same as rm_case with the detections claiming the opposite of their truth: the flag
    # on a prediction is not read, so every number is as before.
    gts, preds = rm_case()
    for p, claim in zip(preds, (True, False, True), strict=True):
        p["relevant"] = claim
    m = evaluate_all(*files(gts, preds))
    assert m["mAP_RM"] == pytest.approx(RM_MAP) and m["NDS_RM"] == pytest.approx(RM_NDS)


def written(write_json, gts, preds):
    gt, pred = files(gts, preds)
    return write_json("g.json", gt), write_json("p.json", pred)


def test_a_predictions_relevant_key_of_any_value_is_not_read(cli, write_json):
    # The devkit reads no key it does not know: `"relevant": 1` (not a bool) on a prediction
    # had been refused, exit 2, though nothing reads it.
    gts, preds = rm_case()
    for p in preds:
        p["relevant"] = 1
    gt_path, pred_path = written(write_json, gts, preds)
    code, out, err = cli("metrics", "--gt", gt_path, "--pred", pred_path, "--nuscenes-r", "--json")
    assert (code, err) == (0, "")
    assert json.loads(out)["mAP_RM"] == pytest.approx(RM_MAP)


@pytest.mark.parametrize("radius", ["inf", "0", "-3"])
def test_a_radius_that_is_no_finite_positive_number_is_named(cli, write_json, radius):
    gt_path, pred_path = written(write_json, *rm_case())
    args = ("metrics", "--gt", gt_path, "--pred", pred_path, "--nuscenes-r")
    code, _, err = cli(*args, "--ra-radius", radius)
    assert code == 2
    assert err == (
        f"error: --ra-radius: {float(radius)} is not a radius; use a positive, finite number of "
        "metres, e.g. 20\n"
    )


def test_metrics_command_prints_the_hand_computed_nuscenes_r_numbers(cli, write_json):
    gt_path = write_json("gt.json", files(*rm_case())[0])
    pred_path = write_json("pred.json", files(*rm_case())[1])
    args = ("metrics", "--gt", gt_path, "--pred", pred_path, "--nuscenes-r", "--ra-radius", "10")
    code, out, err = cli(*args, "--json")
    assert (code, err) == (0, "")
    printed = json.loads(out)
    assert printed["mAP_RM"] == pytest.approx(RM_MAP)
    assert printed["NDS_RM"] == pytest.approx(RM_NDS)
    assert printed["mAP_RA"] == pytest.approx(RA10_MAP)
    assert printed["NDS_RA"] == pytest.approx(RA10_NDS)
    code, out, _ = cli(*args)
    assert code == 0
    lines = out.splitlines()
    assert f"mAP_RA: {RA10_MAP:.4f}" in lines and f"NDS_RM: {RM_NDS:.4f}" in lines


# An independent, box-by-box restatement of the devkit's accumulate / calc_ap / calc_tp, with
# the RA cut and the RM rule above, compared on seeded files full of ties (scores in steps of
# 0.1, centres on a 0.5-m grid), class-range and num_pts drops and detections of every kind.
RANGES = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50}
RANGES |= {"pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}


def reference_class(gts, preds, cls, th, ignore=()):
    """AP and (trans_err, vel_err) at `th` of one class: boxes are dicts with `xy`, `v`,
    `score`, `sample`, `name`; the devkit walks predictions by descending score, ties to the
    later one, each taking the first nearest untaken box closer than `th`."""
    positives = [g for g in gts if g["name"] == cls]
    mine = [p for p in preds if p["name"] == cls]
    order = sorted(range(len(mine)), key=lambda i: (mine[i]["score"], i), reverse=True)
    taken, spare_taken, is_tp, conf, trans, vel = set(), set(), [], [], [], []

    def nearest(pool, p, used):
        best, best_d = None, math.inf
        for j, g in enumerate(pool):
            if g["sample"] == p["sample"] and g["name"] == cls and j not in used:
                d = float(np.linalg.norm(np.array(g["xy"]) - np.array(p["xy"])))
                if d < best_d:
                    best, best_d = j, d
        return best if best_d < th else None

    for i in order:
        p = mine[i]
        j = nearest(gts, p, taken)
        if j is None:
            k = nearest(ignore, p, spare_taken)
            if k is not None:  # a detection of non-relevant truth: left out
                spare_taken.add(k)
                continue
            is_tp.append(False)
        else:
            taken.add(j)
            is_tp.append(True)
            trans.append(float(np.linalg.norm(np.array(gts[j]["xy"]) - np.array(p["xy"]))))
            vel.append(float(np.linalg.norm(np.array(gts[j]["v"]) - np.array(p["v"]))))
        conf.append(p["score"])
    if not positives or not any(is_tp):
        return 0.0, (1.0, 1.0)
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(np.logical_not(is_tp)).astype(float)
    grid = np.linspace(0, 1, 101)
    rec = tp / len(positives)
    prec = np.interp(grid, rec, tp / (tp + fp), right=0)
    confs = np.interp(grid, rec, np.array(conf), right=0)
    ap = float(np.mean(np.maximum(prec[11:] - 0.1, 0))) / 0.9
    tp_conf = np.array(conf)[np.array(is_tp)]
    errors = []
    for values in (trans, vel):
        x = np.array(values)
        if np.isnan(x).all():
            mean = np.ones(len(x))
        else:
            mean = np.nancumsum(x) / np.maximum(np.cumsum(~np.isnan(x)), 1)
        curve = np.interp(confs[::-1], tp_conf[::-1], mean[::-1])[::-1]
        last = int(np.flatnonzero(confs)[-1]) if confs.any() else 0
        errors.append(1.0 if last < 11 else float(np.mean(curve[11 : last + 1])))
    return ap, tuple(errors)


def flat(data, poses, predictions):
    out = []
    for s, (token, boxes) in enumerate(data["results"].items()):
        ego = np.array(poses[token]["translation"][:2])
        for b in boxes:
            xy = b["translation"][:2]
            if np.linalg.norm(np.array(xy) - ego) >= RANGES[b["detection_name"]]:
                continue  # beyond the class range, both sides
            if b.get("num_pts", -1) == 0:
                continue
            out.append(
                {
                    "xy": xy,
                    "ego_dist": float(np.linalg.norm(np.array(xy) - ego)),
                    "v": b["velocity"],
                    "score": b.get("detection_score", 0.0),
                    "sample": s,
                    "name": b["detection_name"],
                    "relevant": None if predictions else b["relevant"],
                }
            )
    return out


@pytest.mark.parametrize("seed", [4, 7])
def test_ra_and_rm_equal_a_box_by_box_restatement_on_seeded_files(seed):
    gt, pred = random_files(seed, n_samples=8)
    flags = iter([True, False] * 200)
    for boxes in gt["results"].values():
        for b in boxes:
            b["relevant"] = next(flags)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = evaluate_all(gt, pred, area=RelevantArea(25.0))
    gts, preds = flat(gt, gt["ego_poses"], False), flat(pred, gt["ego_poses"], True)
    relevant = [g for g in gts if g["relevant"]]
    others = [g for g in gts if not g["relevant"]]
    near_gt = [g for g in gts if g["ego_dist"] < 25.0]
    near_pred = [p for p in preds if p["ego_dist"] < 25.0]
    for cls in DETECTION_CLASSES:
        for th in (0.5, 1.0, 2.0, 4.0):
            ap, errors = reference_class(relevant, preds, cls, th, others)
            assert m["RM"]["label_aps"][cls][str(th)] == pytest.approx(ap, abs=1e-12), (cls, th)
            if th == 2.0:
                got = m["RM"]["label_tp_errors"][cls]
                if cls not in ("traffic_cone", "barrier"):
                    assert got["vel_err"] == pytest.approx(errors[1], abs=1e-12), cls
                assert got["trans_err"] == pytest.approx(errors[0], abs=1e-12), cls
            ap, errors = reference_class(near_gt, near_pred, cls, th)
            assert m["RA"]["label_aps"][cls][str(th)] == pytest.approx(ap, abs=1e-12), (cls, th)
            if th == 2.0:
                assert m["RA"]["label_tp_errors"][cls]["trans_err"] == pytest.approx(
                    errors[0], abs=1e-12
                )
    assert m["RM"]["num_gt"] == len(relevant) and m["RA"]["num_gt"] == len(near_gt)


def test_with_ego_poses_the_area_ignores_the_ego_translation_written_on_the_boxes():
    # The ground truth's ego pose decides (the devkit's add_center_dist): a car 25 m from the
    # ego at (100, 50) is outside the 20-m area although both files claim 1 m on the box.
    pose = {"translation": [100.0, 50.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    claim = {"ego_translation": [1.0, 0.0, 0.0]}
    gt, pred = files(
        [box("s0", 125, 50, relevant=True, **claim)], [box("s0", 125, 50, score=0.9, **claim)], pose
    )
    m = evaluate_all(gt, pred)
    assert (m["RA"]["num_gt"], m["RA"]["num_pred"]) == (0, 0)
    assert (m["standard"]["num_gt"], m["mAP_RA"]) == (1, 0.0)
