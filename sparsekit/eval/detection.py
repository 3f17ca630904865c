"""nuScenes detection metrics (mAP, the five TP errors, NDS) exactly as the devkit defines them.

Definitions (nuscenes-devkit, detection_cvpr_2019): for each class and centre-distance
threshold (0.5, 1, 2, 4 m) predictions are matched greedily by descending score (see
`matching`); precision and recall are interpolated at 101 recall points; AP is the mean of
`max(precision - 0.1, 0) / 0.9` over the recall points above 0.1. At 2 m, each TP error is
the cumulative mean over the matches, aligned to the recall points through the confidence,
and averaged from recall 0.1 to the largest recall reached (1.0 when that is below 0.1).
Barriers have no attribute or velocity error and a yaw period of pi; traffic cones have no
attribute, velocity or orientation error. A class without ground truth has AP 0 and TP
errors 1. NDS = (5 mAP + sum of max(0, 1 - mTP)) / 10. Scores may lie outside [0, 1] as
in the devkit, except where a negative one makes the devkit stop (an assertion that the
interpolated confidences never rise): then a `UserError` names it and gives no metrics.

Not applied: the devkit's bike-rack filter needs the bike-rack annotations, which the
submission format does not carry; a ground-truth file may add them (see `boxfile`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError
from sparsekit.eval.boxfile import BoxTable, Source, load_box_file, with_relevance
from sparsekit.eval.filters import EvalPair, apply_official_filters, pair_files
from sparsekit.eval.matching import candidate_pairs, greedy_match, planar_norm

TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_SUMMARY_NAMES = {
    "trans_err": "mATE",
    "scale_err": "mASE",
    "orient_err": "mAOE",
    "vel_err": "mAVE",
    "attr_err": "mAAE",
}
# TP errors that do not exist for a class (its entry is NaN and left out of the class mean).
UNDEFINED_TP = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}
N_RECALL = 101


# detection_cvpr_2019: a submission holds at most this many boxes per sample.
MAX_BOXES_PER_SAMPLE = 500


@dataclass(frozen=True)
class DetectionConfig:
    """The evaluation settings of the devkit's detection config."""

    class_range: Mapping[str, float]
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE
    # An int as in the devkit's detection_cvpr_2019.json, so that `cfg` serialises it as 5.
    mean_ap_weight: float = 5
    yaw_period: Mapping[str, float] = field(default_factory=lambda: {"barrier": np.pi})

    def __post_init__(self) -> None:
        # The devkit asserts these too (DetectionConfig.__init__, calc_ap); without them the
        # TP errors or the class ranges would be missing halfway through an evaluation.
        if set(self.class_range) != set(DETECTION_CLASSES):
            raise ValueError(
                f"class_range must give exactly the classes {', '.join(DETECTION_CLASSES)}; "
                f"got {', '.join(sorted(self.class_range))}"
            )
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(
                f"dist_th_tp {self.dist_th_tp} must be one of dist_ths {self.dist_ths}"
            )
        if not (0 <= self.min_recall <= 1 and 0 <= self.min_precision < 1):
            raise ValueError(
                f"min_recall must be in [0, 1] and min_precision in [0, 1), got "
                f"{self.min_recall} and {self.min_precision}"
            )

    def serialize(self) -> dict[str, Any]:
        """The settings as the devkit's `DetectionConfig.serialize` writes them (the `cfg` of
        its `metrics_summary.json`); the yaw periods are fixed in the devkit, so not listed."""
        return {
            "class_range": dict(self.class_range),
            "dist_fcn": "center_distance",
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }


DETECTION_CVPR_2019 = DetectionConfig(
    class_range={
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
)


def load_pair(
    gt: Source,
    pred: Source,
    config: DetectionConfig = DETECTION_CVPR_2019,
    relevance: Mapping[str, Sequence[bool]] | None = None,
) -> EvalPair:
    """Read, validate, pair and filter a ground-truth and a submission file (or parsed dicts).

    `relevance`, if given, replaces the ground truth's `relevant` flags (see `with_relevance`).
    """
    gt_file = load_box_file(gt, predictions=False)
    if relevance is not None:
        gt_file = replace(gt_file, boxes=with_relevance(gt_file.boxes, relevance, gt_file.name))
    pred_file = load_box_file(pred, predictions=True)
    pair = pair_files(gt_file, pred_file, config.max_boxes_per_sample)
    return apply_official_filters(pair, config.class_range, gt_file.bike_racks)


def evaluate(gt: Source, pred: Source, config: DetectionConfig = DETECTION_CVPR_2019) -> dict:
    """The nuScenes detection metrics of submission `pred` against ground truth `gt`.

    Args:
        gt, pred: paths of JSON files, or their parsed contents.
    Returns:
        `mAP`, `NDS`, `mATE`, `mASE`, `mAOE`, `mAVE`, `mAAE`, and per class `label_aps`
        (AP at each threshold, keyed "0.5", "1.0", ...), `mean_dist_aps` and
        `label_tp_errors` (NaN where undefined), the devkit's summary keys (`mean_ap`,
        `nd_score`, `tp_errors`, `tp_scores`, `cfg`) and the filtered box counts.
    """
    pair = load_pair(gt, pred, config)
    return detection_metrics(pair.gt, pair.pred, config, pred_name=pair.pred_name)


def detection_metrics(
    gt: BoxTable,
    pred: BoxTable,
    config: DetectionConfig = DETECTION_CVPR_2019,
    ignore: BoxTable | None = None,
    *,
    pred_name: str | None = None,
) -> dict:
    """The metrics of already paired and filtered boxes (`pred.sample` indexes `gt.tokens`).

    `ignore`: ground truth that neither counts as positive nor produces false positives:
    after matching against `gt`, unmatched predictions are matched the same greedy way
    against `ignore`, and those that match are left out of the precision-recall curve.
    `pred_name` names the submission in the error that negative scores can raise (see
    `_check_confidence_falls`).
    """
    # Rank order: descending score, ties to the later box, as the devkit's reversed sort.
    rank = np.lexsort((-np.arange(len(pred)), -pred.score))
    pred = pred.select(rank)
    n_cls = len(DETECTION_CLASSES)
    max_th = max(config.dist_ths)
    pred_key = pred.sample * n_cls + pred.label

    def pairs_with(truth: BoxTable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        truth_key = truth.sample * n_cls + truth.label
        xy = truth.translation[:, :2]
        return candidate_pairs(pred_key, pred.translation[:, :2], truth_key, xy, max_th)

    pairs = pairs_with(gt)
    ignore_pairs = None if ignore is None else pairs_with(ignore)
    npos = np.bincount(gt.label, minlength=n_cls)
    aps: dict[str, dict[str, float]] = {name: {} for name in DETECTION_CLASSES}
    tp_errors: dict[str, dict[str, float]] = {}
    for th in config.dist_ths:
        match = greedy_match(pairs, th, len(pred), len(gt))
        counted = np.ones(len(pred), dtype=bool)
        if ignore is not None and ignore_pairs is not None:
            spare = greedy_match(ignore_pairs, th, len(pred), len(ignore), allowed=match < 0)
            counted = spare < 0
        errors = _match_errors(gt, pred, match, config) if th == config.dist_th_tp else None
        for c, name in enumerate(DETECTION_CLASSES):
            rows = np.flatnonzero((pred.label == c) & counted)
            curves = metric_curves(
                match[rows] >= 0,
                pred.score[rows],
                int(npos[c]),
                None
                if errors is None
                else {k: v[rows[match[rows] >= 0]] for k, v in errors.items()},
            )
            _check_confidence_falls(curves["confidence"], pred, rows, name, th, pred_name)
            aps[name][str(float(th))] = average_precision(curves["precision"], config)
            if errors is not None:
                tp_errors[name] = {
                    m: np.nan if m in UNDEFINED_TP.get(name, ()) else tp_error(curves, m, config)
                    for m in TP_METRICS
                }
    return summarize(aps, tp_errors, config) | {"num_gt": len(gt), "num_pred": int(len(pred))}


def _match_errors(
    gt: BoxTable, pred: BoxTable, match: np.ndarray, config: DetectionConfig
) -> dict[str, np.ndarray]:
    """Per prediction `(P,)` TP errors against its match; NaN where it has none."""
    hit = np.flatnonzero(match >= 0)
    g, p = match[hit], pred.select(hit)
    inter = np.prod(np.minimum(p.size, gt.size[g]), axis=1)
    with np.errstate(over="ignore"):  # two volumes near a float's end: IoU 0, as the devkit's
        union = np.prod(p.size, axis=1) + np.prod(gt.size[g], axis=1) - inter
    periods = np.array([config.yaw_period.get(n, 2 * np.pi) for n in DETECTION_CLASSES])
    period = periods[p.label]
    yaw = (gt.yaw[g] - p.yaw + period / 2) % period - period / 2
    yaw = np.where(yaw > np.pi, yaw - 2 * np.pi, yaw)
    attr_gt = gt.attribute[g]
    values = {
        "trans_err": planar_norm(p.translation[:, :2] - gt.translation[g, :2]),
        "vel_err": planar_norm(p.velocity - gt.velocity[g]),
        "scale_err": 1.0 - inter / union,
        "orient_err": np.abs(yaw),
        "attr_err": np.where(attr_gt < 0, np.nan, 1.0 - (attr_gt == p.attribute)),
    }
    out = {m: np.full(len(pred), np.nan) for m in TP_METRICS}
    for m in TP_METRICS:
        out[m][hit] = values[m]
    return out


def _check_confidence_falls(
    confidence: np.ndarray,
    pred: BoxTable,
    rows: np.ndarray,
    name: str,
    th: float,
    pred_name: str | None,
) -> None:
    """Refuse what the devkit refuses: `DetectionMetricData` asserts that the 101 interpolated
    confidences never rise. Past the largest recall they are 0, so they rise there whenever
    the confidence at the largest recall is negative: a negative score, of a true positive or
    of a false positive ranked at that recall. The devkit then stops with an AssertionError
    and gives no metrics; here a `UserError` names the first negative score of the class."""
    if not (np.diff(confidence) > 0).any():
        return
    i = int(rows[np.flatnonzero(pred.score[rows] < 0)[0]])
    raise UserError(
        f"{float(pred.score[i])!r} is below 0, and the nuScenes devkit gives no metrics for this "
        f"submission: the {name} confidences at the {th} m threshold then rise to 0 past the "
        "largest recall, which its DetectionMetricData asserts never happens; give scores "
        ">= 0 (e.g. probabilities)",
        file=pred_name,
        key=f"results.{pred.tokens[pred.sample[i]]}[{pred.index[i]}].detection_score",
    )


def cummean(x: np.ndarray) -> np.ndarray:
    """Running mean ignoring NaN; all ones when every value is NaN (the devkit's convention)."""
    nan = np.isnan(x)
    if nan.all():
        return np.ones(len(x))
    total = np.nancumsum(x)
    count = np.cumsum(~nan)
    return np.divide(total, count, out=np.zeros_like(total), where=count != 0)


def metric_curves(
    is_tp: np.ndarray,
    score: np.ndarray,
    npos: int,
    match_errors: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Precision, confidence and TP error curves at 101 recall points for one class.

    Args:
        is_tp, score: `(P,)` the class's predictions in rank order.
        npos: its number of ground-truth boxes.
        match_errors: `(T,)` errors of the true positives in rank order, per TP metric.
    """
    recall = np.linspace(0, 1, N_RECALL)
    if npos == 0 or not is_tp.any():
        none = {"recall": recall, "precision": np.zeros(N_RECALL), "confidence": np.zeros(N_RECALL)}
        return none | {m: np.ones(N_RECALL) for m in TP_METRICS}
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    rec = tp / float(npos)
    curves = {
        "recall": recall,
        "precision": np.interp(recall, rec, tp / (fp + tp), right=0),
        "confidence": np.interp(recall, rec, score, right=0),
    }
    if match_errors is not None:
        match_conf = score[is_tp][::-1]
        for m in TP_METRICS:
            mean = cummean(np.asarray(match_errors[m], dtype=float))
            curves[m] = np.interp(curves["confidence"][::-1], match_conf, mean[::-1])[::-1]
    return curves


def average_precision(
    precision: np.ndarray, config: DetectionConfig = DETECTION_CVPR_2019
) -> float:
    """AP of a 101-point precision curve: recall points above `min_recall`, precision above
    `min_precision`, normalised to [0, 1]."""
    prec = precision[round(100 * config.min_recall) + 1 :] - config.min_precision
    return float(np.mean(np.maximum(prec, 0.0))) / (1.0 - config.min_precision)


def tp_error(
    curves: Mapping[str, np.ndarray], metric: str, config: DetectionConfig = DETECTION_CVPR_2019
) -> float:
    """Mean of a TP error curve from `min_recall` to the largest recall reached, else 1.0."""
    first = round(100 * config.min_recall) + 1
    nonzero = np.flatnonzero(curves["confidence"])
    last = int(nonzero[-1]) if nonzero.size else 0
    if last < first:
        return 1.0
    return float(np.mean(curves[metric][first : last + 1]))


def summarize(
    aps: Mapping[str, Mapping[str, float]],
    tp_errors: Mapping[str, Mapping[str, float]],
    config: DetectionConfig = DETECTION_CVPR_2019,
) -> dict:
    """mAP, mean TP errors and NDS from per-class APs and TP errors."""
    mean_dist_aps = {c: float(np.mean(list(v.values()))) for c, v in aps.items()}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    errors = {
        m: float(np.nanmean([tp_errors[c][m] for c in DETECTION_CLASSES])) for m in TP_METRICS
    }
    scores = {m: max(0.0, 1.0 - errors[m]) for m in TP_METRICS}
    # np.sum as the devkit's: from Python 3.12 on, the built-in sum of floats is compensated
    # and can round the total differently.
    total = config.mean_ap_weight * mean_ap + float(np.sum(list(scores.values())))
    nds = total / (config.mean_ap_weight + len(scores))
    out = {"mAP": mean_ap, "NDS": float(nds)}
    out |= {TP_SUMMARY_NAMES[m]: errors[m] for m in TP_METRICS}
    # The devkit's `metrics_summary.json` keys besides ours, so its readers find them here too;
    # all but `eval_time` (a wall time: the summary of two files is always the same here) and
    # `meta` (the submission's own, which its readers do not read back).
    return out | {
        "mean_ap": mean_ap,
        "nd_score": float(nds),
        "label_aps": {c: dict(v) for c, v in aps.items()},
        "mean_dist_aps": mean_dist_aps,
        "label_tp_errors": {c: dict(v) for c, v in tp_errors.items()},
        "tp_errors": errors,
        "tp_scores": scores,
        "cfg": config.serialize(),
    }
