"""Multi-view multi-scale deformable cross-attention, in pure PyTorch.

Each query places a few 3D sampling points around its reference point (learned offsets in
metres), projects them into every camera with its calibration, and samples every level of
that camera's feature pyramid bilinearly at the projected pixels (DETR3D / Sparse4D style).
The samples are mixed with weights that are a softmax over views x levels x points per head
(mmcv's multi-scale deformable attention, extended by a view axis); projections behind a
camera or outside its image get weight zero.

A point is seen by one camera, two where fields of view overlap, so sampling all V views
wastes most of the work: each point samples only its first `view_slots` valid views.
Sampling is `grid_sample`'s bilinear interpolation (zeros padding, `align_corners=False`),
written as one weighted gather: the four taps of every sample, times its attention weight,
summed by `F.embedding_bag` over the rows of a per-head table of all levels' features
(`FeatureTable`). That is the same sum as sampling each level and then weighting, in one
kernel instead of a `grid_sample`, a product and a reduction per level.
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


def pixel_coordinates(
    points: Tensor, intrinsics: Tensor, extrinsics: Tensor
) -> tuple[Tensor, Tensor]:
    """Ego-frame points `[B, N, 3]` in every view: OpenCV pixels `[B, V, N, 2]` and the depth
    along each camera's z axis `[B, V, N]` (pixels of points closer than `MIN_DEPTH` are
    meaningless; check the depth).

    Args:
        intrinsics: `[B, V, 3, 3]` pixel-from-camera; extrinsics: `[B, V, 4, 4]` camera-from-ego.
    """
    rot = extrinsics[..., :3, :3]
    trans = extrinsics[..., :3, 3]
    cam = torch.einsum("bvij,bnj->bvni", rot, points) + trans.unsqueeze(2)
    pix = torch.einsum("bvij,bvnj->bvni", intrinsics, cam)
    depth = pix[..., 2]
    return pix[..., :2] / depth.clamp(min=MIN_DEPTH).unsqueeze(-1), depth


def project_points(points: Tensor, cams: Cameras) -> tuple[Tensor, Tensor]:
    """Ego-frame points `[B, N, 3]` into every view.

    Returns:
        grid: `[B, V, N, 2]` normalised image coordinates in [-1, 1] for `grid_sample`
            (align_corners False: -1 and 1 are the image's outer edges); invalid ones at -2.
        valid: `[B, V, N]` whether the point lies in front of the camera and inside its image.
    """
    uv, depth = pixel_coordinates(points, cams.intrinsics, cams.extrinsics)
    h, w = cams.image_size
    # Pixel centres sit at integer coordinates (OpenCV), so the image spans [-0.5, W - 0.5].
    grid = torch.stack([(uv[..., 0] + 0.5) / w, (uv[..., 1] + 0.5) / h], -1) * 2.0 - 1.0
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


@dataclass
class FeatureTable:
    """Every pyramid level of every view of a batch as rows of one table, per head.

    Attributes:
        rows: `[heads * N, C / heads]`: head h's channels of position `(b, v, y, x)` of level l
            at row `h * N + starts[l] + ((b * V + v) * h_l + y) * w_l + x`.
        shapes: `(h_l, w_l)` of each level.
        starts: first row of each level within a head's block.
        views: cameras V per sample.
        heads: attention heads (blocks of rows).
    """

    rows: Tensor
    shapes: list[tuple[int, int]]
    starts: list[int]
    views: int
    heads: int

    @property
    def per_head(self) -> int:
        """Rows per head, N."""
        return self.rows.shape[0] // self.heads


def feature_table(features: list[Tensor], views: int, heads: int) -> FeatureTable:
    """The table of per-level maps `[B*V, C, h_l, w_l]` (batch-major, views inside)."""
    blocks, shapes, starts, n = [], [], [], 0
    for level in features:
        bv, c, h, w = level.shape
        block = level.view(bv, heads, c // heads, h, w).permute(1, 0, 3, 4, 2)
        blocks.append(block.reshape(heads, bv * h * w, c // heads))
        shapes.append((h, w))
        starts.append(n)
        n += bv * h * w
    rows = torch.cat(blocks, 1).reshape(heads * n, -1)
    return FeatureTable(rows, shapes, starts, views, heads)


def bilinear_taps(grid: Tensor, sample: Tensor, table: FeatureTable) -> tuple[Tensor, Tensor]:
    """Rows and weights of the four bilinear taps of every sample on every level.

    Args:
        grid: `[..., 2]` normalised coordinates in a view (`grid_sample`'s, align_corners
            False); taps outside the map get weight zero (zeros padding).
        sample: `[...]` the sample's row offset `b * V + v` (its batch item and view).

    Returns:
        rows `[..., L, 4]` within a head's block and weights `[..., L, 4]`.
    """
    rows, weights = [], []
    for (h, w), start in zip(table.shapes, table.starts, strict=True):
        x = ((grid[..., 0] + 1) * w - 1) / 2
        y = ((grid[..., 1] + 1) * h - 1) / 2
        x0, y0 = x.floor(), y.floor()
        fx, fy = x - x0, y - y0
        xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1).long()
        ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1).long()
        wx = torch.stack([1 - fx, fx, 1 - fx, fx], -1)
        wy = torch.stack([1 - fy, 1 - fy, fy, fy], -1)
        inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        flat = (sample.unsqueeze(-1) * h + ys.clamp(0, h - 1)) * w + xs.clamp(0, w - 1)
        rows.append(start + flat)
        weights.append(wx * wy * inside)
    return torch.stack(rows, -2), torch.stack(weights, -2)


def weighted_sample(table: FeatureTable, grid: Tensor, sample: Tensor, weights: Tensor) -> Tensor:
    """Per head, the weighted sum of bilinear samples over samples and levels: `[..., C]`.

    Args:
        grid: `[..., K, 2]` normalised coordinates of K samples in their views.
        sample: `[..., K]` each sample's row offset `b * V + v`.
        weights: `[..., heads, L, K]` the weight of each sample on each level, per head.
    """
    lead, heads = grid.shape[:-2], table.heads
    rows, taps = bilinear_taps(grid, sample, table)  # [..., K, L, 4]
    rows = rows.transpose(-3, -2).unsqueeze(-4)  # [..., 1, L, K, 4]
    offset = torch.arange(heads, device=rows.device).view(heads, 1, 1, 1) * table.per_head
    taps = taps.transpose(-3, -2).unsqueeze(-4) * weights.unsqueeze(-1)  # [..., heads, L, K, 4]
    bags = math.prod(lead) * heads
    out = F.embedding_bag(
        (rows + offset).reshape(bags, -1),
        table.rows,
        per_sample_weights=taps.reshape(bags, -1).to(table.rows.dtype),
        mode="sum",
    )  # [bags, C / heads]
    return out.view(*lead, -1)


class MultiViewDeformableAttention(nn.Module):
    """Cross-attention from 3D-anchored queries to multi-view multi-scale feature maps.

    Args:
        dim: query width D.
        feature_dim: channels C of the feature maps.
        heads: attention heads: groups of feature channels, each with its own weights
            (points are shared across heads).
        views: cameras V.
        levels: pyramid levels L.
        points: sampling points per query P.
        offset_scale: metres of the initial ring of sampling points around the reference.
        view_slots: views sampled per point (the first valid ones).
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
        view_slots: int = 2,
    ) -> None:
        super().__init__()
        if feature_dim % heads:
            raise ValueError(f"feature_dim {feature_dim} is not divisible by heads {heads}")
        self.heads, self.views, self.levels, self.points = heads, views, levels, points
        self.view_slots = min(view_slots, views)
        self.offsets = nn.Linear(dim, points * 3)
        self.weights = nn.Linear(dim, heads * views * levels * points)
        # No value projection before sampling (as Sparse4D): the pyramid's maps are already a
        # learned projection, and projecting them per layer costs more than the sampling.
        self.output_proj = nn.Linear(feature_dim, dim)
        # Offsets start as a fixed ring whatever the query; the layer learns to move them.
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():
            self.offsets.bias.copy_(ring_offsets(points, offset_scale).flatten())
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, query: Tensor, ref: Tensor, table: FeatureTable, cams: Cameras) -> Tensor:
        """Context `[B, Q, D]` for queries `[B, Q, D]` (with position) at metric refs `[B, Q, 3]`.

        Args:
            table: the feature maps of every level and view (`feature_table`, built once per
                frame with this layer's `heads`).
        """
        b, q, _ = query.shape
        v, lv, p, nh, sv = self.views, self.levels, self.points, self.heads, self.view_slots
        points = ref.unsqueeze(2) + self.offsets(query).view(b, q, p, 3)  # [B, Q, P, 3]
        grid, valid = project_points(points.reshape(b, q * p, 3), cams)
        grid = grid.view(b, v, q, p, 2).permute(0, 2, 3, 1, 4)  # [B, Q, P, V, 2]
        valid = valid.view(b, v, q, p).permute(0, 2, 3, 1)  # [B, Q, P, V]
        # The first `sv` valid views of each point (stable: lower view ids first).
        slot = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[..., :sv]
        ok = torch.gather(valid, -1, slot)  # [B, Q, P, S]
        slot_grid = torch.gather(grid, 3, slot.unsqueeze(-1).expand(-1, -1, -1, -1, 2))
        logits = self.weights(query).view(b, q, nh, v, lv, p).permute(0, 1, 5, 2, 4, 3)
        idx = slot[:, :, :, None, None, :].expand(-1, -1, -1, nh, lv, -1)
        logits = torch.gather(logits, -1, idx)  # [B, Q, P, heads, L, S]
        mask = ok[:, :, :, None, None, :]
        logits = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
        weights = logits.permute(0, 1, 3, 2, 4, 5).flatten(3).softmax(-1)
        weights = weights.view(b, q, nh, p, lv, sv) * mask.permute(0, 1, 3, 2, 4, 5)
        item = torch.arange(b, device=slot.device).view(b, 1, 1, 1) * v
        out = weighted_sample(
            table,
            slot_grid.reshape(b, q, p * sv, 2),
            (item + slot).reshape(b, q, p * sv),
            weights.permute(0, 1, 2, 4, 3, 5).reshape(b, q, nh, lv, p * sv),
        )
        return self.output_proj(out)


__all__ = [
    "Cameras",
    "FeatureTable",
    "MultiViewDeformableAttention",
    "bilinear_taps",
    "feature_table",
    "weighted_sample",
    "pixel_coordinates",
    "project_points",
    "ring_offsets",
]
