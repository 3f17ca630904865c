"""Relevance targets for SToRe3D's heads, and the relevance losses over a pass's predictions.

Query heads: binary relevance, by one of the two definitions below. Token scorers: the
attention that the top-K relevant queries gave each token in the decoder's cross-attention
(`decoder_token_attention`), which the light attention of the backbone sites learns to predict.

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

from sparsekit.sparsity import AttentionTaps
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


@dataclass
class TokenPrediction:
    """Log token relevance of one backbone site, for the token relevance loss after the pass.

    Attributes:
        log_r: `[B * V, N]` log relevance of the active tokens, normalised over each sample's
            active tokens of all views (`heads.mean_attention`).
        index: `[B * V, N]` their positions in their image's token grid.
    """

    log_r: Tensor
    index: Tensor


def decoder_token_attention(
    taps: Sequence[tuple[Tensor, AttentionTaps]],
    top: Tensor,
    num_queries: int,
    views: int,
    grid: tuple[int, int],
) -> Tensor:
    """`r_i = 1/K sum_j A_{j->i}` from the decoder: the top-K queries' cross-attention on tokens.

    A sample's weight goes to the token (stride-16 cell of its camera's token grid) that its
    sampling point falls in; each query's distribution is averaged over the decoder layers
    that processed it, then over the K queries.

    Args:
        taps: per decoder layer, the dense positions `[B, Qa]` of its active queries and their
            taps (`SiteContext.attention`).
        top: `[B, K]` dense positions of the top-K relevant queries.
        num_queries: Q, the dense query layout.
        views: V.
        grid: the token grid (rows, cols) of one image.

    Returns:
        `[B, V * N]` (N = rows x cols), summing to 1 over each sample (to 0 where no top query
        was seen by any camera).
    """
    rows, cols = grid
    b, k = top.shape
    target = torch.zeros(b, views * rows * cols, device=top.device)
    seen = torch.zeros(b, k, device=top.device)
    per_query = []
    for index, tap in taps:
        # Where each top query sits in this layer's stream (-1: the layer did not process it).
        at = torch.full((b, num_queries), -1, dtype=torch.long, device=top.device)
        at.scatter_(1, index, torch.arange(index.shape[1], device=top.device).expand_as(index))
        pos = torch.gather(at, 1, top)  # [B, K]
        present = pos >= 0
        pos = pos.clamp(min=0).unsqueeze(-1)
        s = tap.view.shape[-1]
        view = torch.gather(tap.view, 1, pos.expand(-1, -1, s))
        uv = torch.gather(tap.uv, 1, pos.unsqueeze(-1).expand(-1, -1, s, 2))
        weight = torch.gather(tap.weight, 1, pos.expand(-1, -1, s)) * present.unsqueeze(-1)
        col = ((uv[..., 0] + 1) / 2 * cols).floor().long().clamp(0, cols - 1)
        row = ((uv[..., 1] + 1) / 2 * rows).floor().long().clamp(0, rows - 1)
        cell = (view * rows + row) * cols + col  # [B, K, S]
        per_query.append((cell, weight))
        seen = seen + present.float()
    for cell, weight in per_query:
        # Each query's layers count alike: its mean over the layers that processed it.
        share = weight / seen.clamp(min=1).unsqueeze(-1)
        target.scatter_add_(1, cell.flatten(1), share.flatten(1).float())
    mass = target.sum(1, keepdim=True)
    return torch.where(mass > 0, target / mass.clamp(min=1e-30), target)


def token_relevance_loss(
    predictions: Sequence[TokenPrediction], target: Tensor, views: int, tokens: int
) -> Tensor | None:
    """Mean KL divergence from the decoder's token attention to each site's token relevance.

    At a site that holds a subset of the tokens, the target is renormalised over that subset
    (the relevance there is a distribution over it). Samples whose target puts no mass on the
    site's tokens add nothing; None when no sample of any site has mass.

    Args:
        predictions: the token scorers' log relevance per site.
        target: `[B, V * N]` (`decoder_token_attention`), detached.
        views: V.
        tokens: N, tokens of one image's grid.
    """
    terms = []
    b = target.shape[0]
    offset = torch.arange(views, device=target.device).view(1, views, 1) * tokens
    for pred in predictions:
        log_r = pred.log_r.view(b, -1)  # [B, V * Na]: a sample's views side by side
        if pred.index.shape[0] == b:  # a joint stream's positions are the sample's already
            flat = pred.index
        else:
            flat = (pred.index.view(b, views, -1) + offset).flatten(1)
        t = torch.gather(target.to(log_r.device), 1, flat)
        mass = t.sum(1, keepdim=True)
        valid = mass.squeeze(1) > 0
        if not bool(valid.any()):
            continue
        t = t[valid] / mass[valid]
        kl = (torch.xlogy(t, t) - t * log_r[valid]).sum(1)
        terms.append(kl.mean())
    return torch.stack(terms).mean() if terms else None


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
    "TokenPrediction",
    "corridor_relevance",
    "decoder_token_attention",
    "matched_relevance",
    "plan_gt_relevance",
    "relevance_loss",
    "token_relevance_loss",
]
