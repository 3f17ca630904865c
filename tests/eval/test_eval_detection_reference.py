"""The vectorised metrics equal a plain, box-by-box restatement of the devkit's definitions."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from eval_builders import random_files
from scipy.spatial.transform import Rotation

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval.detection import evaluate

RANGES = {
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
}
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def ref_yaw(q):
    heading = Rotation.from_quat(q, scalar_first=True).apply([1.0, 0.0, 0.0])
    return math.atan2(heading[1], heading[0])


def ref_angle_diff(a, b, period):
    d = (a - b + period / 2) % period - period / 2
    return d - 2 * math.pi if d > math.pi else d


def ref_cummean(values):
    if all(math.isnan(v) for v in values):
        return np.ones(len(values))
    out, total, count = [], 0.0, 0
    for v in values:
        if not math.isnan(v):
            total, count = total + v, count + 1
        out.append(total / count if count else 0.0)
    return np.array(out)


def ref_accumulate(gt, preds, cls, th):
    """The devkit's accumulate, one prediction and one ground-truth box at a time."""
    npos = sum(1 for boxes in gt.values() for b in boxes if b["detection_name"] == cls)
    ones = {m: np.ones(101) for m in METRICS}
    none = {"precision": np.zeros(101), "confidence": np.zeros(101), **ones}
    if npos == 0:
        return none
    mine = [b for b in preds if b["detection_name"] == cls]
    order = [i for _, i in sorted((b["detection_score"], i) for i, b in enumerate(mine))][::-1]
    taken, tps, confs, errs = set(), [], [], {m: [] for m in METRICS}
    for i in order:
        p = mine[i]
        best, best_j = math.inf, None
        for j, g in enumerate(gt[p["sample_token"]]):
            if g["detection_name"] == cls and (p["sample_token"], j) not in taken:
                d = math.dist(p["translation"][:2], g["translation"][:2])
                if d < best:
                    best, best_j = d, j
        confs.append(p["detection_score"])
        if best < th:
            taken.add((p["sample_token"], best_j))
            g = gt[p["sample_token"]][best_j]
            tps.append(True)
            errs["trans_err"].append(best)
            errs["vel_err"].append(math.dist(p["velocity"], g["velocity"]))
            inter = np.prod(np.minimum(p["size"], g["size"]))
            errs["scale_err"].append(1 - inter / (np.prod(p["size"]) + np.prod(g["size"]) - inter))
            period = math.pi if cls == "barrier" else 2 * math.pi
            errs["orient_err"].append(
                abs(ref_angle_diff(ref_yaw(g["rotation"]), ref_yaw(p["rotation"]), period))
            )
            errs["attr_err"].append(
                math.nan
                if g["attribute_name"] == ""
                else 1.0 - float(g["attribute_name"] == p["attribute_name"])
            )
        else:
            tps.append(False)
    if not any(tps):
        return none
    tp = np.cumsum(tps).astype(float)
    fp = np.cumsum([not t for t in tps]).astype(float)
    rec = tp / npos
    grid = np.linspace(0, 1, 101)
    out = {
        "precision": np.interp(grid, rec, tp / (tp + fp), right=0),
        "confidence": np.interp(grid, rec, np.array(confs), right=0),
    }
    match_conf = [c for c, t in zip(confs, tps, strict=True) if t]
    for m in METRICS:
        out[m] = np.interp(out["confidence"][::-1], match_conf[::-1], ref_cummean(errs[m])[::-1])[
            ::-1
        ]
    return out


def reference_evaluate(gt_file, pred_file):
    poses = gt_file.get("ego_poses")

    def kept(token, b):
        if poses is not None:
            off = np.array(b["translation"]) - np.array(poses[token]["translation"])
            if not math.hypot(off[0], off[1]) < RANGES[b["detection_name"]]:
                return False
        return b.get("num_pts", -1) != 0

    gt = {t: [b for b in bs if kept(t, b)] for t, bs in gt_file["results"].items()}
    preds = [b for t, bs in pred_file["results"].items() for b in bs if kept(t, b)]
    aps, tps = {}, {}
    for cls in DETECTION_CLASSES:
        aps[cls] = {}
        for th in THRESHOLDS:
            md = ref_accumulate(gt, preds, cls, th)
            prec = np.clip(md["precision"][11:] - 0.1, 0, None)
            aps[cls][str(th)] = float(np.mean(prec)) / 0.9
            if th == 2.0:
                nonzero = np.nonzero(md["confidence"])[0]
                last = nonzero[-1] if len(nonzero) else 0
                tps[cls] = {
                    m: 1.0 if last < 11 else float(np.mean(md[m][11 : last + 1])) for m in METRICS
                }
        for m in METRICS:
            if (cls == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err")) or (
                cls == "barrier" and m in ("attr_err", "vel_err")
            ):
                tps[cls][m] = math.nan
    mean_ap = float(np.mean([np.mean(list(aps[c].values())) for c in DETECTION_CLASSES]))
    errors = {m: float(np.nanmean([tps[c][m] for c in DETECTION_CLASSES])) for m in METRICS}
    nds = (5 * mean_ap + sum(max(0.0, 1 - e) for e in errors.values())) / 10
    return {
        "mAP": mean_ap,
        "NDS": nds,
        "label_aps": aps,
        "label_tp_errors": tps,
        "tp_errors": errors,
    }


def assert_same_metrics(ours, ref):
    assert ours["mAP"] == pytest.approx(ref["mAP"], abs=1e-9)
    assert ours["NDS"] == pytest.approx(ref["NDS"], abs=1e-9)
    for cls in DETECTION_CLASSES:
        for th in THRESHOLDS:
            assert ours["label_aps"][cls][str(th)] == pytest.approx(
                ref["label_aps"][cls][str(th)], abs=1e-9
            ), (cls, th)
        for m in METRICS:
            assert ours["label_tp_errors"][cls][m] == pytest.approx(
                ref["label_tp_errors"][cls][m], abs=1e-9, nan_ok=True
            ), (cls, m)
    for m in METRICS:
        assert ours["tp_errors"][m] == pytest.approx(ref["tp_errors"][m], abs=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_metrics_equal_the_box_by_box_definition_on_random_boxes(seed):
    gt, pred = random_files(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ours = evaluate(gt, pred)
    assert_same_metrics(ours, reference_evaluate(gt, pred))


def test_metrics_equal_the_definition_without_ego_positions():
    gt, pred = random_files(7, ego=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ours = evaluate(gt, pred)
    assert_same_metrics(ours, reference_evaluate(gt, pred))


def test_metrics_equal_the_definition_with_crowded_duplicates():
    # Many predictions on few boxes: the matching needs many rounds to settle.
    gt, pred = random_files(11, n_samples=3, gt_per_sample=40, pred_per_sample=400)
    for token, boxes in pred["results"].items():
        for i, b in enumerate(boxes[:200]):
            g = gt["results"][token][i % 5]
            b.update(
                translation=[g["translation"][0] + (i % 7) * 0.3, g["translation"][1], 1.0],
                detection_name=g["detection_name"],
            )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ours = evaluate(gt, pred)
    assert_same_metrics(ours, reference_evaluate(gt, pred))
