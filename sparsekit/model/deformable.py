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
in one of two forms that give the same values and gradients (`sampling_maps` picks):

- without autograd (evaluation, benchmarks), one weighted gather per head and layer: the
  four taps of every sample, times its attention weight, summed by `F.embedding_bag` over the
  rows of a per-head table of all levels' features (`FeatureTable`), instead of a
  `grid_sample`, a product and a reduction per level. Most of a layer's time is outside the
  FLOPs that the counter sees, so the index work is laid out for the CPU's kernels (see
  `bilinear_taps`): a layer of the benchmark preset takes 7.5 ms on two threads (12.5 ms with
  per-level stacks and a per-head copy of every tap's row).
- with autograd (training), one `grid_sample` per level on a *mosaic* of the views laid side
  by side with one zero column between them (which makes bilinear sampling at a view's edge
  identical to zeros padding): on the CPU `embedding_bag`'s backward sorts its indices and
  costs more than `grid_sample`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.sparsity.site import AttentionTaps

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
    # At least float32 under a bfloat16 autocast too: there the einsums came out in bfloat16,
    # whose 8-bit mantissa put a mosaic's pixel coordinates (up to 6 x 101) 2-4 px apart, so
    # training sampled up to 5 cells off where evaluation (float32) samples.
    work = torch.promote_types(points.dtype, torch.float32)
    with torch.autocast(points.device.type, enabled=False):
        rot = extrinsics[..., :3, :3].to(work)
        trans = extrinsics[..., :3, 3].to(work)
        cam = torch.einsum("bvij,bnj->bvni", rot, points.to(work)) + trans.unsqueeze(2)
        pix = torch.einsum("bvij,bvnj->bvni", intrinsics.to(work), cam)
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
        heads: attention heads (blocks of rows).
    """

    rows: Tensor
    shapes: list[tuple[int, int]]
    starts: list[int]
    heads: int

    @property
    def per_head(self) -> int:
        """Rows per head, N."""
        return self.rows.shape[0] // self.heads


def feature_table(features: list[Tensor], heads: int) -> FeatureTable:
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
    return FeatureTable(rows, shapes, starts, heads)


def mosaic(level: Tensor, views: int) -> Tensor:
    """Views `[B*V, C, h, w]` side by side: `[B, C, h, V * (w + 1)]`, a zero column after each."""
    bv, c, h, w = level.shape
    padded = F.pad(level, (0, 1))  # [B*V, C, h, w + 1]
    return padded.view(bv // views, views, c, h, w + 1).permute(0, 2, 3, 1, 4).flatten(3)


def mosaic_grid(grid: Tensor, view: Tensor, width: int, views: int) -> Tensor:
    """Per-view normalised coordinates `[..., 2]` of view ids `[...]` into a level's mosaic."""
    px = (grid[..., 0] + 1) * (width / 2) - 0.5 + view * (width + 1)  # mosaic pixel centres
    gx = (px + 0.5) * (2.0 / (views * (width + 1))) - 1
    return torch.stack([gx, grid[..., 1]], -1)


def sampling_maps(features: list[Tensor], views: int, heads: int) -> FeatureTable | list[Tensor]:
    """What the cross-attention samples, from per-level maps `[B*V, C, h_l, w_l]`: the feature
    table when no gradient is needed, else the levels' mosaics (see the module docstring)."""
    if torch.is_grad_enabled():
        return [mosaic(level, views) for level in features]
    return feature_table(features, heads)


def bilinear_taps(grid: Tensor, sample: Tensor, table: FeatureTable) -> tuple[Tensor, Tensor]:
    """Rows and weights of the four bilinear taps of every sample on every level.

    Laid out `[L, 4, N]`, samples innermost: the elementwise work then runs on whole rows of N
    (the CPU kernels are several times slower on a short innermost axis of levels or taps).
    Tap `t` is corner `(x0 + t % 2, y0 + t // 2)`.

    Args:
        grid: `[N, 2]` normalised coordinates in a view (`grid_sample`'s, align_corners
            False); taps outside the map get weight zero (zeros padding).
        sample: `[N]` the sample's row offset `b * V + v` (its batch item and view).

    Returns:
        rows `[L, 4, N]` (int32) within a head's block and weights `[L, 4, N]`.
    """
    device, dtype = grid.device, grid.dtype
    shape = torch.tensor(table.shapes, device=device)  # [L, 2]: (h_l, w_l)
    h, w = shape[:, :1].to(dtype), shape[:, 1:].to(dtype)  # [L, 1]
    x = ((grid[:, 0] + 1) * w - 1) / 2  # [L, N], in pixels of each level
    y = ((grid[:, 1] + 1) * h - 1) / 2
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    xs, ys = torch.stack([x0, x0 + 1], 1), torch.stack([y0, y0 + 1], 1)  # [L, 2, N]
    wx = torch.stack([1 - fx, fx], 1) * ((xs >= 0) & (xs < w.unsqueeze(1)))
    wy = torch.stack([1 - fy, fy], 1) * ((ys >= 0) & (ys < h.unsqueeze(1)))
    weights = (wy.unsqueeze(2) * wx.unsqueeze(1)).flatten(1, 2)  # [L, 4, N]
    hi, wi = shape[:, :1, None].to(torch.int32), shape[:, 1:, None].to(torch.int32)  # [L, 1, 1]
    col = torch.minimum(xs.clamp(min=0).to(torch.int32), wi - 1)
    row = torch.minimum(ys.clamp(min=0).to(torch.int32), hi - 1)
    start = torch.tensor(table.starts, device=device, dtype=torch.int32).view(-1, 1, 1)
    first = (sample.to(torch.int32) * hi + row) * wi + start  # [L, 2, N]: each tap row's start
    rows = (first.unsqueeze(2) + col.unsqueeze(1)).flatten(1, 2)  # [L, 4, N]
    return rows, weights


def weighted_sample(table: FeatureTable, grid: Tensor, sample: Tensor, weights: Tensor) -> Tensor:
    """Per head, the weighted sum of bilinear samples over samples and levels: `[..., C]`.

    Args:
        grid: `[..., K, 2]` normalised coordinates of K samples in their views.
        sample: `[..., K]` each sample's row offset `b * V + v`.
        weights: `[..., heads, L, K]` the weight of each sample on each level, per head.
    """
    lead, k, heads = grid.shape[:-2], grid.shape[-2], table.heads
    m, levels = math.prod(lead), len(table.shapes)
    rows, taps = bilinear_taps(grid.reshape(-1, 2), sample.reshape(-1), table)  # [L, 4, M * K]
    # One bag per (item, head) of its L * 4 * K taps (their order inside a bag does not
    # matter). The taps' rows are the same for every head: one `embedding_bag` per head over
    # that head's block of the table reuses them, instead of offsetting a copy per head.
    rows = rows.view(levels, 4, m, k).permute(2, 0, 1, 3).reshape(m, -1)
    taps = taps.view(levels, 4, m, k).permute(2, 0, 1, 3).contiguous()  # [M, L, 4, K]
    per_head = weights.reshape(m, heads, levels, 1, k).transpose(0, 1).contiguous()
    bag_weights = (taps * per_head).to(table.rows.dtype).reshape(heads, m, -1)  # [heads, M, L*4*K]
    n = table.per_head
    out = [
        F.embedding_bag(
            rows, table.rows[i * n : (i + 1) * n], per_sample_weights=bag_weights[i], mode="sum"
        )
        for i in range(heads)
    ]
    return torch.cat(out, -1).view(*lead, -1)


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
        # `weights` is laid out (heads, views, levels, points) (the checkpoints' layout). The
        # forward pass computes its rows in (points, views, heads, levels) order, so that
        # choosing a point's views picks whole rows of heads x levels logits.
        order = torch.arange(heads * views * levels * points).view(heads, views, levels, points)
        self.register_buffer("logit_order", order.permute(3, 1, 0, 2).flatten(), persistent=False)

    def forward(
        self,
        query: Tensor,
        ref: Tensor,
        maps: FeatureTable | list[Tensor],
        cams: Cameras,
        record: list[AttentionTaps] | None = None,
    ) -> Tensor:
        """Context `[B, Q, D]` for queries `[B, Q, D]` (with position) at metric refs `[B, Q, 3]`.

        Args:
            maps: the feature maps of every level and view (`sampling_maps`, built once per
                frame with this layer's `heads`).
            record: if given, the call appends where it sampled (`AttentionTaps`).
        """
        b, q, _ = query.shape
        v, lv, p, nh, sv = self.views, self.levels, self.points, self.heads, self.view_slots
        k = p * sv  # samples per query: a point in each of its view slots
        points = ref.unsqueeze(2) + self.offsets(query).view(b, q, p, 3)  # [B, Q, P, 3]
        grid, valid = project_points(points.reshape(b, q * p, 3), cams)
        grid = grid.view(b, v, q, p, 2).permute(0, 2, 3, 1, 4)  # [B, Q, P, V, 2]
        valid = valid.view(b, v, q, p).permute(0, 2, 3, 1)  # [B, Q, P, V]
        # The first `sv` valid views of each point (stable: lower view ids first).
        slot = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[..., :sv]
        ok = torch.gather(valid, -1, slot)  # [B, Q, P, S]
        slot_grid = torch.gather(grid, 3, slot.unsqueeze(-1).expand(-1, -1, -1, -1, 2))
        order = self.get_buffer("logit_order")
        logits = F.linear(query, self.weights.weight[order], self.weights.bias[order])
        # Rows (b, q, p, v) of heads x levels logits; keep those of each point's view slots.
        first = torch.arange(b * q * p, device=slot.device).view(b, q, p, 1) * v
        logits = logits.view(-1, nh * lv)[(first + slot).flatten()]  # [B*Q*P*S, heads*L]
        # Samples in no view get no weight; if a query has none, its weights spread over
        # samples that read zeros (their grid lies off the map), so its context is zero.
        logits = logits.masked_fill(~ok.view(-1, 1), torch.finfo(logits.dtype).min)
        logits = logits.view(b, q, k, nh, lv).permute(0, 1, 3, 4, 2)  # [B, Q, heads, L, K]
        weights = logits.reshape(b, q, nh, lv * k).softmax(-1).view(b, q, nh, lv, k)
        if record is not None:
            # A query no camera sees spreads its weights over samples off every map: none.
            weight = weights.detach().sum(3).mean(2) * ok.view(b, q, k)
            record.append(
                AttentionTaps(slot.reshape(b, q, k), slot_grid.detach().reshape(b, q, k, 2), weight)
            )
        if isinstance(maps, FeatureTable):
            item = torch.arange(b, device=slot.device).view(b, 1, 1, 1) * v
            out = weighted_sample(
                maps, slot_grid.reshape(b, q, k, 2), (item + slot).reshape(b, q, k), weights
            )
        else:
            out = self._sample_mosaics(maps, slot_grid, slot, ok, weights)
        return self.output_proj(out)

    def _sample_mosaics(
        self, mosaics: list[Tensor], slot_grid: Tensor, slot: Tensor, ok: Tensor, weights: Tensor
    ) -> Tensor:
        """The weighted samples `[B, Q, C]` by `grid_sample` on each level's mosaic.

        Args:
            weights: `[B, Q, heads, L, P * S]`.
        """
        b, q, p, sv = slot.shape
        nh, v = self.heads, self.views
        c = mosaics[0].shape[1]
        # -> [B, heads, 1, L, P * S, Q], aligned with the samples below.
        weights = weights.permute(0, 2, 3, 4, 1).unsqueeze(2)
        out = weights.new_zeros(b, nh, c // nh, q)
        for i, level in enumerate(mosaics):
            width = level.shape[-1] // v - 1
            g = mosaic_grid(slot_grid, slot, width, v).view(b, q, p * sv, 2)
            g = torch.where(ok.view(b, q, p * sv, 1), g, torch.full_like(g, -2.0))
            # Heads as batch rows: the CPU kernels run faster on fewer channels at a time.
            # Samples laid out `[.., P * S, Q]`: the weighted sum then adds whole rows of Q
            # (several times faster than reducing a short innermost axis of P * S).
            s = F.grid_sample(
                level.reshape(b * nh, c // nh, *level.shape[-2:]),
                g.transpose(1, 2).repeat_interleave(nh, 0),
                mode="bilinear",
                padding_mode="zeros",
                align_corners=False,
            )
            # [B * heads, C / heads, P * S, Q] -> [B, heads, ...], weighted where it lies.
            out = out + (s.view(b, nh, c // nh, p * sv, q) * weights[:, :, :, i]).sum(-2)
        return out.flatten(1, 2).transpose(1, 2)


__all__ = [
    "Cameras",
    "FeatureTable",
    "MultiViewDeformableAttention",
    "bilinear_taps",
    "feature_table",
    "mosaic",
    "mosaic_grid",
    "pixel_coordinates",
    "project_points",
    "ring_offsets",
    "sampling_maps",
    "weighted_sample",
]
