"""A ninth audit of the nuScenes devkit's detection evaluation: end to end and statistical.

The whole of `NuScenesEval` (detection_cvpr_2019) is restated below, box by box, from the
devkit's source, and compared with `evaluate()` and `sparsekit metrics --json` on seeded
random submissions, every number to the last bit (float64 arithmetic in the devkit's order):
- loading (`load_prediction` / `EvalBoxes.deserialize` / `DetectionBox.deserialize`): at most
  500 boxes per sample, counted before any filter; missing `num_pts` is -1, missing
  `ego_translation` (0, 0, 0); samples in the submission's order;
- `add_center_dist` (box translation minus the ego pose's) and `filter_eval_boxes` on both
  files: class range `ego_dist < range` (a box exactly at the range is dropped), then
  `num_pts == 0`, then cycles whose centre `points_in_box` finds in a bike rack;
- `accumulate`: `sorted((score, i))[::-1]` (of tied scores the later listed goes first), the
  nearest untaken ground truth by `np.linalg.norm` of the planar centre difference, strict
  `<` both for the nearest (the earlier box wins a tie) and for the threshold; precision and
  confidence interpolated at 101 recall points (`right=0`), the TP errors' `cummean`
  interpolated through the confidences; the assertion that confidences never rise;
- the errors: trans, velocity (NaN propagates and `cummean` skips it), 1 - IoU of aligned
  boxes, |angle_diff| of pyquaternion's yaw with period pi for barriers, attribute (NaN for a
  ground truth without one);
- `calc_ap` (recall points above 0.1, precision minus 0.1 clipped, / 0.9), `calc_tp` (mean
  from recall point 11 to the last non-zero confidence, 1.0 when that is below 11), the NaN
  rules (cone: attr/vel/orient; barrier: attr/vel), `DetectionMetrics` (mean over the four
  thresholds, mean over classes, nanmean of TP errors, clipped tp_scores, NDS) and
  `serialize`'s layout and types (`cfg.mean_ap_weight` is the int 5 of the config file).
The cases mix all ten classes, classes without ground truth or without predictions, up to
500 predictions per sample, few score levels (ties), boxes on class-range borders, NaN
velocities, missing attributes, num_pts 0 / -1 / absent, non-unit and tilted quaternions,
bike racks, ego positions from poses, from the boxes or absent, and negative scores.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from sparsekit.errors import UserError
from sparsekit.eval.detection import evaluate

CLASSES = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
RANGE = dict(zip(CLASSES, (50, 50, 50, 50, 50, 40, 40, 40, 30, 30), strict=True))
THS = (0.5, 1.0, 2.0, 4.0)
TPM = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
ATTRS = (
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)


class DevkitAssertion(Exception):
    pass


# ------------------------------------------------------------------ the devkit, restated


def rot_matrix(q):
    # pyquaternion: normalise unless |1 - q.q| < 1e-14, then q_matrix @ q_bar_matrix^T.
    q = np.array(q, dtype=float)
    ss = np.dot(q, q)
    if not abs(1.0 - ss) < 1e-14:
        n = math.sqrt(ss)
        if n > 0:
            q = q / n
    w, x, y, z = q
    qm = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    qb = np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])
    return np.dot(qm, qb.conj().transpose())[1:][:, 1:]


def yaw(q):
    v = np.dot(rot_matrix(q), np.array([1, 0, 0]))
    return np.arctan2(v[1], v[0])


def angle_diff(x, y, period):
    d = (x - y + period / 2) % period - period / 2
    if d > np.pi:
        d = d - 2 * np.pi
    return d


def cummean(x):
    if sum(np.isnan(x)) == len(x):
        return np.ones(len(x))
    s = np.nancumsum(x.astype(float))
    c = np.cumsum(~np.isnan(x))
    return np.divide(s, c, out=np.zeros_like(s), where=c != 0)


def in_rack(rack, point):
    w, l, h = np.array(rack["size"]) * 1.0
    xc = l / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    yc = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    zc = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    corners = np.dot(rot_matrix(rack["rotation"]), np.vstack((xc, yc, zc)))
    cx, cy, cz = np.array(rack["translation"])
    corners[0, :] = corners[0, :] + cx
    corners[1, :] = corners[1, :] + cy
    corners[2, :] = corners[2, :] + cz
    p1 = corners[:, 0]
    i, j, k = corners[:, 4] - p1, corners[:, 1] - p1, corners[:, 3] - p1
    v = np.expand_dims(np.array(point), axis=1) - p1.reshape((-1, 1))
    iv, jv, kv = np.dot(i, v), np.dot(j, v), np.dot(k, v)
    m = (
        (iv >= 0)
        & (iv <= np.dot(i, i))
        & (jv >= 0)
        & (jv <= np.dot(j, j))
        & (kv >= 0)
        & (kv <= np.dot(k, k))
    )
    return np.sum(m) > 0


def load(results, is_pred):
    out = {}
    for token, boxes in results.items():
        out[token] = []
        for b in boxes:
            out[token].append(
                {
                    "token": b["sample_token"],
                    "translation": tuple(b["translation"]),
                    "size": tuple(b["size"]),
                    "rotation": tuple(b["rotation"]),
                    "velocity": tuple(b["velocity"]),
                    "ego": (0.0, 0.0, 0.0)
                    if "ego_translation" not in b
                    else tuple(b["ego_translation"]),
                    "num_pts": -1 if "num_pts" not in b else int(b["num_pts"]),
                    "name": b["detection_name"],
                    "score": -1.0 if "detection_score" not in b else float(b["detection_score"]),
                    "attr": b["attribute_name"],
                }
            )
            if is_pred:
                assert isinstance(out[token][-1]["score"], float)
    return out


def evaluate_ref(gt_file, pred_file):
    pred = load(pred_file["results"], True)
    for boxes in pred.values():
        assert len(boxes) <= 500
    gt = load(gt_file["results"], False)
    assert set(pred) == set(gt)
    poses = gt_file.get("ego_poses")
    racks = gt_file.get("bike_racks") or {}
    for eb in (pred, gt):
        if poses is not None:
            for token, boxes in eb.items():
                pt = poses[token]["translation"]
                for b in boxes:
                    t = b["translation"]
                    b["ego"] = (t[0] - pt[0], t[1] - pt[1], t[2] - pt[2])
        for token in list(eb):
            boxes = [
                b
                for b in eb[token]
                if np.sqrt(np.sum(np.array(b["ego"][:2]) ** 2)) < RANGE[b["name"]]
            ]
            boxes = [b for b in boxes if b["num_pts"] != 0]
            kept = []
            for b in boxes:
                if b["name"] in ("bicycle", "motorcycle") and any(
                    in_rack(r, b["translation"]) for r in racks.get(token, [])
                ):
                    continue
                kept.append(b)
            eb[token] = kept
    gt_all = [b for t in gt for b in gt[t]]
    pred_all = [b for t in pred for b in pred[t]]
    dist_cache = {}

    def dist(pi, p, gi, g):
        key = (pi, gi)
        if key not in dist_cache:
            dist_cache[key] = np.linalg.norm(
                np.array(p["translation"][:2]) - np.array(g["translation"][:2])
            )
        return dist_cache[key]

    gt_ids = {id(b): i for i, b in enumerate(gt_all)}

    def accumulate(cls, th):
        none = {
            "precision": np.zeros(101),
            "confidence": np.zeros(101),
            **{m: np.ones(101) for m in TPM},
        }
        npos = len([1 for b in gt_all if b["name"] == cls])
        if npos == 0:
            return none
        plist = [(i, b) for i, b in enumerate(pred_all) if b["name"] == cls]
        confs = [b["score"] for _, b in plist]
        sortind = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(confs))][::-1]
        tp, fp, conf = [], [], []
        md = {m: [] for m in TPM} | {"conf": []}
        taken = set()
        for ind in sortind:
            pid, p = plist[ind]
            mind, mj = np.inf, None
            for j, g in enumerate(gt[p["token"]]):
                if g["name"] == cls and (p["token"], j) not in taken:
                    d = dist(pid, p, gt_ids[id(g)], g)
                    if d < mind:
                        mind, mj = d, j
            if mind < th:
                taken.add((p["token"], mj))
                tp.append(1)
                fp.append(0)
                conf.append(p["score"])
                g = gt[p["token"]][mj]
                md["trans_err"].append(mind)
                md["vel_err"].append(
                    np.linalg.norm(np.array(p["velocity"]) - np.array(g["velocity"]))
                )
                sa, sr = np.array(g["size"]), np.array(p["size"])
                inter = np.prod(np.minimum(sa, sr))
                md["scale_err"].append(1 - inter / (np.prod(sa) + np.prod(sr) - inter))
                period = np.pi if cls == "barrier" else 2 * np.pi
                md["orient_err"].append(
                    abs(angle_diff(yaw(g["rotation"]), yaw(p["rotation"]), period))
                )
                acc = np.nan if g["attr"] == "" else float(g["attr"] == p["attr"])
                md["attr_err"].append(1 - acc)
                md["conf"].append(p["score"])
            else:
                tp.append(0)
                fp.append(1)
                conf.append(p["score"])
        if len(md["trans_err"]) == 0:
            return none
        tp = np.cumsum(tp).astype(float)
        fp = np.cumsum(fp).astype(float)
        conf = np.array(conf)
        prec = tp / (fp + tp)
        rec = tp / float(npos)
        ri = np.linspace(0, 1, 101)
        prec = np.interp(ri, rec, prec, right=0)
        conf = np.interp(ri, rec, conf, right=0)
        out = {"precision": prec, "confidence": conf}
        for m in TPM:
            tmp = cummean(np.array(md[m]))
            out[m] = np.interp(conf[::-1], md["conf"][::-1], tmp[::-1])[::-1]
        if not all(conf == sorted(conf, reverse=True)):
            raise DevkitAssertion(cls, th)
        return out

    def calc_ap(d):
        prec = np.copy(d["precision"])[round(100 * 0.1) + 1 :]
        prec -= 0.1
        prec[prec < 0] = 0
        return float(np.mean(prec)) / (1.0 - 0.1)

    def calc_tp(d, m):
        first = round(100 * 0.1) + 1
        nz = np.nonzero(d["confidence"])[0]
        last = 0 if len(nz) == 0 else nz[-1]
        if last < first:
            return 1.0
        return float(np.mean(d[m][first : last + 1]))

    label_aps, label_tp = {}, {}
    mdl = {(c, th): accumulate(c, th) for c in CLASSES for th in THS}
    for c in CLASSES:
        label_aps[c] = {}
        for th in THS:
            label_aps[c][th] = calc_ap(mdl[(c, th)])
        label_tp[c] = {}
        for m in TPM:
            cone = c == "traffic_cone" and m in ("attr_err", "vel_err", "orient_err")
            if cone or (c == "barrier" and m in ("attr_err", "vel_err")):
                v = np.nan
            else:
                v = calc_tp(mdl[(c, 2.0)], m)
            label_tp[c][m] = v
    mean_dist_aps = {c: np.mean(list(d.values())) for c, d in label_aps.items()}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    tp_errors = {m: float(np.nanmean([label_tp[c][m] for c in CLASSES])) for m in TPM}
    tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in TPM}
    total = float(5 * mean_ap + np.sum(list(tp_scores.values())))
    nds = total / float(5 + len(tp_scores.keys()))
    return {
        "label_aps": {c: {str(k): v for k, v in d.items()} for c, d in label_aps.items()},
        "mean_dist_aps": {c: float(v) for c, v in mean_dist_aps.items()},
        "mean_ap": mean_ap,
        "label_tp_errors": label_tp,
        "tp_errors": tp_errors,
        "tp_scores": tp_scores,
        "nd_score": nds,
        "cfg": {
            "class_range": dict(RANGE),
            "dist_fcn": "center_distance",
            "dist_ths": list(THS),
            "dist_th_tp": 2.0,
            "min_recall": 0.1,
            "min_precision": 0.1,
            "max_boxes_per_sample": 500,
            "mean_ap_weight": 5,
        },
    }


# ------------------------------------------------------------------ generator


def quat(rng):
    t = rng.uniform(-math.pi, math.pi)
    r = rng.random()
    if r < 0.6:
        return [math.cos(t / 2), 0.0, 0.0, math.sin(t / 2)]
    if r < 0.8:  # not unit
        s = rng.uniform(0.5, 2)
        return [s * math.cos(t / 2), 0.0, 0.0, s * math.sin(t / 2)]
    return [float(v) for v in rng.normal(size=4)]


def make_case(seed, n_samples=None, max_pred=None):
    rng = np.random.default_rng(seed)
    n_samples = int(rng.integers(1, 6)) if n_samples is None else n_samples
    tokens = [f"t{seed}_{i}" for i in range(n_samples)]
    k_gt = int(rng.integers(0, 11))
    gt_classes = list(rng.choice(CLASSES, size=k_gt, replace=False))
    k_pr = int(rng.integers(1, 11))
    pred_classes = list(rng.choice(CLASSES, size=k_pr, replace=False))
    score_levels = rng.choice([3, 5, 20, 1000])
    sparse_preds = rng.random() < 0.3  # recall may never reach 0.1
    gt_res, pred_res, poses, racks = {}, {}, {}, {}
    for token in tokens:
        pose = [float(v) for v in np.round(rng.uniform(-500, 500, 3), 2)]
        poses[token] = {"translation": pose, "rotation": quat(rng)}
        gts, preds = [], []
        n_gt = int(rng.integers(0, 60))
        for _ in range(n_gt if gt_classes else 0):
            name = str(rng.choice(gt_classes))
            rg = RANGE[name]
            rr = rng.random()
            if rr < 0.08:
                dx, dy = (float(rg), 0.0) if rng.random() < 0.5 else (rg * 0.6, rg * 0.8)
            elif rr < 0.12:
                dx, dy = float(np.nextafter(rg, 0)), 0.0
            else:
                r, a = rng.uniform(0, rg * 1.15), rng.uniform(-math.pi, math.pi)
                dx, dy = r * math.cos(a), r * math.sin(a)
            if rng.random() < 0.3:  # quantised positions: distance ties
                dx, dy = round(dx), round(dy)
            x, y = pose[0] + dx, pose[1] + dy
            b = {
                "sample_token": token,
                "translation": [x, y, float(rng.uniform(-1, 3))],
                "size": [float(v) for v in np.round(rng.uniform(0.3, 6, 3), 1)],
                "rotation": quat(rng),
                "velocity": [float("nan")] * 2
                if rng.random() < 0.2
                else [float(v) for v in rng.normal(0, 3, 2)],
                "detection_name": name,
                "attribute_name": "" if rng.random() < 0.2 else str(rng.choice(ATTRS)),
            }
            u = rng.random()
            if u < 0.1:
                b["num_pts"] = 0
            elif u < 0.8:
                b["num_pts"] = int(rng.integers(1, 50))
            elif u < 0.9:
                b["num_pts"] = -1
            gts.append(b)
        n_pr = int(rng.integers(0, 500 if max_pred is None else max_pred + 1))
        if sparse_preds:
            n_pr = min(n_pr, 3)
        for _ in range(n_pr):
            if gts and rng.random() < 0.7:
                g = gts[int(rng.integers(len(gts)))]
                name = g["detection_name"] if rng.random() < 0.9 else str(rng.choice(pred_classes))
                noise = float(rng.choice([0.05, 0.3, 0.8, 1.6, 3.5]))
                t = [
                    g["translation"][0] + float(rng.normal(0, noise)),
                    g["translation"][1] + float(rng.normal(0, noise)),
                    g["translation"][2],
                ]
                if rng.random() < 0.1:
                    t = list(g["translation"])
                elif rng.random() < 0.08:  # between two ground-truth boxes: distance ties
                    h = gts[int(rng.integers(len(gts)))]
                    t = [
                        (g["translation"][0] + h["translation"][0]) / 2,
                        (g["translation"][1] + h["translation"][1]) / 2,
                        0.0,
                    ]
                size = [max(0.05, s + float(rng.normal(0, 0.3))) for s in g["size"]]
                vel = [v + float(rng.normal(0, 1)) for v in g["velocity"]]
            else:
                name = str(rng.choice(pred_classes))
                r, a = rng.uniform(0, 60), rng.uniform(-math.pi, math.pi)
                t = [pose[0] + r * math.cos(a), pose[1] + r * math.sin(a), 0.5]
                size = [float(v) for v in rng.uniform(0.3, 6, 3)]
                vel = [float(v) for v in rng.normal(0, 3, 2)]
            if rng.random() < 0.05:
                vel = [float("nan"), float("nan")]
            s = float(rng.integers(0, score_levels)) / (score_levels - 1)
            b = {
                "sample_token": token,
                "translation": t,
                "size": size,
                "rotation": quat(rng),
                "velocity": vel,
                "detection_name": name,
                "detection_score": s,
                "attribute_name": "" if rng.random() < 0.1 else str(rng.choice(ATTRS)),
            }
            u = rng.random()
            if u < 0.03:
                b["num_pts"] = 0
            elif u < 0.1:
                b["num_pts"] = -1
            preds.append(b)
        rng.shuffle(preds)
        if rng.random() < 0.5:
            cyc = [b for b in gts if b["detection_name"] in ("bicycle", "motorcycle")]
            rk = []
            for c in cyc[:3]:
                rk.append(
                    {
                        "translation": [
                            c["translation"][0] + 0.3,
                            c["translation"][1],
                            c["translation"][2],
                        ],
                        "size": [2.0, 3.0, 2.0],
                        "rotation": quat(rng),
                    }
                )
            rk.append(
                {
                    "translation": [pose[0] + 5, pose[1] + 5, 0.0],
                    "size": [4.0, 4.0, 3.0],
                    "rotation": [1.0, 0.0, 0.0, 0.0],
                }
            )
            racks[token] = rk
        gt_res[token] = gts
        pred_res[token] = preds
    order = list(tokens)
    rng.shuffle(order)
    gt = {"meta": {}, "results": gt_res, "ego_poses": poses, "bike_racks": racks}
    mode = rng.random()
    if mode < 0.15:  # ego positions on the boxes instead of poses
        del gt["ego_poses"]
        for res in (gt_res, pred_res):
            for token, boxes in res.items():
                pt = poses[token]["translation"]
                for b in boxes:
                    t = b["translation"]
                    b["ego_translation"] = [t[0] - pt[0], t[1] - pt[1], t[2] - pt[2]]
    elif mode < 0.25:  # no ego positions at all: every box within range
        del gt["ego_poses"]
    if rng.random() < 0.15:  # negative scores: the devkit may assert
        for boxes in pred_res.values():
            for b in boxes:
                b["detection_score"] -= 0.5
    pred = {"meta": {"use_camera": True}, "results": {t: pred_res[t] for t in order}}
    return gt, pred


# ------------------------------------------------------------------ comparisons


SUMMARY_KEYS = (
    "label_aps",
    "mean_dist_aps",
    "mean_ap",
    "label_tp_errors",
    "tp_errors",
    "tp_scores",
    "nd_score",
    "cfg",
)


def differences(ours, ref, path=""):
    """Every place where `ours` differs from `ref`: value (bitwise), type or key order."""
    if isinstance(ref, dict):
        if not isinstance(ours, dict) or list(ours) != list(ref):
            return [(path, "keys", ours if not isinstance(ours, dict) else list(ours), list(ref))]
        return [d for k in ref for d in differences(ours[k], ref[k], f"{path}.{k}")]
    if isinstance(ref, float) and math.isnan(ref):
        return [] if isinstance(ours, float) and math.isnan(ours) else [(path, ours, ref)]
    if ours != ref or type(ours) is not type(ref):
        return [(path, ours, ref)]
    return []


def run_both(gt, pred):
    try:
        ref = evaluate_ref(gt, pred)
    except DevkitAssertion:
        ref = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ours = evaluate(gt, pred)
        except UserError:
            ours = None
    return ours, ref


SEEDS = range(0, 1200, 50)


@pytest.mark.parametrize("seed", SEEDS)
def test_random_submission_gives_the_devkits_summary_to_the_last_bit(seed):
    gt, pred = make_case(seed)
    ours, ref = run_both(gt, pred)
    # The devkit stops (AssertionError) exactly when sparsekit refuses the submission.
    assert (ours is None) == (ref is None)
    if ref is not None:
        assert [d for k in SUMMARY_KEYS for d in differences(ours[k], ref[k], k)] == []
        assert ours["mAP"] == ref["mean_ap"] and ours["NDS"] == ref["nd_score"]


def test_the_random_cases_exercise_the_hard_rules():
    # Guards the test above against a generator that stops producing the cases it is for.
    seen = dict.fromkeys(
        ("no_gt", "gt_no_match", "recall_below_0.1", "refused", "tied", "raced", "rack"), 0
    )
    for seed in SEEDS:
        gt, pred = make_case(seed)
        ours, ref = run_both(gt, pred)
        if ref is None:
            seen["refused"] += 1
            continue
        for c in CLASSES:
            n_gt = sum(b["detection_name"] == c for bs in gt["results"].values() for b in bs)
            tp = ref["label_tp_errors"][c]["trans_err"]
            seen["no_gt"] += n_gt == 0
            seen["gt_no_match"] += n_gt > 0 and ref["label_aps"][c]["4.0"] == 0 and tp == 1.0
            seen["recall_below_0.1"] += n_gt > 0 and tp == 1.0
        scores = [b["detection_score"] for bs in pred["results"].values() for b in bs]
        seen["tied"] += len(set(scores)) < len(scores)
        seen["raced"] += any(len(bs) > 400 for bs in pred["results"].values())
        seen["rack"] += any(gt.get("bike_racks", {}).values())
    assert all(v >= 2 for v in seen.values()), seen


def test_cli_json_is_the_devkits_metrics_summary(cli, write_json):
    # A sample of exactly 500 predictions is accepted (load_prediction asserts <= 500); the
    # JSON carries the devkit's keys (their order is JSON's business), NaN written as null.
    gt, pred = make_case(7, n_samples=3)
    token = next(iter(pred["results"]))
    extra = [dict(pred["results"][token][0]) for _ in range(500)]
    pred["results"][token] = (pred["results"][token] + extra)[:500]
    ref = evaluate_ref(gt, pred)
    code, out, _ = cli(
        "metrics", "--gt", write_json("gt.json", gt), "--pred", write_json("p.json", pred), "--json"
    )
    assert code == 0
    got = json.loads(out)
    expected = json.loads(json.dumps(ref).replace("NaN", "null"))
    assert {k: got[k] for k in SUMMARY_KEYS} == expected
    assert '"mean_ap_weight": 5\n' in out or '"mean_ap_weight": 5,' in out


def test_501_predictions_in_one_sample_exit_2_with_one_line(cli, write_json):
    gt, pred = make_case(7, n_samples=2)
    token = next(iter(pred["results"]))
    first = pred["results"][token][0]
    pred["results"][token] = [dict(first) for _ in range(501)]
    code, out, err = cli(
        "metrics", "--gt", write_json("gt.json", gt), "--pred", write_json("p.json", pred)
    )
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "501" in err and "500" in err


def test_the_config_writes_mean_ap_weight_as_the_int_5_of_detection_cvpr_2019():
    gt, pred = make_case(3, n_samples=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = evaluate(gt, pred)["cfg"]
    assert type(cfg["mean_ap_weight"]) is int and json.dumps(cfg["mean_ap_weight"]) == "5"
