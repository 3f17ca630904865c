"""Set-prediction losses: sigmoid focal classification and L1 box regression after Hungarian
matching (scipy's `linear_sum_assignment`), as in DETR3D / StreamPETR, plus the losses of
denoising queries, whose targets are known without matching.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from sparsekit.model.config import LossConfig
from sparsekit.sparsity.routers import uniform

# Matching compares boxes without velocity, as DETR3D's assigner does.
MATCH_DIMS = 8
# Denoising queries noised further than this (in half-sizes) should predict background.
DN_SPLIT = 0.75


@dataclass
class Targets:
    """Ground truth of one sample.

    Attributes:
        labels: `[M]` class ids.
        boxes: `[M, 10]` encoded boxes (see `boxes.encode_boxes`).
    """

    labels: Tensor
    boxes: Tensor


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Summed focal loss of logits `[N, K]` against 0/1 targets `[N, K]` (RetinaNet's form)."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * (1 - p_t) ** gamma * ce).sum()


def focal_cost(logits: Tensor, labels: Tensor, alpha: float, gamma: float) -> Tensor:
    """Matching cost `[N, M]`: focal loss of calling prediction n class `labels[m]` minus that
    of calling it background (mmdet's FocalLossCost)."""
    p = logits.sigmoid()
    eps = 1e-12
    neg = -(1 - p + eps).log() * (1 - alpha) * p**gamma
    pos = -(p + eps).log() * alpha * (1 - p) ** gamma
    return pos[:, labels] - neg[:, labels]


@torch.no_grad()
def hungarian_match(
    logits: Tensor, boxes: Tensor, target: Targets, cfg: LossConfig
) -> tuple[Tensor, Tensor]:
    """Optimal one-to-one assignment of predictions `[N, K]`, `[N, 10]` to one sample's targets.

    Returns:
        prediction indices `[m]` and target indices `[m]`, m = min(N, M), sorted by prediction.
    """
    if target.labels.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=logits.device)
        return empty, empty
    # As StreamPETR's assigner: both sides scaled by the code weights before the L1 cost, so
    # that the matching weighs the coordinates as the regression loss does.
    weights = boxes.new_tensor(cfg.code_weights[:MATCH_DIMS], dtype=torch.float32)
    cost = cfg.match_cls * focal_cost(
        logits.float(), target.labels, cfg.focal_alpha, cfg.focal_gamma
    ) + cfg.match_l1 * torch.cdist(
        boxes[:, :MATCH_DIMS].float() * weights,
        target.boxes[:, :MATCH_DIMS].float() * weights,
        p=1,
    )
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    device = logits.device
    return torch.as_tensor(rows, device=device), torch.as_tensor(cols, device=device)


def _weighted_l1(pred: Tensor, target: Tensor, cfg: LossConfig) -> Tensor:
    """Code-weighted L1 summed over boxes; a target coordinate that is not finite (a nuScenes
    velocity the devkit cannot derive is NaN) adds nothing, and no gradient. StreamPETR leaves
    such a box out of the regression altogether; here its centre, size and heading still count.
    """
    known = torch.isfinite(target)
    weights = pred.new_tensor(cfg.code_weights) * known
    return ((pred - torch.where(known, target, 0.0)).abs() * weights).sum()


def mean_box_count(targets: list[Targets]) -> float:
    """The normaliser of the set losses: this process's target boxes, averaged over the
    processes of a distributed run, at least 1 (DETR's and mmdet's heads do the same). DDP
    averages the processes' gradients, so each process dividing by the mean count makes that
    average the gradient of the whole batch's loss over all its boxes, however they fall
    between the processes; each dividing by its own count would weigh a box in a sparse
    sample more than one in a crowded sample elsewhere."""
    count = float(sum(len(t.labels) for t in targets))
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        device = targets[0].boxes.device if targets else torch.device("cpu")
        total = torch.tensor([count], dtype=torch.float64, device=device)
        dist.all_reduce(total)
        count = float(total.item()) / dist.get_world_size()
    return max(1.0, count)


def set_loss(
    logits: Tensor, boxes: Tensor, targets: list[Targets], cfg: LossConfig, num_gt: float
) -> tuple[dict[str, Tensor], list[tuple[Tensor, Tensor]]]:
    """Weighted focal and L1 losses of one decoder layer's predictions `[B, N, K]`, `[B, N, 10]`.

    Both are normalised by `num_gt`, the number of targets in the batch (at least 1;
    `mean_box_count`, averaged over processes), as mmdet normalises by the number of positives.

    Returns:
        `{"cls", "l1"}` and, per sample, the matching (prediction indices, target indices).
    """
    # The losses in float32 where a bfloat16 autocast made the predictions: its 8-bit
    # mantissa put the focal loss 0.1% and its gradient 0.5% off.
    logits, boxes = logits.float(), boxes.float()
    b, n, k = logits.shape
    cls_targets = torch.zeros_like(logits)
    matched_pred, matched_gt, matches = [], [], []
    for i, target in enumerate(targets):
        rows, cols = hungarian_match(logits[i], boxes[i], target, cfg)
        matches.append((rows, cols))
        cls_targets[i, rows, target.labels[cols]] = 1.0
        matched_pred.append(boxes[i, rows])
        matched_gt.append(target.boxes[cols])
    focal = sigmoid_focal_loss(
        logits.flatten(0, 1), cls_targets.flatten(0, 1), cfg.focal_alpha, cfg.focal_gamma
    )
    l1 = _weighted_l1(torch.cat(matched_pred), torch.cat(matched_gt), cfg)
    losses = {"cls": cfg.cls_weight * focal / num_gt, "l1": cfg.l1_weight * l1 / num_gt}
    return losses, matches


def denoise_queries(
    targets: list[Targets],
    groups: int,
    noise: float,
    pc_range: tuple[float, ...],
    generator: torch.Generator | None = None,
    budget: int | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """Denoising queries from noised ground truth (DN-DETR, as StreamPETR's `prepare_for_dn`).

    Each of `groups` copies of every target gets its centre moved by up to `noise` half-sizes
    per axis; a copy moved further than `DN_SPLIT` (in half-sizes) must predict background.
    Samples are padded to the same count. With a `budget` (the number of matching queries),
    crowded scenes get fewer groups, at least one; StreamPETR's head computes such a count but
    its release repeats all of its groups whatever the scene.

    Returns:
        None without targets; else metric reference points `[B, E, 3]`, labels `[B, E]`
        (-1 negative, -2 padding), target boxes `[B, E, 10]`, and the group mask `[E, E]`
        (True where a query must not attend: across groups).
    """
    most = max(len(t.labels) for t in targets)
    if most == 0:
        return None
    if budget is not None:
        groups = max(1, min(groups, budget // most))
    b, e = len(targets), groups * most
    device = targets[0].boxes.device
    ref = torch.zeros(b, e, 3, device=device)
    labels = torch.full((b, e), -2, dtype=torch.long, device=device)
    boxes = torch.zeros(b, e, 10, device=device)
    for i, t in enumerate(targets):
        m = len(t.labels)
        if m == 0:
            continue
        rand = uniform((groups, m, 3), generator, device) * 2 - 1
        half = t.boxes[:, 3:6].exp() / 2  # half of (l, w, h); near enough as a noise scale
        centre = t.boxes[:, :3] + rand * half * noise  # [groups, m, 3]
        slots = (torch.arange(groups, device=device)[:, None] * most
                 + torch.arange(m, device=device)).flatten()  # fmt: skip
        ref[i, slots] = centre.flatten(0, 1)
        noisy_labels = t.labels.expand(groups, m).clone()
        noisy_labels[rand.norm(dim=-1) > DN_SPLIT] = -1
        labels[i, slots] = noisy_labels.flatten()
        boxes[i, slots] = t.boxes.expand(groups, m, 10).flatten(0, 1)
    lo = ref.new_tensor(pc_range[:3])
    hi = ref.new_tensor(pc_range[3:])
    ref = torch.maximum(torch.minimum(ref, hi), lo)
    group = torch.arange(e, device=device) // most
    mask = group[:, None] != group[None, :]
    return ref, labels, boxes, mask


def denoise_loss(
    logits: Tensor, boxes: Tensor, labels: Tensor, target_boxes: Tensor, cfg: LossConfig
) -> dict[str, Tensor]:
    """Losses of denoising queries with known targets: focal over the real ones, L1 over the
    positives only (a query noised past `DN_SPLIT` learns to call its place background, not to
    regress a box it is not on; StreamPETR's release regresses the negatives too, towards the
    box they were noised from).

    Args:
        logits: `[B, E, K]`; boxes: `[B, E, 10]`.
        labels: `[B, E]` class id, `-1` for a negative (background) query, `-2` for padding.
        target_boxes: `[B, E, 10]` encoded ground truth of each query.
    """
    logits, boxes = logits.float(), boxes.float()  # as `set_loss`
    real = labels > -2
    pos = labels >= 0
    num = pos.sum().clamp(min=1).float()
    cls_targets = torch.zeros_like(logits)
    cls_targets[pos] = F.one_hot(labels[pos], logits.shape[-1]).to(logits.dtype)
    focal = sigmoid_focal_loss(logits[real], cls_targets[real], cfg.focal_alpha, cfg.focal_gamma)
    l1 = _weighted_l1(boxes[pos], target_boxes[pos], cfg)
    w = cfg.dn_weight
    return {"dn_cls": w * cfg.cls_weight * focal / num, "dn_l1": w * cfg.l1_weight * l1 / num}


__all__ = [
    "DN_SPLIT",
    "MATCH_DIMS",
    "Targets",
    "denoise_loss",
    "denoise_queries",
    "focal_cost",
    "hungarian_match",
    "mean_box_count",
    "set_loss",
    "sigmoid_focal_loss",
]
