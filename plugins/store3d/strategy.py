"""The SToRe3D strategy: joint token/query sparsity with store-reactivate buffers.

Tokens are thinned at backbone sites before a subset of the global-attention blocks, scored by
the attention of the top-K relevant queries; queries are thinned at decoder sites, scored by
their relevance head over `[q || c (|| e_t)]`. Gumbel top-k routes both in training (plain
top-k at inference); stored items return before the final layer of their stream. The query
heads are supervised by a Gaussian focal relevance loss; the token scores only through
routing, i.e. through the detection loss.

Where this differs from the paper, and why:
- Tokens are routed before the decoder runs, so the attention `A_{j->i}` that token
  relevance averages cannot be the decoder's own cross-attention: each backbone site has a
  light query-token attention of its own (`heads.TokenRelevance`), with a prior around each
  query's reference point projected into the cameras, trained only through routing.
- The backbone's query head scores the queries that exist before the backbone (anchors and
  propagated ones; image-lifted queries are made from its output), with a zero context `c`:
  the anchors' relevance is the same in every frame, so what adapts to the frame is the
  propagated queries and the tokens' content.
- Tokens are kept per camera image, the same count in each (the router ranks each image's
  row of the token stream, which is rectangular), where the paper's `TopK(r_l, floor(rho_l N_l))`
  ranks the tokens of all views together: a view full of relevant objects keeps no more
  tokens than an empty one.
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
    SparsityState,
    StoreBuffer,
    StreamPolicy,
)
from sparsekit.sparsity.plan import plan_schedule
from sparsekit.sparsity.schedules import keep_count

from .config import SToRe3DConfig
from .scorers import PREDICTIONS, EgoTerm, QueryScorer, TokenScorer
from .targets import matched_relevance, plan_gt_relevance, relevance_loss


class SToRe3DStrategy(ComposedStrategy):
    """SToRe3D: relevance-guided joint token/query sparsity with store-reactivate buffers."""

    config_class = SToRe3DConfig

    def __init__(self, config: SToRe3DConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        self.config: SToRe3DConfig = config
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
            )

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        """The relevance loss `lambda_rel * L_rel` over every query relevance prediction.

        Needs the detector's final matching (`targets["matches"]`); without it (e.g. the
        conformance kit's synthetic passes) there is no relevance loss to compute.
        """
        losses = dict(state.losses)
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


__all__ = ["SToRe3DStrategy"]
