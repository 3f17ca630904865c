"""DynamicViT (Rao et al. 2021): a learned local+global predictor drops image tokens for good.

What is reproduced (raoyongming/DynamicViT, `models/dyvit.py`, `losses.py`):

- `PredictorLG` (the core's `sparsekit.sparsity.scorers`) before blocks `L/4, L/2, 3L/4`
  (3, 6, 9 of 12), one predictor per site, scoring every token still active.
- Keep rates `rho, rho^2, rho^3` of the dense layout (`GeometricSchedule`). The recipe's `tkr`
  is the final keep, so `rho = tkr ** (1 / sites)` (`tkr ** (1/3)` for three sites) unless the
  recipe sets `rho` itself; explicit `tokens.ratios` replace the geometric schedule.
- Training: Gumbel hard selection with straight-through gradients. DynamicViT samples each
  token's decision independently and masks dropped tokens out as attention keys; our backbone's
  attention (`sparsekit/model/attention.py`) takes no external key mask, so that variant cannot
  run without changing the backbone. We remove the tokens with the core's `GumbelTopKRouter`
  instead: top-k on Gumbel-perturbed keep log-probabilities, the exact scheduled count, a
  straight-through mask on the kept features. Removal is also the variant that makes training
  cheaper (masking runs every block at full width, DynamicViT issue #38).
- The ratio loss `sum_i (mean(p_keep_i) - rho_i)^2`, each term averaged over images and the
  sum divided by the number of sites, times `ratio_weight = 2.0` (as `DiffPruningLoss`). With an
  exact count the hard mask always meets its ratio, so the loss reads the soft keep
  probabilities: `mean(p_keep_i)` is the expected kept fraction of the dense layout at site i
  (removed tokens count 0), and `rho_i` is the scheduled ratio at that step of the warm-up.
- Learning rates: DynamicViT trains the pretrained backbone at `bone_lr_scale = 0.01` of the
  new predictors' rate (`optim_factory.py`). Recipes say it with `[train] init_lr_scale`
  (the tiny recipes: predictors at 1e-3, the detector at 0.02 of it).
- Inference: plain top-k, tokens really removed.
- Drop buffer: the dense layout for the feature pyramid takes each dropped token's features
  from the block before which it was dropped (`DropBuffer`).

Left out: DynamicViT's distillation losses (token and logit KL to a dense teacher), which
need a teacher model the detector does not have. Queries are never touched.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    DropBuffer,
    ExplicitSchedule,
    GeometricSchedule,
    GumbelTopKRouter,
    KeepSchedule,
    Scores,
    SiteContext,
    SparsityState,
    Stream,
    StreamPolicy,
    Warmup,
)
from sparsekit.sparsity.plan import SparseConfig, StreamPlan
from sparsekit.sparsity.scorers import LocalGlobalScorer, predictor_sites


@dataclass
class DynamicViTConfig(SparseConfig):
    """DynamicViT keys.

    Attributes:
        rho: keep rate per site (site k keeps `rho ** k`); None derives it from `tkr`.
        tau: temperature of the Gumbel top-k relaxation in training.
        ratio_weight: weight of the ratio loss (DynamicViT: 2.0).
        queries: DynamicViT thins image tokens only; must stay disabled.
    """

    name: str = "dynamicvit"
    rho: float | None = None
    tau: float = 1.0
    ratio_weight: float = 2.0
    queries: StreamPlan = field(default_factory=lambda: StreamPlan(enabled=False))

    def validate(self) -> None:
        super().validate()
        if self.queries.enabled:
            raise ValueError(
                "queries.enabled: DynamicViT thins image tokens only; set queries.enabled = "
                "false (store3d and random thin queries)"
            )
        if self.rho is not None and not 0.0 < self.rho <= 1.0:
            raise ValueError(f"rho: {self.rho!r} is outside (0, 1]; use e.g. 0.7")
        if self.rho is not None and self.tokens.ratios:
            raise ValueError(
                "rho: given together with tokens.ratios; set one of them (rho makes rho^k)"
            )
        if self.tau <= 0:
            raise ValueError(f"tau: {self.tau!r} is not positive; use e.g. 1.0")
        if self.ratio_weight < 0:
            raise ValueError(f"ratio_weight: {self.ratio_weight!r} is negative; use e.g. 2.0")

    def keep_schedule(self, spec: DetectorSpec) -> KeepSchedule:
        """Sites and keep ratios: `rho^k` at `L/4, L/2, 3L/4` unless the recipe says otherwise."""
        depth = spec.backbone_layers
        layers = self.tokens.layers or predictor_sites(depth)
        if max(layers) >= depth:
            raise ValueError(
                f"tokens.layers: {layers} has a layer beyond the backbone's {depth} blocks; "
                f"use 0 .. {depth - 1}"
            )
        if self.tokens.ratios:
            schedule: ExplicitSchedule | GeometricSchedule = ExplicitSchedule(
                dict(zip(layers, self.tokens.ratios, strict=True))
            )
        else:
            rho = self.rho if self.rho is not None else self.tkr ** (1.0 / len(layers))
            schedule = GeometricSchedule(rho, tuple(layers))
        return KeepSchedule(schedule, Warmup(self.warmup, self.warmup_steps))


class RatioLossScorer(nn.Module):
    """A scorer whose keep log-probabilities also pay DynamicViT's ratio loss in training.

    Args:
        scorer: gives keep log-probabilities (e.g. `LocalGlobalScorer`).
        schedule: the keep schedule; its ratio at the current step is the loss's target.
        weight: the loss weight; the loss is divided by the number of sites.
    """

    def __init__(self, scorer: nn.Module, schedule: KeepSchedule, weight: float) -> None:
        super().__init__()
        self.scorer = scorer
        self.schedule = schedule
        self.weight = weight / len(schedule.schedule.ratios())

    def forward(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        scores = self.scorer(stream, ctx, state)
        target = self.schedule.keep_ratio_at(ctx.layer, ctx.step)
        if ctx.training and self.weight > 0 and target is not None:
            kept = scores.score.exp().sum(1) / stream.total  # [B] expected kept fraction
            scores.losses["ratio"] = self.weight * torch.mean((kept - target) ** 2)
        return scores


class DynamicViTStrategy(ComposedStrategy):
    """DynamicViT: a local+global predictor drops image tokens at 1/4, 2/4, 3/4 of the depth."""

    config_class = DynamicViTConfig

    def __init__(self, config: DynamicViTConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        schedule = config.keep_schedule(spec)
        scorer = LocalGlobalScorer(spec.backbone_dim, schedule.schedule.ratios())
        self.policies["backbone"] = StreamPolicy(
            scorer=RatioLossScorer(scorer, schedule, config.ratio_weight),
            router=GumbelTopKRouter(config.tau),
            buffer=DropBuffer(),
            schedule=schedule,
        )
