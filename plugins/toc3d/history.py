"""ToC3D's history-query guidance: token scores from their affinity to motion-aware queries."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.model.boxes import normalize_points
from sparsekit.model.decoder import PointEmbedding
from sparsekit.model.memory import MemoryState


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

    ToC3D's scores are `log_softmax(A (s Q P(x)) + a)`: the tokens projected to the query
    width (`P`, a linear layer), their scaled dot products with the Q history queries, and a
    linear aggregation `A` of those Q affinities into two logits. Every step is linear in the
    token, so the three maps fold into one `[C, 2]` map per sample, computed from the queries
    before the tokens are touched: `A s Q W_P` (and the bias `A s Q b_P + a`). Each token then
    costs `2C` multiply-adds instead of `C D + D Q + 2Q` (about 100x fewer at ViT-B widths),
    with the same function and the same gradients, up to float rounding.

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
        # Per sample: the aggregation of the scaled affinities, as a map of projected tokens.
        per_query = self.scale * torch.einsum("bqd,kq->bdk", queries, self.aggregate.weight)
        weight = torch.einsum("dc,bdk->bck", self.proj.weight, per_query)  # [B, C, 2]
        bias = self.proj.bias @ per_query + self.aggregate.bias  # [B, 2]
        # Rows are sample-major (B x V images); one product per sample covers all its views.
        tokens = x.reshape(b, rows // b * n, -1)  # [B, V * N, C]
        logits = torch.baddbmm(bias.unsqueeze(1).to(x.dtype), tokens, weight.to(x.dtype))
        return F.log_softmax(logits, -1).view(rows, n, 2)


__all__ = [
    "HistoryQueries",
    "HistoryTokenScorer",
    "MotionLayerNorm",
    "fourier_features",
    "sine_embedding_1d",
]
