"""Losses that supervise relevance scorers (shared by the strategies that need them)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def gaussian_focal_loss(
    logits: Tensor,
    target: Tensor,
    *,
    alpha: float = 2.0,
    gamma: float = 4.0,
    valid: Tensor | None = None,
) -> Tensor:
    """CornerNet's Gaussian focal loss on relevance logits, normalised by the positives.

    Positives are the items whose target is 1; every other item is a negative whose penalty is
    reduced by `(1 - target) ** gamma`, so items near a positive (a Gaussian bump) cost little.

    Args:
        logits: predicted relevance logits, any shape.
        target: heat-map targets in [0, 1], same shape.
        alpha: focusing exponent on the prediction.
        gamma: exponent of the Gaussian penalty reduction for negatives.
        valid: optional boolean mask of the items that count.
    """
    logits = logits.float()
    target = target.float()
    log_p = F.logsigmoid(logits)
    log_not_p = F.logsigmoid(-logits)
    p = torch.sigmoid(logits)
    pos = target.ge(1.0 - 1e-6).float()
    pos_loss = -log_p * (1 - p).pow(alpha) * pos
    neg_loss = -log_not_p * p.pow(alpha) * (1 - target).pow(gamma) * (1 - pos)
    loss = pos_loss + neg_loss
    if valid is not None:
        loss = loss * valid.float()
        pos = pos * valid.float()
    return loss.sum() / pos.sum().clamp(min=1.0)
