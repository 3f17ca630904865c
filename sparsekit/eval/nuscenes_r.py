"""nuScenes-R: the detection metrics restricted to a relevant area (RA) or to relevant motion (RM).

RA (`mAP_RA`, `NDS_RA`): the standard metrics over the boxes, ground truth and predictions
alike, whose centre is closer than `RelevantArea.radius` to the ego in the ground plane (the
devkit's `ego_dist`, which for a level ego is the distance in the ego frame; a box at exactly
the radius is outside, as at the class ranges' `ego_dist < range`; the area needs ego
positions, see `filters`). The default radius,
20 m, is about how far the ego travels in the 5-s relevance horizon at nuScenes' urban speeds
(~4 m/s), so RA approximates the region where relevant agents live without using the future.
Boxes are cut before matching, so a prediction inside the area whose object is just outside
counts as a false positive, as at the class-range borders of the standard metrics.

RM (`NDS_RM`, also `mAP_RM`): positives are the relevant ground truth (`"relevant": true` on a
ground-truth box, or a separate `relevance` mapping). Predictions are matched to them exactly
as in the standard metrics: those matched are the true positives, with their TP errors, and
relevant boxes left unmatched are the false negatives (recall is over relevant boxes only;
the labels come from ground-truth futures, so the misses are known). The paper
matches detections to RM-filtered ground truth "for true positives and false positives";
what it leaves open is the detections of non-relevant agents, which are right but not wanted
here. They are neither true nor false positives: unmatched predictions are matched, by the
same greedy rule and threshold, to the non-relevant ground truth, and those that find one are
removed from the precision-recall curve. Counting them as false positives would penalise a
detector for seeing parked cars; counting them as true positives would reward it for them.
Predictions matching nothing remain false positives, and a second detection of a non-relevant
box is one too, as duplicates are in the standard metrics.

Both variants keep every other rule of the standard metrics (class ranges, `num_pts == 0`,
all ten classes in the means): a class without relevant ground truth scores AP 0 and TP
errors 1, so on small sets, where some classes have no relevant agent, NDS_RM is low.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sparsekit.errors import UserError
from sparsekit.eval.boxfile import Source
from sparsekit.eval.detection import (
    DETECTION_CVPR_2019,
    DetectionConfig,
    detection_metrics,
    load_pair,
)
from sparsekit.eval.filters import EvalPair, ego_distance


@dataclass(frozen=True)
class RelevantArea:
    """The fixed area of the RA metrics: the open disc of `radius` metres around the ego (BEV)."""

    radius: float = 20.0

    def __post_init__(self) -> None:
        # 0, below 0 or NaN would keep no box and score every class 0; inf is no area at all.
        if not 0 < self.radius < math.inf:
            raise UserError(
                f"radius {self.radius}; give a positive, finite number of metres, e.g. 20",
                key="radius",
            )


def relevant_area_metrics(
    pair: EvalPair,
    area: RelevantArea = RelevantArea(),
    config: DetectionConfig = DETECTION_CVPR_2019,
) -> dict:
    """The detection metrics of the boxes inside `area`, applied to both sides before matching."""
    if not pair.ego_known:
        raise UserError(
            "RA metrics need ego positions: give ego_poses in the ground truth or "
            "ego_translation on every box",
            file=pair.gt_name,
            key="ego_poses",
        )
    gt = pair.gt.select(ego_distance(pair.gt) < area.radius)
    pred = pair.pred.select(ego_distance(pair.pred) < area.radius)
    return detection_metrics(gt, pred, config, pred_name=pair.pred_name)


def relevant_motion_metrics(pair: EvalPair, config: DetectionConfig = DETECTION_CVPR_2019) -> dict:
    """The detection metrics with relevant ground truth as positives and detections of
    non-relevant ground truth left out (see the module docstring)."""
    relevant = pair.gt.relevant
    if (relevant < 0).any():
        i = int(np.flatnonzero(relevant < 0)[0])
        raise UserError(
            'no relevance flag; RM metrics need "relevant": true/false on every ground-truth '
            "box, or a relevance mapping",
            file=pair.gt_name,
            key=f"results.{pair.gt.tokens[pair.gt.sample[i]]}[{pair.gt.index[i]}].relevant",
        )
    return detection_metrics(
        pair.gt.select(relevant == 1),
        pair.pred,
        config,
        ignore=pair.gt.select(relevant == 0),
        pred_name=pair.pred_name,
    )


def evaluate_all(
    gt: Source,
    pred: Source,
    relevance: Mapping[str, Sequence[bool]] | None = None,
    *,
    area: RelevantArea = RelevantArea(),
    config: DetectionConfig = DETECTION_CVPR_2019,
) -> dict:
    """Standard, RA and RM metrics of a submission, reading and filtering the files once.

    Args:
        gt, pred: paths of the ground-truth and submission JSON files, or their contents.
        relevance: per sample, one relevance flag per ground-truth box in file order; by
            default the boxes' own `"relevant"` flags.
    Returns:
        `mAP`, `NDS`, `mAP_RA`, `NDS_RA`, `mAP_RM`, `NDS_RM`, and the full metric dicts under
        `standard`, `RA` and `RM`.
    """
    pair = load_pair(gt, pred, config, relevance)
    standard = detection_metrics(pair.gt, pair.pred, config, pred_name=pair.pred_name)
    ra = relevant_area_metrics(pair, area, config)
    rm = relevant_motion_metrics(pair, config)
    return {
        "mAP": standard["mAP"],
        "NDS": standard["NDS"],
        "mAP_RA": ra["mAP"],
        "NDS_RA": ra["NDS"],
        "mAP_RM": rm["mAP"],
        "NDS_RM": rm["NDS"],
        "standard": standard,
        "RA": ra,
        "RM": rm,
    }
