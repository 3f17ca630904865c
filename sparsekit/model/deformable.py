"""Multi-view multi-scale deformable cross-attention, in pure PyTorch (`grid_sample`).

Each query places a few 3D sampling points around its reference point (learned offsets in
metres), projects them into every camera with its calibration, and samples every level of
that camera's feature pyramid bilinearly at the projected pixels (DETR3D / Sparse4D style).
The samples are mixed with weights that are a softmax over views x levels x points per head
(mmcv's multi-scale deformable attention, extended by a view axis); projections behind a
camera or outside its image get weight zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Points closer to the image plane than this (metres) count as behind the camera.
MIN_DEPTH = 0.1


@dataclass
class Cameras:
    """Calibration of the views of a batch.

    Attributes:
        intrinsics: `[B, V, 3, 3]` pixel-from-camera.
        extrinsics: `[B, V, 4, 4]` camera-from-ego (OpenCV camera: x right, y down, z forward).
        image_size: (H, W) in pixels of every view.
    """

    intrinsics: Tensor
    extrinsics: Tensor
    image_size: tuple[int, int]

    @property
    def views(self) -> int:
        return self.intrinsics.shape[1]


def project_points(points: Tensor, cams: Cameras) -> tuple[Tensor, Tensor]:
    """Ego-frame points `[B, N, 3]` into every view.

    Returns:
        grid: `[B, V, N, 2]` normalised image coordinates in [-1, 1] for `grid_sample`
            (align_corners False: -1 and 1 are the image's outer edges); invalid ones at -2.
        valid: `[B, V, N]` whether the point lies in front of the camera and inside its image.
    """
    rot = cams.extrinsics[..., :3, :3]
    trans = cams.extrinsics[..., :3, 3]
    cam = torch.einsum("bvij,bnj->bvni", rot, points) + trans.unsqueeze(2)
    pix = torch.einsum("bvij,bvnj->bvni", cams.intrinsics, cam)
    depth = pix[..., 2]
    uv = pix[..., :2] / depth.clamp(min=MIN_DEPTH).unsqueeze(-1)
    h, w = cams.image_size
    grid = torch.stack([uv[..., 0] / w, uv[..., 1] / h], -1) * 2.0 - 1.0
    valid = (depth > MIN_DEPTH) & (grid.abs() <= 1.0).all(-1)
    grid = torch.where(valid.unsqueeze(-1), grid, torch.full_like(grid, -2.0))
    return grid, valid


def ring_offsets(points: int, radius: float) -> Tensor:
    """A start pattern of `points` 3D offsets `[P, 3]`: the centre, then a ring at `radius`.

    Ring points alternate half a radius above and below the centre, so the first layer already
    sees some vertical extent of each object.
    """
    out = torch.zeros(points, 3)
    for i in range(1, points):
        angle = 2.0 * math.pi * (i - 1) / max(points - 1, 1)
        out[i] = torch.tensor(
            [radius * math.cos(angle), radius * math.sin(angle), radius * 0.5 * (-1) ** i]
        )
    return out


class MultiViewDeformableAttention(nn.Module):
    """Cross-attention from 3D-anchored queries to multi-view multi-scale feature maps.

    Args:
        dim: query width D.
        feature_dim: channels C of the feature maps.
        heads: attention heads (channels split as in mmcv; points are shared across heads).
        views: cameras V.
        levels: pyramid levels L.
        points: sampling points per query P.
        offset_scale: metres of the initial ring of sampling points around the reference.
    """

    def __init__(
        self,
        dim: int,
        feature_dim: int,
        heads: int,
        views: int,
        levels: int,
        points: int,
        offset_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads, self.views, self.levels, self.points = heads, views, levels, points
        self.offsets = nn.Linear(dim, points * 3)
        self.weights = nn.Linear(dim, heads * views * levels * points)
        self.value_proj = nn.Conv2d(feature_dim, dim, 1)
        self.output_proj = nn.Linear(dim, dim)
        # Offsets start as a fixed ring whatever the query; the layer learns to move them.
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():
            self.offsets.bias.copy_(ring_offsets(points, offset_scale).flatten())
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(
        self, query: Tensor, ref: Tensor, features: list[Tensor], cams: Cameras
    ) -> Tensor:
        """Context `[B, Q, D]` for queries `[B, Q, D]` (with position) at metric refs `[B, Q, 3]`.

        Args:
            features: per level `[B*V, C, h_l, w_l]`, views of one sample consecutive.
        """
        b, q, d = query.shape
        v, lv, p, nh = self.views, self.levels, self.points, self.heads
        points = ref.unsqueeze(2) + self.offsets(query).view(b, q, p, 3)  # [B, Q, P, 3]
        grid, valid = project_points(points.reshape(b, q * p, 3), cams)
        grid = grid.view(b * v, q, p, 2)
        sampled = []
        for level in features:
            value = self.value_proj(level)
            # [B*V, D, Q, P] -> [B, V, heads, D/heads, Q, P]
            s = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            sampled.append(s.view(b, v, nh, d // nh, q, p))
        sampled_all = torch.stack(sampled, 2)  # [B, V, L, heads, D/heads, Q, P]
        logits = self.weights(query).view(b, q, nh, v, lv, p)
        mask = valid.view(b, v, q, p).permute(0, 2, 1, 3)[:, :, None, :, None, :]
        logits = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
        weights = logits.flatten(3).softmax(-1).view_as(logits) * mask
        out = torch.einsum("bvlhdqp,bqhvlp->bqhd", sampled_all, weights)
        return self.output_proj(out.reshape(b, q, d))


__all__ = ["Cameras", "MultiViewDeformableAttention", "project_points", "ring_offsets"]
