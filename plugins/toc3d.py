"""ToC3D (Zhang et al. 2024): history-query-guided token compression for streaming 3D detectors.

What is reproduced (DYZhang09/ToC3D, `backbones/toc3d_eva_vit.py`, `backbones/toc3d_utils.py`,
`losses/token_selection_loss.py`):

- Scoring at 1/4, 2/4, 3/4 of the depth (one scorer per stage). With a valid temporal memory
  the scorer reads the newest `history` (64) memory queries, which the memory already moved
  into the current ego frame; their reference points are position-encoded, and queries and
  positions are modulated by StreamPETR's motion-aware layer norm; scores are the scaled dot
  products of the projected tokens with these queries, then `Linear(64 -> 2)` and a
  log-softmax. On the first frame of a sequence (no valid memory slot for a sample) that
  sample's tokens are scored by DynamicViT's `PredictorLG` instead. In training both branches
  run and each sample takes its own, as ToC3D does, so every parameter is in the graph.
- Every block from the first stage on is accelerated with the ratio of its stage: inside each
  window the top `floor(size * ratio)` tokens stay (`WindowTopKRouter`, the same count in
  every full window), the rest of the window is merged into one score-weighted representative
  that goes through the block with them, the merged tokens receive the representative's
  attention and MLP residuals, and the full grid is restored after the block (`MergeBuffer`).
  The stage's scores are computed once at its first block and reused by its other blocks,
  as in ToC3D. Global blocks are routed within the same windows as windowed ones.
- Schedules: `fast = [0.7, 0.5, 0.5]` (tkr 0.5), `faster = [0.5, 0.4, 0.3]` (tkr 0.3), chosen
  with `schedule`; `auto` takes `fast` for tkr >= 0.5 and `faster` below, scaled so that the
  last stage keeps exactly `tkr` (exact for 0.5 and 0.3; tkr 0.1 gives `[1/6, 2/15, 0.1]`,
  for which ToC3D has no schedule).
- Supervision: Gaussian focal loss (weight 5), averaged over tokens and stages as mmdet's
  `GaussianFocalLoss` (reduction "mean") does, of each stage's keep probability against a
  hard patch mask of the ground-truth boxes: each box's 8 corners are projected with the
  batch's calibration, the 2D box of the corners in front of the camera (as the nuScenes
  devkit's 2D boxes) is clipped to the image, and every patch it overlaps is marked 1.

Where the public code does something odd, we do the evidently intended thing:
- it weights merged tokens by `score / sum(score)` of *log*-probabilities (negative numbers,
  so the least likely keep gets the most weight); we weight by the keep probabilities,
  normalised within the window (the softmax of the log-probabilities, `MergeBuffer`);
- it pads partial windows with zero tokens scored -1e6 that can be merged into the
  representative; here a partial window is a smaller window and has no padding at all;
- it supervises a Gumbel-noised soft mask; we supervise the predicted keep probability;
- its 2D target box leaves out the last patch row and column when a box touches the image's
  right or bottom edge (an exclusive end clamped to size - 1); ours ends at the grid's edge;
- the first-frame predictor's input is multiplied by the previous stage's global top-k mask
  although every token is restored; here every token is scored as it is.

The memory exposes no per-entry ego pose, so the motion code is `[vx, vy, dt]` only (ToC3D
also feeds the 12 entries of the entry's relative ego pose). Queries are never touched.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.model.boxes import decode_boxes, normalize_points
from sparsekit.model.decoder import PointEmbedding
from sparsekit.model.memory import MemoryState
from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    ExplicitSchedule,
    KeepSchedule,
    MergeBuffer,
    Scores,
    SiteContext,
    SparsityState,
    Stream,
    StreamPolicy,
    Warmup,
    WindowTopKRouter,
)
from sparsekit.sparsity.losses import gaussian_focal_loss
from sparsekit.sparsity.plan import SparseConfig, StreamPlan
from sparsekit.sparsity.scorers import KEEP, PredictorLG, predictor_sites

SCHEDULES: dict[str, tuple[float, ...]] = {"fast": (0.7, 0.5, 0.5), "faster": (0.5, 0.4, 0.3)}
# Stash keys of this strategy in the pass's `SparsityState`.
STAGE_SCORES = "toc3d.scores"
RELEVANCE = "toc3d.relevance"


@dataclass
class ToC3DConfig(SparseConfig):
    """ToC3D keys.

    Attributes:
        schedule: `fast`, `faster`, or `auto` (by `tkr`); explicit `tokens.ratios` (one per
            stage) replace it.
        history: memory queries that guide the scores (the newest ones).
        relevance_weight: weight of the Gaussian focal loss on the token scores.
        pc_range: range `(x0, y0, z0, x1, y1, z1)` that normalises the history queries'
            reference points for their position encoding (the detector's `pc_range`).
        queries: ToC3D thins image tokens only; must stay disabled.
    """

    name: str = "toc3d"
    schedule: Literal["auto", "fast", "faster"] = "auto"
    history: int = 64
    relevance_weight: float = 5.0
    pc_range: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    queries: StreamPlan = field(default_factory=lambda: StreamPlan(enabled=False))

    def validate(self) -> None:
        super().validate()
        if self.queries.enabled:
            raise ValueError("queries.enabled: ToC3D thins image tokens only; set it to false")
        if self.tokens.ratios and self.schedule != "auto":
            raise ValueError(
                f"schedule: {self.schedule!r} given together with tokens.ratios; set one of them"
            )
        if self.schedule in SCHEDULES and not math.isclose(self.tkr, SCHEDULES[self.schedule][-1]):
            raise ValueError(
                f"tkr: {self.tkr} disagrees with schedule {self.schedule!r}, whose last stage "
                f"keeps {SCHEDULES[self.schedule][-1]}; set that tkr or schedule = 'auto'"
            )
        if self.history < 1:
            raise ValueError(f"history: {self.history} is below 1; use e.g. 64")
        if self.relevance_weight < 0:
            raise ValueError(f"relevance_weight: {self.relevance_weight} is negative; use e.g. 5")
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        if len(self.pc_range) != 6 or any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(
                f"pc_range: {list(self.pc_range)} is not [x0, y0, z0, x1, y1, z1] with each "
                "minimum below its maximum"
            )

    def stage_ratios(self) -> tuple[float, ...]:
        """The keep ratio of each stage (see the module docstring for `auto`)."""
        if self.tokens.ratios:
            return tuple(self.tokens.ratios)
        if self.schedule != "auto":
            return SCHEDULES[self.schedule]
        base = SCHEDULES["fast"] if self.tkr >= SCHEDULES["fast"][-1] else SCHEDULES["faster"]
        return tuple(min(1.0, r * self.tkr / base[-1]) for r in base)

    def keep_schedule(self, spec: DetectorSpec) -> tuple[list[int], KeepSchedule]:
        """The stages' first blocks, and the keep ratio of every block from the first stage on."""
        depth = spec.backbone_layers
        starts = sorted(set(self.tokens.layers)) or predictor_sites(depth)
        ratios = self.stage_ratios()
        if len(ratios) != len(starts):
            raise ValueError(
                f"tokens.ratios: {len(ratios)} stage ratios for {len(starts)} stages at blocks "
                f"{starts}; give one per stage"
            )
        if starts[-1] >= depth:
            raise ValueError(
                f"tokens.layers: {starts} has a block beyond the backbone's {depth}; "
                f"use 0 .. {depth - 1}"
            )
        ends = [*starts[1:], depth]
        by_layer = {
            layer: ratio
            for start, end, ratio in zip(starts, ends, ratios, strict=True)
            for layer in range(start, end)
        }
        return starts, KeepSchedule(
            ExplicitSchedule(by_layer), Warmup(self.warmup, self.warmup_steps)
        )


def fourier_features(t: Tensor, bands: int = 6) -> Tensor:
    """NeRF's encoding `[..., d] -> [..., 2 * bands * d]`: sin and cos at `2^0 .. 2^(bands-1)`."""
    freqs = 2.0 ** torch.arange(bands, dtype=t.dtype, device=t.device)
    angles = t.unsqueeze(-2) * freqs.unsqueeze(-1)  # [..., bands, d]
    return torch.stack([angles.sin(), angles.cos()], -2).flatten(-3)


def sine_embedding_1d(t: Tensor, feats: int, temperature: float = 10000.0) -> Tensor:
    """Transformer sinusoids `[..., feats]` of scalars `t` `[...]` (PETR's `pos2posemb1d`)."""
    dim_t = torch.arange(feats, dtype=torch.float32, device=t.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / feats)
    angles = t.float().unsqueeze(-1) * (2 * math.pi) / dim_t
    return torch.stack([angles[..., 0::2].sin(), angles[..., 1::2].cos()], -1).flatten(-2)


class MotionLayerNorm(nn.Module):
    """StreamPETR's motion-aware layer norm: `gamma(m) * LN(x) + beta(m)` for a motion code m.

    Starts as a plain layer norm (`gamma = 1`, `beta = 0`).
    """

    def __init__(self, motion_dim: int, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.reduce = nn.Sequential(nn.Linear(motion_dim, dim), nn.ReLU())
        self.gamma = nn.Linear(dim, dim)
        self.beta = nn.Linear(dim, dim)
        nn.init.zeros_(self.gamma.weight)
        nn.init.ones_(self.gamma.bias)
        nn.init.zeros_(self.beta.weight)
        nn.init.zeros_(self.beta.bias)

    def forward(self, x: Tensor, motion: Tensor) -> Tensor:
        code = self.reduce(motion)
        return self.gamma(code) * self.norm(x) + self.beta(code)


class HistoryQueries(nn.Module):
    """ToC3D's motion-aware history queries `[B, M, D]` from memory entries.

    `MLN_q(x, m) + MLN_p(MLP(PE(ref)), m) + time(PE(dt))` with `m` the Fourier code of
    `[vx, vy, dt]`; empty slots are zero, so they add nothing to the scores.
    """

    MOTION = 3 * 12

    def __init__(self, dim: int, pc_range: tuple[float, ...]) -> None:
        super().__init__()
        self.pc_range = tuple(pc_range)
        self.position = PointEmbedding(dim)
        self.motion_position = MotionLayerNorm(self.MOTION, dim)
        self.motion_content = MotionLayerNorm(self.MOTION, dim)
        self.time = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim))

    def forward(self, memory: MemoryState) -> Tensor:
        ref = normalize_points(memory.ref, self.pc_range).clamp(0.0, 1.0)
        motion = fourier_features(torch.cat([memory.velocity, memory.dt.unsqueeze(-1)], -1))
        pos = self.motion_position(self.position(ref), motion)
        pos = pos + self.time(sine_embedding_1d(memory.dt, memory.x.shape[-1]))
        queries = self.motion_content(memory.x, motion) + pos
        return queries * memory.valid.unsqueeze(-1).to(queries.dtype)


class HistoryTokenScorer(nn.Module):
    """Keep/drop log-probabilities `[B * V, N, 2]` of tokens from their affinity to history queries.

    Args:
        dim: token width C.
        query_dim: memory width D.
        num_queries: history queries Q (the newest memory entries; missing ones count as empty).
        pc_range: the detector's range, for the queries' position encoding.
    """

    def __init__(
        self, dim: int, query_dim: int, num_queries: int, pc_range: tuple[float, ...]
    ) -> None:
        super().__init__()
        self.num_queries = num_queries
        self.queries = HistoryQueries(query_dim, pc_range)
        self.proj = nn.Linear(dim, query_dim)
        self.aggregate = nn.Linear(num_queries, 2)
        self.scale = query_dim**-0.5

    def forward(self, x: Tensor, memory: MemoryState) -> Tensor:
        queries = self.queries(memory.newest(self.num_queries))  # [B, <=Q, D]
        queries = F.pad(queries, (0, 0, 0, self.num_queries - queries.shape[1]))
        b, (rows, n) = queries.shape[0], x.shape[:2]
        # Rows are sample-major (B x V images); one product per sample covers all its views.
        tokens = self.proj(x).reshape(b, rows // b * n, -1)  # [B, V * N, D]
        affinity = torch.einsum("bnd,bqd->bnq", tokens, queries) * self.scale
        return F.log_softmax(self.aggregate(affinity), -1).view(rows, n, 2)


class ToC3DScorer(nn.Module):
    """Scores tokens once per stage, from history queries where the memory holds them.

    Args:
        spec: the detector.
        starts: first block of each stage.
        config: the strategy's config.
    """

    def __init__(self, spec: DetectorSpec, starts: list[int], config: ToC3DConfig) -> None:
        super().__init__()
        self.starts = starts
        self.history = config.history
        c, d = spec.backbone_dim, spec.decoder_dim
        self.first_frame = nn.ModuleList(PredictorLG(c) for _ in starts)
        self.guided = nn.ModuleList(
            HistoryTokenScorer(c, d, config.history, config.pc_range) for _ in starts
        )

    def forward(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        stage = bisect.bisect_right(self.starts, ctx.layer) - 1
        cached = state.stash.get(STAGE_SCORES)
        if cached is None or cached[0] != stage:
            log_probs = self.log_probs(stage, stream, ctx)  # [B * V, N, 2]
            dense = log_probs.new_zeros(stream.x.shape[0], stream.total, 2)
            dense = dense.scatter(1, stream.index.unsqueeze(-1).expand(-1, -1, 2), log_probs)
            cached = (stage, dense[..., KEEP])
            state.stash[STAGE_SCORES] = cached
            if ctx.training:
                state.stash.setdefault(RELEVANCE, []).append(
                    dense[..., KEEP] - dense[..., 1 - KEEP]
                )
        return Scores(score=torch.gather(cached[1], 1, stream.index))

    def has_history(self, ctx: SiteContext, rows: int) -> Tensor | None:
        """Per image row `[B * V]`: whether its sample has a valid memory entry to guide it."""
        if ctx.memory is None:
            return None
        valid = ctx.memory.newest(self.history).valid.any(1)  # [B]
        return valid.repeat_interleave(rows // valid.shape[0])

    def log_probs(self, stage: int, stream: Stream, ctx: SiteContext) -> Tensor:
        """Keep/drop log-probabilities `[B * V, N, 2]` of the stage's scorer for each sample."""
        history = self.has_history(ctx, stream.x.shape[0])
        first = self.first_frame[stage]
        if history is None or not (ctx.training or bool(history.any())):
            return first(stream.x)
        guided = self.guided[stage](stream.x, ctx.memory)
        if not ctx.training and bool(history.all()):
            return guided
        return torch.where(history.view(-1, 1, 1), guided, first(stream.x))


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


class ToC3DStrategy(ComposedStrategy):
    """ToC3D: history-query-guided token scores; per-window top-k, the rest merged each block."""

    config_class = ToC3DConfig

    def __init__(self, config: ToC3DConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        starts, schedule = config.keep_schedule(spec)
        self.policies["backbone"] = StreamPolicy(
            scorer=ToC3DScorer(spec, starts, config),
            router=WindowTopKRouter(),
            buffer=MergeBuffer(),
            schedule=schedule,
        )

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        """The scorers' losses and the Gaussian focal relevance loss of every stage."""
        out = super().losses(state, targets)
        relevance = state.stash.pop(RELEVANCE, [])
        state.stash.pop(STAGE_SCORES, None)
        boxes = ground_truth_boxes(targets)
        weight = self.config.relevance_weight
        if not relevance or boxes is None or weight == 0:
            return out
        batch = targets["batch"]
        images = batch.get("images")
        size = images.shape[-2:] if images is not None else batch["image_size"].tolist()
        cams = batch["intrinsics"].float(), batch["extrinsics"].float()
        mask = box_patch_mask(boxes, *cams, tuple(size), self.spec.grid).to(relevance[0].device)
        loss = torch.stack([mean_gaussian_focal(logits, mask) for logits in relevance]).mean()
        out["relevance"] = weight * loss
        return out
