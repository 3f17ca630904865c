"""Pairing a ground-truth file with a submission, and the official box filters.

The devkit evaluates only samples present in both files (it requires the sets to be equal),
at most 500 predictions per sample, and drops, from both sides, boxes beyond their class
range (ego distance >= range), boxes with `num_pts == 0` and bicycles or motorcycles inside a
bike rack. Here each of those is counted and reported once per file with a
`SkippedBoxesWarning` (a `UserWarning` through `warnings.warn`): nothing is dropped silently.

Ego positions (needed for the class ranges): the ground truth's `ego_poses` if it has them
(each box's `ego_translation` becomes its translation minus the sample's ego translation, the
devkit's `add_center_dist`); otherwise the boxes' own `ego_translation`, which then both files
must carry. With neither, the class ranges cannot be applied: a warning says so and every box
counts, as the devkit does for boxes whose `ego_translation` was never set.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError
from sparsekit.eval.boxfile import BoxFile, BoxTable
from sparsekit.eval.quaternion import rotation_matrices

_CYCLES = np.array([DETECTION_CLASSES.index("bicycle"), DETECTION_CLASSES.index("motorcycle")])


class SkippedBoxesWarning(UserWarning):
    """Boxes left out of the evaluation the way the official evaluation leaves them out."""


@dataclass(frozen=True)
class EvalPair:
    """Filtered ground truth and predictions over the same samples (`gt.tokens`).

    `pred.sample` indexes `gt.tokens`; rows keep file order, which breaks score ties exactly
    as the devkit does. `ego_known` says whether `ego_translation` is set on every box.
    """

    gt: BoxTable
    pred: BoxTable
    ego_known: bool
    gt_name: str
    pred_name: str


def pair_files(gt: BoxFile, pred: BoxFile, max_boxes_per_sample: int) -> EvalPair:
    """Check that both files cover the same samples, index predictions by the ground truth's
    samples and give every box its `ego_translation` where it can be known."""
    index = {token: i for i, token in enumerate(gt.boxes.tokens)}
    unknown = [t for t in pred.boxes.tokens if t not in index]
    if unknown:
        raise UserError(
            f"sample not in the ground truth {gt.name} ({len(unknown)} such samples)",
            file=pred.name,
            key=f"results.{unknown[0]}",
        )
    if len(pred.boxes.tokens) != len(index):
        missing = sorted(set(index) - set(pred.boxes.tokens))
        raise UserError(
            f"{len(missing)} ground-truth samples have no entry, e.g. {missing[0]!r}; a "
            "submission lists every sample, with an empty list where nothing was detected",
            file=pred.name,
            key="results",
        )
    counts = np.bincount(pred.boxes.sample, minlength=len(pred.boxes.tokens))
    over = np.flatnonzero(counts > max_boxes_per_sample)
    if over.size:
        raise UserError(
            f"{counts[over[0]]} boxes; at most {max_boxes_per_sample} per sample",
            file=pred.name,
            key=f"results.{pred.boxes.tokens[over[0]]}",
        )
    remap = np.array([index[t] for t in pred.boxes.tokens], dtype=np.int64)
    pred_boxes = replace(pred.boxes, tokens=gt.boxes.tokens, sample=remap[pred.boxes.sample])
    gt_boxes = gt.boxes
    if gt.ego_poses is not None:
        ego_t = np.array([gt.ego_poses[t][0] for t in gt.boxes.tokens]).reshape(-1, 3)
        gt_boxes = gt_boxes.with_columns(
            ego_translation=gt_boxes.translation - ego_t[gt_boxes.sample]
        )
        pred_boxes = pred_boxes.with_columns(
            ego_translation=pred_boxes.translation - ego_t[pred_boxes.sample]
        )
        return EvalPair(gt_boxes, pred_boxes, True, gt.name, pred.name)
    gt_has, pred_has = _has_ego(gt_boxes), _has_ego(pred_boxes)
    if gt_has is not pred_has and None not in (gt_has, pred_has):
        lacking, other = (gt, pred) if gt_has is False else (pred, gt)
        raise UserError(
            f"boxes lack ego_translation while {other.name} has it; give it on every box of "
            "both files, or ego_poses in the ground truth",
            file=lacking.name,
            key="results",
        )
    if False in (gt_has, pred_has):
        warnings.warn(
            f"{gt.name}: class ranges not applied: the ground truth has neither ego_poses nor "
            "ego_translation on its boxes, so every box counts whatever its distance",
            SkippedBoxesWarning,
            stacklevel=3,
        )
        return EvalPair(gt_boxes, pred_boxes, False, gt.name, pred.name)
    return EvalPair(gt_boxes, pred_boxes, True, gt.name, pred.name)


def _has_ego(boxes: BoxTable) -> bool | None:
    """True or False when the file's boxes do or do not carry ego_translation; None if empty."""
    if len(boxes) == 0:
        return None
    return bool(np.isfinite(boxes.ego_translation[0, 0]))


def ego_distance(boxes: BoxTable) -> np.ndarray:
    """Distance in the ground plane from the ego to each box centre, as the devkit's `ego_dist`."""
    with np.errstate(over="ignore"):  # inf beyond a float: beyond every class range
        return np.sqrt(np.sum(boxes.ego_translation[:, :2] ** 2, axis=1))


def apply_official_filters(
    pair: EvalPair, class_range: Mapping[str, float], bike_racks: Mapping[str, np.ndarray] | None
) -> EvalPair:
    """Drop what the devkit drops from both files (class range, `num_pts == 0`, bike racks)."""
    limits = np.array([class_range[name] for name in DETECTION_CLASSES], dtype=float)
    gt = _filter(pair.gt, pair.gt_name, limits, pair.ego_known, bike_racks, "ground-truth")
    pred = _filter(pair.pred, pair.pred_name, limits, pair.ego_known, bike_racks, "predicted")
    return EvalPair(gt, pred, pair.ego_known, pair.gt_name, pair.pred_name)


def _filter(
    boxes: BoxTable,
    name: str,
    limits: np.ndarray,
    ego_known: bool,
    bike_racks: Mapping[str, np.ndarray] | None,
    what: str,
) -> BoxTable:
    far = (ego_distance(boxes) >= limits[boxes.label]) if ego_known else np.zeros(len(boxes), bool)
    empty = ~far & (boxes.num_pts == 0)
    racked = ~far & ~empty & _in_bike_rack(boxes, bike_racks)
    dropped = far | empty | racked
    if dropped.any():
        warnings.warn(
            f"{name}: {int(dropped.sum())} of {len(boxes)} {what} boxes not evaluated, as the "
            f"official evaluation does: {int(far.sum())} beyond their class range, "
            f"{int(empty.sum())} with num_pts == 0, {int(racked.sum())} cycles in a bike rack",
            SkippedBoxesWarning,
            stacklevel=4,
        )
    return boxes.select(~dropped)


def _in_bike_rack(boxes: BoxTable, bike_racks: Mapping[str, np.ndarray] | None) -> np.ndarray:
    """Whether each bicycle/motorcycle centre lies inside (boundary included) a rack box.

    Decided as the devkit's `points_in_box` decides, rounding included, because a cycle on a
    rack face goes either way by one ulp: from the rack's corners (`_box_corners`), a point is
    inside when its offset from the first corner, projected on each of the three edges leaving
    that corner, lies in [0, edge . edge]. Each projection is a 3-term dot product taken by the
    same BLAS dot routine as the devkit's `np.dot` (stacked (1, 3) @ (3, 1) products).
    """
    inside = np.zeros(len(boxes), dtype=bool)
    if not bike_racks:
        return inside
    cycles = np.flatnonzero(np.isin(boxes.label, _CYCLES))
    token_index = {t: i for i, t in enumerate(boxes.tokens)}
    for token, racks in bike_racks.items():
        rows = cycles[boxes.sample[cycles] == token_index[token]]
        if not rows.size:
            continue
        centres = boxes.translation[rows]  # (M, 3)
        for rack in racks:
            corners = _box_corners(rack[:3], rack[3:6], rack[6:10])  # (3, 8)
            first = corners[:, 0]
            edges = corners[:, [4, 1, 3]].T - first  # (3, 3): along l, w, h
            offset = centres - first  # (M, 3)
            proj = np.matmul(offset[:, None, None, :], edges[None, :, :, None])[..., 0, 0]
            limit = np.array([np.dot(e, e) for e in edges])
            inside[rows] |= ((proj >= 0) & (proj <= limit)).all(axis=1)
    return inside


def _box_corners(centre: np.ndarray, size: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The eight corners `(3, 8)` of a box (`size` [w, l, h]) in the order and rounding of the
    devkit's `Box.corners`: the first four at +l/2 (the first of them at +w/2, +h/2), rotated
    with one 3x3 @ 3x8 product, then the centre added."""
    w, length, h = size
    sign_l = np.array([1, 1, 1, 1, -1, -1, -1, -1])
    sign_w = np.array([1, -1, -1, 1, 1, -1, -1, 1])
    sign_h = np.array([1, 1, -1, -1, 1, 1, -1, -1])
    local = np.vstack((length / 2 * sign_l, w / 2 * sign_w, h / 2 * sign_h))
    return np.dot(rotation_matrices(q)[0], local) + np.asarray(centre, dtype=np.float64)[:, None]
