"""SToRe3D's scorers: how the relevance heads score a site's stream (mutual gating).

Queries are scored from themselves and their deformable cross-attention context (and the ego
embedding for `plan`); tokens from the attention that the top-K relevant queries give them.
Both remember their query relevance logits in the pass's `SparsityState`, where
`Strategy.losses` finds them for the relevance loss; the token scorer also remembers its log
token relevance, for the loss that teaches it the decoder's attention.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sparsekit.sparsity import Scores, SiteContext, SparsityState, Stream
from sparsekit.sparsity.stream import VIEW, gather_rows

from .heads import (
    EgoEmbedding,
    QueryRelevanceHead,
    TokenRelevance,
    batch_cameras,
    ego_motion,
)
from .targets import RelevancePrediction, TokenPrediction

PREDICTIONS = "store3d.relevance"  # list[RelevancePrediction] of this pass
TOKEN_PREDICTIONS = "store3d.tokens"  # list[TokenPrediction] of this pass
TOP_QUERIES = "store3d.top"  # the pass's top-K relevant queries for token relevance
EGO = "store3d.ego"  # the pass's ego embedding e_t


@dataclass
class TopQueries:
    """The K most relevant queries entering the decoder: content `[B, K, D]`, refs `[B, K, 3]`,
    and their positions `[B, K]` in the decoder's dense query layout."""

    x: Tensor
    ref: Tensor
    index: Tensor


def remember(state: SparsityState, logits: Tensor, index: Tensor) -> None:
    """Keep a head's logits `[B, N]` with the queries' dense positions for the relevance loss."""
    state.stash.setdefault(PREDICTIONS, []).append(RelevancePrediction(logits, index))


def query_context(stream: Stream) -> Tensor:
    """The queries' deformable cross-attention context `[B, N, D]` (the decoder's `"context"`).

    Before the first decoder layer there is none yet; the decoder then holds zeros, and so do
    we for a query stream that carries no context field.
    """
    context = stream.fields.get("context")
    return context if context is not None else torch.zeros_like(stream.x)


class EgoTerm(nn.Module):
    """`e_t` for the plan variant, computed once per pass; None for the detection variant.

    Args:
        dim: width of the embedding, 0 for no ego term.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.embedding = EgoEmbedding(dim) if dim else None

    def forward(
        self, ctx: SiteContext, state: SparsityState, size: int, device: torch.device
    ) -> Tensor | None:
        if self.embedding is None:
            return None
        if EGO not in state.stash:
            state.stash[EGO] = self.embedding(ego_motion(ctx.batch, size, device))
        return state.stash[EGO]


class QueryScorer(nn.Module):
    """Relevance logits of the active queries at decoder sites: one head per site.

    Args:
        layers: the decoder sites.
        dim: query width D.
        hidden: hidden width of each head.
        ego: the shared ego term.
    """

    def __init__(self, layers: list[int], dim: int, hidden: int, ego: EgoTerm) -> None:
        super().__init__()
        self.heads = nn.ModuleDict(
            {str(i): QueryRelevanceHead(dim, hidden, ego.dim) for i in layers}
        )
        self.ego = ego

    def forward(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        e_t = self.ego(ctx, state, stream.x.shape[0], stream.x.device)
        logits = self.heads[str(ctx.layer)](stream.x, query_context(stream), e_t)  # [B, N]
        remember(state, logits, stream.index)
        return Scores(score=logits)


class TokenScorer(nn.Module):
    """Log token relevance at backbone sites from the top-K relevant queries' attention.

    The queries are those that will enter the decoder (`ctx.queries`); a query head of its own
    picks the K most relevant once per pass (their context is the decoder's start value,
    zeros), and each site's light attention turns them into token scores. Scores are
    `log r_img`, log-probabilities, as Gumbel routing expects.

    Args:
        layers: the backbone sites.
        token_dim: token width C.
        query_dim: query width D.
        hidden: hidden width of the query head.
        attn_dim: width of the light attention.
        sigma: spread (tokens) of the projection prior.
        top: K.
        ego: the shared ego term.
    """

    def __init__(
        self,
        layers: list[int],
        token_dim: int,
        query_dim: int,
        hidden: int,
        attn_dim: int,
        sigma: float,
        top: int,
        ego: EgoTerm,
    ) -> None:
        super().__init__()
        self.query_head = QueryRelevanceHead(query_dim, hidden, ego.dim)
        self.relevance = nn.ModuleDict(
            {str(i): TokenRelevance(token_dim, query_dim, attn_dim, sigma) for i in layers}
        )
        self.top = top
        self.ego = ego

    def top_queries(self, ctx: SiteContext, state: SparsityState) -> TopQueries:
        """The pass's K most relevant queries, scored once and kept in `state`."""
        if TOP_QUERIES not in state.stash:
            if ctx.queries is None:
                raise ValueError(
                    f"store3d scores tokens from the decoder's queries, but site {ctx.name} "
                    "hands none (SiteContext.queries)"
                )
            q = ctx.queries
            e_t = self.ego(ctx, state, q.x.shape[0], q.x.device)
            logits = self.query_head(q.x, query_context(q), e_t)  # [B, Q]
            remember(state, logits, q.index)
            top = torch.topk(logits.detach(), min(self.top, q.count), dim=1).indices  # [B, K]
            state.stash[TOP_QUERIES] = TopQueries(
                x=gather_rows(q.x, top),
                ref=gather_rows(q.fields["ref"], top),
                index=torch.gather(q.index, 1, top),
            )
        return state.stash[TOP_QUERIES]

    def forward(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        top = self.top_queries(ctx, state)
        cams = batch_cameras(ctx.batch, ctx.spec.views)
        log_r = self.relevance[str(ctx.layer)](
            stream.x,
            stream.fields["pos"],
            top.x,
            top.ref,
            cams,
            ctx.spec.grid,
            stream.fields.get(VIEW),
        )  # [B * V, N], or [B, N] for a joint stream (`rank_tokens = "joint"`)
        state.stash.setdefault(TOKEN_PREDICTIONS, []).append(TokenPrediction(log_r, stream.index))
        return Scores(score=log_r)


__all__ = [
    "PREDICTIONS",
    "TOKEN_PREDICTIONS",
    "TOP_QUERIES",
    "EgoTerm",
    "QueryScorer",
    "TokenScorer",
    "TopQueries",
    "query_context",
    "remember",
]
