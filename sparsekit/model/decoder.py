"""DETR3D-style decoder: 3D-anchored queries, self-attention with temporal memory as extra
keys, multi-view deformable cross-attention, FFN, and iterative box refinement.

Queries flow through the layers as a `Stream` (like image tokens in the backbone), so a
strategy may thin them at the sites `decoder.<i>` before each layer. Fields of the query stream:

- `"ref"` `[B, Q, 3]`: reference point, metric, current ego frame. Refined after every layer
  (the predicted box centre, detached, as in DETR3D's iterative refinement).
- `"logits"` `[B, Q, K]` and `"boxes"` `[B, Q, 10]` (encoded, see `boxes.py`): the latest
  prediction of each query, from the last layer it went through. After `strategy.finish`
  these make the final predictions of the complete query set.
- `"context"` `[B, Q, D]`: the query's deformable cross-attention output at the last layer it
  went through (SToRe3D's query relevance head reads `[x || context]`).
- `"score_prior"` `[B, Q, K]` (optional): logits added to the query's class logits in every
  layer (the image queries' heat-map scores, `DecoderConfig.image_prior`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from sparsekit.model.boxes import (
    CENTER,
    ENCODED_DIM,
    denormalize_points,
    inverse_sigmoid,
    normalize_points,
)
from sparsekit.model.config import DecoderConfig
from sparsekit.model.deformable import (
    Cameras,
    FeatureTable,
    MultiViewDeformableAttention,
    sampling_maps,
)
from sparsekit.model.proposals import FOCAL_PRIOR_LOGIT
from sparsekit.sparsity import AttentionTaps, SiteContext, SparsityState, Strategy, Stream


def sine_embedding_3d(points: Tensor, feats: int, temperature: float = 10000.0) -> Tensor:
    """Sinusoidal embedding `[..., 3 * feats]` of normalised points `[..., 3]` in [0, 1]."""
    dim_t = torch.arange(feats, dtype=torch.float32, device=points.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / feats)
    angles = points.unsqueeze(-1) * (2 * math.pi) / dim_t  # [..., 3, feats]
    emb = torch.stack([angles[..., 0::2].sin(), angles[..., 1::2].cos()], -1).flatten(-2)
    # PETR's order: y, x, z.
    return torch.cat([emb[..., 1, :], emb[..., 0, :], emb[..., 2, :]], -1)


class PointEmbedding(nn.Module):
    """`MLP(PE(p))`: a D-wide embedding of normalised 3D points."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.feats = dim // 2
        self.mlp = nn.Sequential(nn.Linear(3 * self.feats, dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(sine_embedding_3d(points, self.feats))


@dataclass
class MemoryKeys:
    """Temporal memory entries that queries attend to as extra keys and values.

    Attributes:
        x: `[B, M, D]` content (already motion-modulated).
        pos: `[B, M, D]` position embedding of their reference points.
        valid: `[B, M]` whether an entry holds a real query (empty slots are masked out).
    """

    x: Tensor
    pos: Tensor
    valid: Tensor


class DecoderLayer(nn.Module):
    """Self-attention (queries + memory), deformable cross-attention, FFN; post-norm."""

    def __init__(self, cfg: DecoderConfig, feature_dim: int, views: int, levels: int) -> None:
        super().__init__()
        d = cfg.dim
        self.self_attn = nn.MultiheadAttention(d, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.cross_attn = MultiViewDeformableAttention(
            d, feature_dim, cfg.heads, views, levels, cfg.points, cfg.offset_scale, cfg.view_slots
        )
        self.ffn = nn.Sequential(
            nn.Linear(d, cfg.ffn_dim),
            nn.ReLU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.ffn_dim, d),
        )
        self.norms = nn.ModuleList([nn.LayerNorm(d) for _ in range(3)])
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(
        self,
        x: Tensor,
        pos: Tensor,
        ref: Tensor,
        memory: MemoryKeys | None,
        maps: FeatureTable | list[Tensor],
        cams: Cameras,
        attn_mask: Tensor | None = None,
        record: list[AttentionTaps] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Updated queries `[B, Q, D]` and their cross-attention context `[B, Q, D]`.

        Args:
            maps: every level's feature maps, as the cross-attention samples them
                (`deformable.sampling_maps`).
            attn_mask: optional `[Q, Q + M]` boolean, True where attention is forbidden
                (denoising groups).
            record: if given, the cross-attention appends where it sampled.
        """
        q = x + pos
        k, v = q, x
        pad = None
        if memory is not None and memory.x.shape[1] > 0:
            k = torch.cat([q, memory.x + memory.pos], 1)
            v = torch.cat([x, memory.x], 1)
            if not bool(memory.valid.all()):  # a full memory needs no mask (1 ms a layer)
                own = torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)
                pad = torch.cat([own, ~memory.valid], 1)
        attn = self.self_attn(
            q, k, v, key_padding_mask=pad, attn_mask=attn_mask, need_weights=False
        )[0]
        x = self.norms[0](x + self.dropout(attn))
        context = self.cross_attn(x + pos, ref, maps, cams, record)
        x = self.norms[1](x + self.dropout(context))
        x = self.norms[2](x + self.dropout(self.ffn(x)))
        return x, context


def _head(dim: int, out: int, norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(dim, dim)]
    if norm:
        layers.append(nn.LayerNorm(dim))
    layers += [nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, out)]
    return nn.Sequential(*layers)


@dataclass
class LayerOutput:
    """Predictions of one decoder layer for the queries it processed.

    Attributes:
        logits: `[B, Qa, K]` class logits.
        boxes: `[B, Qa, 10]` encoded boxes (metric centre, ego frame).
        index: `[B, Qa]` the queries' positions in the dense query layout.
    """

    logits: Tensor
    boxes: Tensor
    index: Tensor


SiteFactory = Callable[[int, Stream], SiteContext]


class Decoder(nn.Module):
    """The stack of decoder layers with one classification and one regression head per layer.

    Args:
        cfg: decoder settings.
        feature_dim: channels of the feature maps.
        views: cameras per sample.
        levels: pyramid levels the cross-attention samples.
        num_classes: K.
        pc_range: detection range `(x0, y0, z0, x1, y1, z1)` that normalises reference points.
    """

    def __init__(
        self,
        cfg: DecoderConfig,
        feature_dim: int,
        views: int,
        levels: int,
        num_classes: int,
        pc_range: tuple[float, ...],
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.pc_range = tuple(pc_range)
        self.num_classes = num_classes
        self.layers = nn.ModuleList(
            [DecoderLayer(cfg, feature_dim, views, levels) for _ in range(cfg.layers)]
        )
        self.position = PointEmbedding(cfg.dim)
        self.cls_heads = nn.ModuleList(
            [_head(cfg.dim, num_classes, norm=True) for _ in range(cfg.layers)]
        )
        self.reg_heads = nn.ModuleList(
            [_head(cfg.dim, ENCODED_DIM, norm=False) for _ in range(cfg.layers)]
        )
        # Focal-loss prior: every query starts at 1% foreground probability.
        for head in self.cls_heads:
            last = head[-1]  # type: ignore[index]
            nn.init.constant_(last.bias, FOCAL_PRIOR_LOGIT)

    def position_of(self, ref: Tensor) -> Tensor:
        """Position embedding `[..., D]` of metric reference points `[..., 3]`."""
        return self.position(normalize_points(ref, self.pc_range).clamp(0.0, 1.0))

    def predict(self, layer: int, x: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
        """Logits `[B, Q, K]` and encoded boxes `[B, Q, 10]` of layer `layer`, refining `ref`."""
        delta = self.reg_heads[layer](x)
        centre = (
            delta[..., CENTER] + inverse_sigmoid(normalize_points(ref, self.pc_range))
        ).sigmoid()
        boxes = torch.cat([denormalize_points(centre, self.pc_range), delta[..., 3:]], -1)
        return self.cls_heads[layer](x), boxes

    def prepare(self, queries: Stream) -> Stream:
        """Queries with the prediction fields every layer updates, at their start values."""
        b, q, d = queries.x.shape
        boxes = queries.x.new_zeros(b, q, ENCODED_DIM)
        boxes[..., CENTER] = queries.fields["ref"]
        boxes[..., 7] = 1.0  # cos yaw
        logits = queries.x.new_full((b, q, self.num_classes), -20.0)
        fields = {
            **queries.fields,
            "logits": logits,
            "boxes": boxes,
            "context": torch.zeros_like(queries.x),
        }
        return replace(queries, fields=fields)

    def forward(
        self,
        queries: Stream,
        memory: MemoryKeys | None,
        features: list[Tensor],
        cams: Cameras,
        strategy: Strategy,
        state: SparsityState,
        site: SiteFactory,
        extra: Stream | None = None,
        extra_mask: Tensor | None = None,
    ) -> tuple[list[LayerOutput], Stream, list[LayerOutput]]:
        """Run every layer with the strategy's sites around it.

        Args:
            queries: the dense query stream `x` `[B, Q, D]` with field `"ref"`.
            memory: extra keys for self-attention (None: no memory).
            features: per level `[B*V, C, h, w]`.
            site: builds the `SiteContext` of `decoder.<layer>` for the current stream.
            extra: queries that every layer processes besides the active stream and that no
                strategy sees (denoising queries), placed after the active queries.
            extra_mask: `[E, E]` attention mask among the extra queries (True forbids, e.g.
                between denoising groups); active queries never attend to extra ones.

        Returns:
            per-layer outputs for the active queries, the complete query stream after
            `strategy.finish` (fields hold each query's latest prediction), and per-layer
            outputs of the extra queries.
        """
        stream = self.prepare(queries)
        maps = sampling_maps(features, cams.views, self.cfg.heads)
        outputs: list[LayerOutput] = []
        extra_out: list[LayerOutput] = []
        ex = extra
        record = strategy.wants_attention and self.training
        for i, layer in enumerate(self.layers):
            ctx = site(i, stream)
            stream = strategy.enter(stream, ctx, state)
            x, ref = stream.x, stream.fields["ref"]
            mask = None
            if ex is not None:
                mask = _joint_mask(x.shape[1], ex.x.shape[1], memory, extra_mask, x.device)
                x = torch.cat([x, ex.x], 1)
                ref = torch.cat([ref, ex.fields["ref"]], 1)
            taps: list[AttentionTaps] | None = [] if record else None
            out, context = layer(x, self.position_of(ref), ref, memory, maps, cams, mask, taps)
            logits, boxes = self.predict(i, out, ref)
            new_ref = boxes[..., CENTER].detach()
            n = stream.count
            prior = stream.fields.get("score_prior")
            if prior is not None:
                logits = torch.cat([logits[:, :n] + prior, logits[:, n:]], 1)
            if ex is not None:
                ex = replace(ex, x=out[:, n:], fields={**ex.fields, "ref": new_ref[:, n:]})
                extra_out.append(LayerOutput(logits[:, n:], boxes[:, n:], ex.index))
            fields = {
                **stream.fields,
                "ref": new_ref[:, :n],
                "logits": logits[:, :n],
                "boxes": boxes[:, :n],
                "context": context[:, :n],
            }
            stream = replace(stream, x=out[:, :n], fields=fields)
            outputs.append(LayerOutput(logits[:, :n], boxes[:, :n], stream.index))
            if taps:
                ctx = replace(ctx, attention=taps[0].rows(n))
            stream = strategy.exit(stream, ctx, state)
        stream = strategy.finish(stream, ctx, state)
        return outputs, stream, extra_out


def _joint_mask(
    active: int,
    extra: int,
    memory: MemoryKeys | None,
    extra_mask: Tensor | None,
    device: torch.device | None = None,
) -> Tensor:
    """Attention mask `[A + E, A + E + M]` for active queries followed by extra ones.

    Active queries must not see the extra ones (they would leak ground truth); extra ones see
    the active queries, the memory, and each other as `extra_mask` allows.
    """
    m = 0 if memory is None else memory.x.shape[1]
    mask = torch.zeros(active + extra, active + extra + m, dtype=torch.bool, device=device)
    mask[:active, active : active + extra] = True
    if extra_mask is not None:
        mask[active:, active : active + extra] = extra_mask
    return mask


__all__ = [
    "Decoder",
    "DecoderLayer",
    "LayerOutput",
    "MemoryKeys",
    "PointEmbedding",
    "sine_embedding_3d",
]
