"""Evaluation: nuScenes detection metrics and nuScenes-R relevance."""

from sparsekit.eval.corridor import corridor_distance
from sparsekit.eval.detection import DETECTION_CVPR_2019, DetectionConfig, evaluate
from sparsekit.eval.export import gt_boxes, submission_boxes, write_gt, write_submission
from sparsekit.eval.filters import SkippedBoxesWarning
from sparsekit.eval.nuscenes_r import RelevantArea, evaluate_all
from sparsekit.eval.relevance import (
    D_MIN,
    HORIZON_STEPS,
    choose_margin,
    plot_distance_cdf,
    relevance_labels,
)

__all__ = [
    "D_MIN",
    "DETECTION_CVPR_2019",
    "HORIZON_STEPS",
    "DetectionConfig",
    "RelevantArea",
    "SkippedBoxesWarning",
    "choose_margin",
    "corridor_distance",
    "evaluate",
    "evaluate_all",
    "gt_boxes",
    "plot_distance_cdf",
    "relevance_labels",
    "submission_boxes",
    "write_gt",
    "write_submission",
]
