"""SToRe3D's recipe keys (`[strategy]` with `name = "store3d"`) and the supplement's schedules.

Defaults follow the paper: joint sparsity of tokens and queries (`prune = "both"`), store
buffers reactivated before the final backbone and decoder layer (`buffer = "store"`), the
quadratic layer keep ratio `LKR_l = TKR + (1 - TKR)(1 - l/L)^2` at the default sites, a
linear warm-up from dense to the targets, and the relevance loss on the top queries.

The supplement's Table "pruning" lists per-layer keep ratios that are *not* exactly the
quadratic formula (ViT-B at TKR 0.5: 0.63 / 0.53 / 0.50 where the formula gives 0.625 /
0.556 / 0.514). `lkr_table = "vit-b"` (or `"vit-l"`) reproduces them exactly; so does the
equivalent explicit TOML, e.g. SToRe3D-1/2 on the ViT-B preset::

    [strategy]
    name = "store3d"
    tkr = 0.5

    [strategy.tokens]           # 0-based blocks: before the 1-based global layers 6, 8, 10
    layers = [5, 7, 9]
    ratios = [0.63, 0.53, 0.50] # LKR_12 = 1.00: stored tokens return before the last block

The table's two halves carry each other's model labels: the half labelled ViT-L has columns
LKR_6, LKR_8, LKR_10, LKR_12, which only a 12-layer ViT-B has, and the half labelled ViT-B
has LKR_9 ... LKR_24. Each half's ratios also give the mean keep ratio (MKR) printed in that
half (within 0.025; the table's MKR is approximate) for the depth its own columns imply, and
not for the other. So `vit-b` takes the half with LKR_6 ... LKR_12 (it prunes before its
1-based global layers 6, 8, 10) and `vit-l` the half with LKR_9 ... LKR_24 (before 9, 15,
21); both reactivate at the last layer. The halves differ only at TKR 0.3 (0.32 vs 0.34).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

from sparsekit.data.config import MAX_METRES
from sparsekit.model.vit import SIZE_MAX, check_sizes
from sparsekit.sparsity.plan import SparseConfig, StreamPlan
from sparsekit.sparsity.routers import check_tau
from sparsekit.sparsity.site import SiteKind

# The attention prior's spread in tokens: its features carry 1 / sigma^2, which below this
# overflowed (or divided by zero) in the first step; above it, the prior is flat on any grid.
ATTN_SIGMA_RANGE = (0.01, 1e4)

# The supplement's Table "pruning": {backbone: (0-based site layers, {TKR: LKRs at those sites})}.
LKR_TABLES: dict[str, tuple[tuple[int, ...], dict[float, tuple[float, ...]]]] = {
    "vit-b": ((5, 7, 9), {0.5: (0.63, 0.53, 0.50),
                          0.3: (0.48, 0.32, 0.30),
                          0.1: (0.33, 0.16, 0.10)}),
    "vit-l": ((8, 14, 20), {0.5: (0.63, 0.53, 0.50),
                            0.3: (0.48, 0.34, 0.30),
                            0.1: (0.33, 0.16, 0.10)}),
}  # fmt: skip
# The table's MKR column, per backbone and TKR (for checking the reading above).
# The depth of the backbone each table is for: its sites and ratios are that ViT's.
TABLE_DEPTH = {"vit-b": 12, "vit-l": 24}
TABLE_MKR: dict[str, dict[float, float]] = {
    "vit-b": {0.5: 0.76, 0.3: 0.67, 0.1: 0.58},
    "vit-l": {0.5: 0.74, 0.3: 0.64, 0.1: 0.53},
}


def table_plan(table: str, tkr: float) -> StreamPlan:
    """The token sites and explicit ratios of the supplement's table for one backbone and TKR."""
    layers, by_tkr = LKR_TABLES[table]
    ratios = next((r for t, r in by_tkr.items() if abs(t - tkr) < 1e-9), None)
    if ratios is None:
        valid = ", ".join(str(t) for t in by_tkr)
        raise ValueError(f"tkr: {tkr} is not in the supplement's {table} table; use {valid}")
    return StreamPlan(enabled=True, layers=list(layers), ratios=list(ratios))


@dataclass
class SToRe3DConfig(SparseConfig):
    """SToRe3D's keys.

    Attributes:
        variant: what relevance means. `det`: a query matched to a ground-truth box by the
            detector's Hungarian matching. `plan`: matched to a ground-truth agent inside the
            ego's future interaction corridor (nuScenes-R labels); the query head then also
            sees an ego-motion embedding.
        buffer: `store` keeps unkept items aside and reactivates them before the final layer
            of each stream; `remove` drops them for good (hard pruning, `DropBuffer`).
        prune: which streams are thinned: `images` (backbone tokens), `objects` (decoder
            queries) or `both`.
        warmup: `linear` moves keep ratios from dense to the targets over `warmup_steps`;
            `flat` fine-tunes at the targets from the first step.
        warmup_steps: optimiser steps of the linear warm-up.
        rel_loss_on: `top` puts the relevance loss on the `top_queries` highest-relevance
            queries of each prediction and on every relevant query (`targets.relevance_loss`
            says why); `all` on every query.
        lambda_rel: weight of the query relevance loss (Gaussian focal).
        lambda_tok: weight of the token relevance loss: the KL divergence from the decoder's
            cross-attention of the top-K relevant queries (on the tokens their sampling points
            fall in) to the backbone sites' token relevance. 0, the default, trains the token
            scorers through routing alone, which scored better on the tiny preset (README,
            "Measured accuracy").
        top_queries: K, the relevant queries whose attention defines token relevance (and
            whose negatives `rel_loss_on = "top"` supervises); 0 takes the queries' target
            keep count `floor(tkr * Q)`.
        tau: temperature of the Gumbel top-k straight-through relaxation.
        head_hidden: hidden width of the query relevance MLP; 0 takes the query width D.
        attn_dim: width of the light query-token attention that scores tokens.
        attn_sigma: spread (in tokens) of the attention prior around each query's reference
            point projected into the cameras; 0 scores tokens by content alone.
        ego_dim: width of the ego-motion embedding (`plan` only).
        d_min: corridor margin in metres (`plan`): an agent is relevant when its swept
            corridor comes within `d_min` of the ego's.
        lkr_table: `vit-b` or `vit-l` takes the token sites and ratios of the supplement's
            table at `tkr` (0.5, 0.3 or 0.1) instead of the quadratic schedule.
        rank_tokens: `joint` (the default) ranks the tokens of all of a frame's camera images
            together, as the paper's `TopK(r_l, floor(rho_l N_l))` over the frame's tokens: a
            view full of relevant objects keeps more tokens than an empty one. `per_image`
            keeps the same count in every image (each image's tokens ranked alone), as
            sparsekit did before 2026-12-24 (README, "Measured accuracy", compares them).
    """

    name: str = "store3d"
    variant: Literal["det", "plan"] = "det"
    buffer: Literal["store", "remove"] = "store"
    prune: Literal["images", "objects", "both"] = "both"
    warmup: Literal["linear", "flat"] = "linear"
    warmup_steps: int = 1000
    rel_loss_on: Literal["top", "all"] = "top"
    lambda_rel: float = 1.0
    lambda_tok: float = 0.0
    top_queries: int = 0
    tau: float = 1.0
    head_hidden: int = 0
    attn_dim: int = 64
    attn_sigma: float = 2.0
    ego_dim: int = 32
    d_min: float = 1.2
    lkr_table: Literal["none", "vit-b", "vit-l"] = "none"
    rank_tokens: Literal["per_image", "joint"] = "joint"

    def validate(self) -> None:
        super().validate()
        choices = {
            "variant": ("det", "plan"),
            "buffer": ("store", "remove"),
            "prune": ("images", "objects", "both"),
            "warmup": ("linear", "flat"),
            "rel_loss_on": ("top", "all"),
            "lkr_table": ("none", *LKR_TABLES),
            "rank_tokens": ("per_image", "joint"),
        }
        for key, valid in choices.items():
            if getattr(self, key) not in valid:
                raise ValueError(
                    f"{key}: {getattr(self, key)!r} is unknown; use one of {', '.join(valid)}"
                )
        if self.warmup == "linear" and self.warmup_steps < 1:
            raise ValueError(
                f"warmup_steps: {self.warmup_steps} with warmup = 'linear' never warms up; use a "
                "positive number of steps, or warmup = 'flat'"
            )
        for key in ("lambda_rel", "lambda_tok", "d_min", "attn_sigma"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key}: {getattr(self, key)} is negative; use 0 or more")
        if self.lambda_tok > 0 and not (self.prune in ("images", "both") and self.tokens.enabled):
            # The loss trains the backbone sites' token scorers, which only thinned tokens have.
            why = f"prune = {self.prune!r}" if self.tokens.enabled else "tokens.enabled = false"
            raise ValueError(
                f"lambda_tok: {self.lambda_tok:g} weighs the token relevance loss, but {why} "
                "thins no tokens, so no token scorer learns from it; set lambda_tok = 0, or "
                "thin the tokens (prune = 'images' or 'both', tokens.enabled = true)"
            )
        check_tau(self.tau)
        for key in ("attn_dim", "ego_dim"):
            if getattr(self, key) <= 0:
                raise ValueError(f"{key}: {getattr(self, key)} is not positive; use e.g. 1")
        for key in ("top_queries", "head_hidden"):
            if getattr(self, key) < 0:
                raise ValueError(
                    f"{key}: {getattr(self, key)} is negative; use 0 (automatic) or a count"
                )
        check_sizes(self, ("attn_dim", "ego_dim", "head_hidden"), SIZE_MAX)
        lo, hi = ATTN_SIGMA_RANGE
        if self.attn_sigma and not lo <= self.attn_sigma <= hi:
            raise ValueError(
                f"attn_sigma: {self.attn_sigma} is outside [{lo}, {hi:g}] tokens; use e.g. 2, "
                "or 0 to score tokens by content alone"
            )
        if self.d_min > MAX_METRES:
            raise ValueError(
                f"d_min: {self.d_min} is beyond any map; give metres of at most {MAX_METRES:,.0f}, "
                "e.g. 1.2"
            )
        if self.lkr_table != "none":
            if self.tokens.layers or self.tokens.ratios:
                raise ValueError(
                    f"lkr_table: {self.lkr_table!r} sets the token sites and ratios; leave "
                    "tokens.layers and tokens.ratios empty, or set lkr_table = 'none'"
                )
            table_plan(self.lkr_table, self.tkr)

    def prunes(self, kind: SiteKind) -> bool:
        """Whether the stream of one kind is thinned (`prune` and its plan's `enabled`)."""
        wanted = "images" if kind == "backbone" else "objects"
        return self.prune in (wanted, "both") and self.plan(kind).enabled

    def plan(self, kind: SiteKind) -> StreamPlan:
        """The plan of one stream kind; the supplement's table for tokens if `lkr_table` is set."""
        if kind == "backbone" and self.lkr_table != "none":
            return replace(table_plan(self.lkr_table, self.tkr), enabled=self.tokens.enabled)
        return super().plan(kind)


__all__ = ["LKR_TABLES", "TABLE_DEPTH", "TABLE_MKR", "SToRe3DConfig", "table_plan"]
