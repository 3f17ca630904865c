"""The SToRe3D strategy: joint token/query sparsity with store-reactivate buffers.

Tokens are thinned at backbone sites before a subset of the global-attention blocks, scored by
the attention of the top-K relevant queries and ranked over all of a frame's camera images
together, as the paper's `TopK(r_l, floor(rho_l N_l))` (`rank_tokens = "joint"`: from the
first site on a frame's views are one row of the token stream, `join_views`, so a view full of
relevant objects keeps more tokens than an empty one, while attention still runs within each
image; `"per_image"` keeps the same count in every image); queries are thinned at decoder
sites, scored by their relevance head over `[q || c (|| e_t)]`. Gumbel top-k routes both in
training (plain top-k at inference); stored items return before the final layer of their
stream. The query heads are supervised by a Gaussian focal relevance loss; the token scores
only through routing, i.e. through the detection loss (with `lambda_tok > 0` also towards what
the paper's token relevance is, the decoder's cross-attention of the top-K relevant queries).

Where this differs from the paper, and why:
- Tokens are routed before the decoder runs, so the attention `A_{j->i}` that token
  relevance averages cannot be the decoder's own cross-attention: each backbone site has a
  light query-token attention of its own (`heads.TokenRelevance`), with a prior around each
  query's reference point projected into the cameras, trained through routing. With
  `lambda_tok > 0` it also learns to predict the decoder's own attention: the same K queries'
  deformable cross-attention weights, put on the tokens their sampling points fall in
  (`targets.decoder_token_attention`), are its target (a KL divergence). That is the paper's
  `A_{j->i}` more literally, but on the tiny preset it cost NDS (barriers and traffic cones
  most) where routing alone keeps what the detector needs: README, "Measured accuracy"; so
  the default is 0.
- The backbone's query head scores the queries that exist before the backbone (anchors and
  propagated ones; image-lifted queries are made from its output), with a zero context `c`:
  the anchors' relevance is the same in every frame, so what adapts to the frame is the
  propagated queries and the tokens' content.
- "Gumbel-softmax" top-k: the hard forward is the paper's (the top k of Gumbel-perturbed
  scores, plain top-k at inference); the straight-through gradient is that of a sigmoid
  around the midpoint of the k-th and (k+1)-th perturbed scores (`GumbelTopKRouter`), a
  per-item relaxation of "kept among the k", where a softmax would relax "the one kept".
- `buffer = "remove"` on queries is an early exit: a dropped query is processed no further
  and its last prediction stays in the output, as a dropped token's last features stay in
  the pyramid's dense layout (`DropBuffer`).

Where the paper leaves a gap, and what fills it:
- Its Section 3.4 says the keep fractions are "regularized toward targets in Section 3.5",
  but the joint loss of Section 3.5 has no ratio term; the counts here are exact, as in its
  `TopK(r_l, floor(rho_l N_l))`, so no ratio loss is needed.
- The supplement gives the quadratic LKR schedule for the backbone's tokens only; queries
  follow the same formula over the decoder's layers, at its sites (every decoder layer but
  the first and the last by default), and return before the last layer.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor

from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    DropBuffer,
    GumbelTopKRouter,
    SiteContext,
    SparsityState,
    StoreBuffer,
    Stream,
    StreamPolicy,
)
from sparsekit.sparsity.plan import plan_schedule
from sparsekit.sparsity.schedules import keep_count

from .config import LKR_TABLES, TABLE_DEPTH, SToRe3DConfig
from .scorers import (
    PREDICTIONS,
    TOKEN_PREDICTIONS,
    TOP_QUERIES,
    EgoTerm,
    QueryScorer,
    TokenScorer,
    TopQueries,
)
from .targets import (
    decoder_token_attention,
    matched_relevance,
    plan_gt_relevance,
    relevance_loss,
    token_relevance_loss,
)

TAPS = "store3d.taps"  # per decoder layer: (dense query positions, AttentionTaps)


class SToRe3DStrategy(ComposedStrategy):
    """SToRe3D: relevance-guided joint token/query sparsity with store-reactivate buffers."""

    config_class = SToRe3DConfig

    def __init__(self, config: SToRe3DConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        self.config: SToRe3DConfig = config
        check_table_depth(config, spec)
        q = spec.num_queries
        # K: by default as many queries as the decoder keeps at the target ratio.
        self.top = min(q, config.top_queries or keep_count(config.tkr, q))
        hidden = config.head_hidden or spec.decoder_dim
        self.ego = EgoTerm(config.ego_dim if config.variant == "plan" else 0)
        store = config.buffer == "store"
        for kind in ("backbone", "decoder"):
            if not config.prunes(kind):
                continue
            schedule = plan_schedule(config, spec, kind, reactivate=store)
            layers = sorted(schedule.schedule.ratios())
            if kind == "backbone":
                scorer: TokenScorer | QueryScorer = TokenScorer(
                    layers,
                    spec.backbone_dim,
                    spec.decoder_dim,
                    hidden,
                    config.attn_dim,
                    config.attn_sigma,
                    self.top,
                    self.ego,
                )
            else:
                scorer = QueryScorer(layers, spec.decoder_dim, hidden, self.ego)
            self.policies[kind] = StreamPolicy(
                scorer=scorer,
                router=GumbelTopKRouter(config.tau),
                buffer=StoreBuffer() if store else DropBuffer(),
                schedule=schedule,
                joint_views=kind == "backbone" and config.rank_tokens == "joint",
            )
        # The token scorers learn the decoder's attention: it hands it over in training.
        self.wants_attention = "backbone" in self.policies and config.lambda_tok > 0

    def exit(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if ctx.attention is not None:
            state.stash.setdefault(TAPS, []).append((stream.index, ctx.attention))
        return super().exit(stream, ctx, state)

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        """The relevance loss `lambda_rel * L_rel` over every query relevance prediction, and
        the token relevance loss `lambda_tok * KL` over every token relevance prediction.

        The query loss needs the detector's final matching (`targets["matches"]`); without it
        (e.g. the conformance kit's synthetic passes) there is no relevance loss to compute.
        The token loss needs the decoder's attention (`wants_attention`, training passes).
        """
        losses = dict(state.losses)
        token = self.token_loss(state)
        if token is not None:
            losses["token_relevance"] = self.config.lambda_tok * token
        predictions = state.stash.get(PREDICTIONS, [])
        if not predictions or "matches" not in targets:
            return losses
        gt_relevant = (
            plan_gt_relevance(targets, self.config.d_min) if self.config.variant == "plan" else None
        )
        target = matched_relevance(targets["matches"], self.spec.num_queries, gt_relevant)
        top = self.top if self.config.rel_loss_on == "top" else None
        losses["relevance"] = self.config.lambda_rel * relevance_loss(predictions, target, top)
        return losses

    def token_loss(self, state: SparsityState) -> Tensor | None:
        """KL from the top-K queries' decoder attention to the token scorers' (None: no data)."""
        taps, predictions = state.stash.get(TAPS), state.stash.get(TOKEN_PREDICTIONS)
        top: TopQueries | None = state.stash.get(TOP_QUERIES)
        if not taps or not predictions or top is None:
            return None
        rows, cols = self.spec.grid
        target = decoder_token_attention(
            taps, top.index, self.spec.num_queries, self.spec.views, self.spec.grid
        )
        return token_relevance_loss(predictions, target, self.spec.views, rows * cols)


def check_table_depth(config: SToRe3DConfig, spec: DetectorSpec) -> None:
    """Refuse the supplement's schedule of one ViT (`lkr_table`) on a backbone of another
    depth: its sites and ratios are that ViT's, and elsewhere they are neither the table's
    schedule nor the backbone's own (a ValueError naming `lkr_table`)."""
    table = config.lkr_table
    if table == "none" or spec.backbone_layers == TABLE_DEPTH[table]:
        return
    depth, sites = TABLE_DEPTH[table], list(LKR_TABLES[table][0])
    raise ValueError(
        f"lkr_table: {table!r} is the supplement's schedule of the {depth}-block {table} "
        f"(token sites {sites}, 0-based), and this detector's backbone has "
        f"{spec.backbone_layers} blocks; use lkr_table = 'none' (the quadratic schedule at "
        f"tkr), or a {depth}-block backbone"
    )


__all__ = ["SToRe3DStrategy", "check_table_depth"]
