"""Reusable scorers: DynamicViT's local+global keep predictor, and where such predictors sit.

DynamicViT (Rao et al. 2021, `models/dyvit.py`) scores each token with a small MLP that sees
the token itself (half the channels) and the mean of the image's active tokens (the other
half), so a token is judged in the context of its image. DynamicViT thins tokens with it;
ToC3D uses it on the first frame of a sequence, where no history queries exist yet.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.sparsity.site import SiteContext, SparsityState
from sparsekit.sparsity.stream import Scores, Stream

# Channel of the predictor's log-softmax that means "keep" (DynamicViT's convention).
KEEP = 0


class PredictorLG(nn.Module):
    """DynamicViT's local+global predictor: log-probabilities of keep and drop per token.

    `LN -> Linear(C, C) -> GELU`; the first `C // 2` channels stay per token (local), the
    rest are averaged over the image's active tokens (global, weighted by `active`); then
    `Linear(C, C/2) -> GELU -> Linear(C/2, C/4) -> GELU -> Linear(C/4, 2) -> log-softmax`.

    Args:
        dim: token width C.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.local = dim // 2
        self.embed = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU())
        self.head = nn.Sequential(
            nn.Linear(dim, dim // 2),
            nn.GELU(),
            nn.Linear(dim // 2, dim // 4),
            nn.GELU(),
            nn.Linear(dim // 4, 2),
            nn.LogSoftmax(dim=-1),
        )

    def forward(self, x: Tensor, active: Tensor | None = None) -> Tensor:
        """Log-probabilities `[B, N, 2]` (channel `KEEP` keeps) of tokens `x` `[B, N, C]`.

        Args:
            x: one row per image.
            active: `[B, N]` weights of the tokens in the global mean (1 active, 0 masked
                out, soft values in between); None: every token is active.
        """
        h = self.embed(x)  # [B, N, C]
        local, rest = h[..., : self.local], h[..., self.local :]
        if active is None:
            context = rest.mean(1, keepdim=True)  # [B, 1, C - C // 2]
        else:
            w = active.to(rest.dtype).unsqueeze(-1)
            context = (rest * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp(min=1e-6)
        # The head's first layer on `[local || context]`, without concatenating: the context's
        # half of the product is one row per image, broadcast over its tokens.
        first = self.head[0]
        assert isinstance(first, nn.Linear)
        weight = first.weight
        out = F.linear(local, weight[:, : self.local]) + F.linear(
            context, weight[:, self.local :], first.bias
        )
        return self.head[1:](out)

    def keep_log_prob(self, x: Tensor, active: Tensor | None = None) -> Tensor:
        """The keep log-probability `[B, N]` of each token (a score: higher keeps)."""
        return self(x, active)[..., KEEP]


class LocalGlobalScorer(nn.Module):
    """A `Scorer` with one `PredictorLG` per site layer; the score is the keep log-probability.

    Every active token of a stream counts in the global mean: a strategy that removes tokens
    has removed them from the stream already.

    Args:
        dim: token width C.
        layers: the site layers that get a predictor.
    """

    def __init__(self, dim: int, layers: Iterable[int]) -> None:
        super().__init__()
        self.predictors = nn.ModuleDict({str(layer): PredictorLG(dim) for layer in layers})

    def forward(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        log_probs = self.predictors[str(ctx.layer)](stream.x)  # [B, N, 2]
        return Scores(score=log_probs[..., KEEP])


def predictor_sites(depth: int, count: int = 3) -> list[int]:
    """0-based blocks before which DynamicViT-style predictors sit: `k * depth // (count + 1)`.

    For 12 blocks and 3 predictors that is blocks 3, 6, 9 (DynamicViT's DeiT-S); for 24 it is
    6, 12, 18 (ToC3D's ViT-L). Shallow backbones may merge sites; duplicates are dropped.
    """
    return sorted({k * depth // (count + 1) for k in range(1, count + 1)})


__all__ = ["KEEP", "LocalGlobalScorer", "PredictorLG", "predictor_sites"]
