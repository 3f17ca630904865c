"""ToC3D's supervision: patch masks of projected ground-truth boxes and the focal loss on them."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from sparsekit.model.boxes import decode_boxes
from sparsekit.sparsity.losses import gaussian_focal_loss


def box_corners(boxes: Tensor) -> Tensor:
    """The 8 corners `[M, 8, 3]` of boxes `[M, >=7]` `[x, y, z, l, w, h, yaw, ...]` (ego frame)."""
    signs = torch.tensor(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
        dtype=boxes.dtype,
        device=boxes.device,
    )
    local = signs * boxes[:, None, 3:6] / 2  # [M, 8, 3]
    cos, sin = boxes[:, 6].cos()[:, None], boxes[:, 6].sin()[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return torch.stack([x, y, local[..., 2]], -1) + boxes[:, None, :3]


def box_patch_mask(
    boxes: list[Tensor],
    intrinsics: Tensor,
    extrinsics: Tensor,
    image_size: tuple[int, int],
    grid: tuple[int, int],
    min_depth: float = 0.1,
) -> Tensor:
    """1 where a patch overlaps the 2D box of a projected ground-truth box: `[B * V, rows * cols]`.

    Args:
        boxes: per sample, boxes `[M, >=7]` in the ego frame.
        intrinsics: `[B, V, 3, 3]` pixel-from-camera.
        extrinsics: `[B, V, 4, 4]` camera-from-ego.
        image_size: (H, W) in pixels.
        grid: (rows, cols) of patches.
        min_depth: corners nearer than this (metres, camera z) count as behind the camera.
    """
    (h, w), (rows, cols) = image_size, grid
    views = intrinsics.shape[1]
    masks = []
    for b, sample in enumerate(boxes):
        if sample.numel() == 0:
            masks.append(intrinsics.new_zeros(views, rows * cols))
            continue
        corners = box_corners(sample.to(intrinsics.dtype)).reshape(-1, 3)  # [M * 8, 3]
        rot, trans = extrinsics[b, :, :3, :3], extrinsics[b, :, :3, 3]
        cam = torch.einsum("vij,pj->vpi", rot, corners) + trans[:, None]  # [V, M * 8, 3]
        pix = torch.einsum("vij,vpj->vpi", intrinsics[b], cam)
        front = (cam[..., 2] > min_depth).view(views, -1, 8)
        uv = (pix[..., :2] / pix[..., 2:].clamp(min=min_depth)).view(views, -1, 8, 2)
        inf = torch.full_like(uv, math.inf)
        lo = torch.where(front.unsqueeze(-1), uv, inf).amin(2).clamp(min=0.0)  # [V, M, 2]
        hi = torch.where(front.unsqueeze(-1), uv, -inf).amax(2)
        hi = torch.minimum(hi, hi.new_tensor([w, h]))
        stride = lo.new_tensor([w / cols, h / rows])
        first = torch.floor(lo / stride)
        last = torch.ceil(hi / stride)  # exclusive
        seen = front.any(2) & (hi > lo).all(-1)  # [V, M]
        col = torch.arange(cols, device=lo.device)
        row = torch.arange(rows, device=lo.device)
        in_col = (col >= first[..., :1]) & (col < last[..., :1])  # [V, M, cols]
        in_row = (row >= first[..., 1:]) & (row < last[..., 1:])  # [V, M, rows]
        cover = in_row.unsqueeze(-1) & in_col.unsqueeze(-2) & seen[..., None, None]
        masks.append(cover.any(1).flatten(1).to(intrinsics.dtype))  # [V, rows * cols]
    return torch.cat(masks, 0)


def ground_truth_boxes(targets: dict[str, Any]) -> list[Tensor] | None:
    """Per sample, ground-truth boxes `[M, 9]`: the detector's in-range targets, else the batch's
    own; None without either."""
    if "gt" in targets:
        return [decode_boxes(t.boxes) for t in targets["gt"]]
    batch = targets.get("batch") or {}
    return list(batch["boxes"]) if "boxes" in batch else None


def mean_gaussian_focal(logits: Tensor, target: Tensor) -> Tensor:
    """The core's Gaussian focal loss averaged over all items, as mmdet's reduction 'mean'."""
    positives = target.ge(1.0 - 1e-6).sum().clamp(min=1)
    return gaussian_focal_loss(logits, target) * positives / target.numel()


__all__ = ["box_corners", "box_patch_mask", "ground_truth_boxes", "mean_gaussian_focal"]
