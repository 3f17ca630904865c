"""Relevance targets for SToRe3D's query heads, and the relevance loss over a pass's predictions.

`det`: a query is relevant when the detector's Hungarian matching assigns it a ground-truth
box. `plan`: when the box it is matched to is planning-relevant, i.e. the agent's future
interaction corridor comes within `d_min` of the ego's over H = 5 s (nuScenes-R labels,
`sparsekit.eval.relevance.relevance_labels`, from the batch's `future` and `ego_future`).

The detector hands `Strategy.losses` the targets `{"batch", "matches", "gt_inside", ...}`
(`Detector.losses`): `matches` per sample `(query positions [m], gt positions [m])` into the
dense query layout and into the training ground truth (boxes inside the detection range that a
camera sees), `gt_inside` per sample the mask `[M_b]` of the batch's boxes that made it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sparsekit.sparsity.losses import gaussian_focal_loss

Matches = Sequence[tuple[Tensor, Tensor]]


@dataclass
class RelevancePrediction:
    """Relevance logits of the queries one head scored, for the loss after the pass.

    Attributes:
        logits: `[B, N]` relevance logits.
        index: `[B, N]` the queries' positions in the dense query layout.
    """

    logits: Tensor
    index: Tensor


def matched_relevance(
    matches: Matches, num_queries: int, gt_relevant: Sequence[Tensor] | None = None
) -> Tensor:
    """Targets `[B, Q]` (0/1): queries matched to a ground-truth box (that is relevant, if given).

    Args:
        matches: per sample, (query positions, gt positions) of the final matching.
        num_queries: Q, the dense query layout.
        gt_relevant: per sample a boolean `[M]` over the matched ground truth; None for `det`.
    """
    device = matches[0][0].device if matches else torch.device("cpu")
    target = torch.zeros(len(matches), num_queries, device=device)
    for b, (rows, cols) in enumerate(matches):
        rows = rows.long()
        if gt_relevant is not None:
            rows = rows[gt_relevant[b].to(rows.device)[cols.long()]]
        target[b, rows] = 1.0
    return target


def corridor_relevance(boxes: Tensor, future: Tensor, ego_future: Tensor, d_min: float) -> Tensor:
    """Which agents of one sample are planning-relevant, `[M]` bool.

    Args:
        boxes: `[M, 9]` ego-frame boxes `[x, y, z, l, w, h, yaw, vx, vy]` (sizes for corridors).
        future: `[M, T, 3]` each agent's `[x, y, yaw]` now and at the next keyframes; NaN where
            it is not annotated.
        ego_future: `[T, 3]` the ego's, likewise.
        d_min: corridor margin in metres.
    """
    # Imported here so the detection variant needs neither the data nor the eval package.
    from sparsekit.eval.relevance import sample_relevance

    def numpy(t: Tensor) -> np.ndarray:
        return t.detach().cpu().double().numpy()

    return torch.from_numpy(sample_relevance(numpy(boxes), numpy(future), numpy(ego_future), d_min))


def plan_gt_relevance(targets: dict[str, Any], d_min: float) -> list[Tensor]:
    """Per sample, which ground truth inside the detection range is planning-relevant `[M']`."""
    batch = targets["batch"]
    missing = [k for k in ("boxes", "future", "ego_future") if k not in batch]
    if missing:
        raise ValueError(
            f"variant: 'plan' needs the batch's {', '.join(missing)} (agent and ego futures) "
            "for corridor labels; use variant = 'det' on data without futures"
        )
    out = []
    for b, boxes in enumerate(batch["boxes"]):
        relevant = corridor_relevance(boxes, batch["future"][b], batch["ego_future"][b], d_min)
        inside = targets.get("gt_inside")
        out.append(relevant[inside[b].cpu()] if inside is not None else relevant)
    return out


def relevance_loss(
    predictions: Sequence[RelevancePrediction], target: Tensor, top: int | None
) -> Tensor:
    """Mean Gaussian focal loss of the relevance predictions against dense targets `[B, Q]`.

    Args:
        predictions: the heads' logits with the queries' dense positions.
        target: 0/1 relevance of every query of the dense layout.
        top: the paper's "Top Q": supervise the `top` highest-relevance queries of each
            prediction and every relevant one; None supervises all of them ("All Q").

    "Top Q" read literally, the top-K alone, can never raise a relevant query that the head
    does not already rank in its top K, and the Gaussian focal loss of a confident negative
    is near zero (`(1 - y)^4 p^2 log(1 - p)`): with no relevant query in a head's top K, as
    in a freshly built detector's first pass, that head hardly learns.
    Adding the relevant queries keeps what distinguishes the two settings, which negatives
    are supervised: the hard ones the head ranks highest, or all of them.
    """
    terms = []
    for pred in predictions:
        y = torch.gather(target.to(pred.logits.device), 1, pred.index)
        valid = None
        if top is not None and top < pred.logits.shape[1]:
            chosen = torch.topk(pred.logits.detach(), top, dim=1).indices
            valid = torch.zeros_like(y, dtype=torch.bool).scatter(1, chosen, True) | (y > 0)
        terms.append(gaussian_focal_loss(pred.logits, y, valid=valid))
    return torch.stack(terms).mean()


__all__ = [
    "RelevancePrediction",
    "corridor_relevance",
    "matched_relevance",
    "plan_gt_relevance",
    "relevance_loss",
]
