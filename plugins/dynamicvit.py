"""DynamicViT (Rao et al. 2021): a learned local+global predictor drops image tokens for good.

What is reproduced (raoyongming/DynamicViT, `models/dyvit.py`, `losses.py`):

- `PredictorLG` (the core's `sparsekit.sparsity.scorers`) before blocks `L/4, L/2, 3L/4`
  (3, 6, 9 of 12), one predictor per site, scoring every token still active.
- Keep rates `rho, rho^2, rho^3` of the dense layout (`GeometricSchedule`). The recipe's `tkr`
  is the final keep, so `rho = tkr ** (1 / sites)` (`tkr ** (1/3)` for three sites) unless the
  recipe sets `rho` itself; explicit `tokens.ratios` replace the geometric schedule.
- Training, two variants (`train_mode`):
  - `mask`, DynamicViT's own: each token's keep decision is an independent hard Gumbel-softmax
    sample (straight-through) of the predictor's log-probabilities, multiplied by the previous
    site's decision; no token is removed, and every later block weights the tokens as attention
    keys by that policy (`sparsekit.model.attention.policy_attention`, DynamicViT's
    `softmax_with_policy`: dropped tokens are masked out as keys, a token always sees itself).
    The predictor's global half averages over the tokens the policy keeps. The dense layout
    for the pyramid is `policy * x + sum_i dropped_i * x_i` (each token's features from the
    site that dropped it, as the drop buffer gives at inference), so the policy's gradient
    also flows through what the pyramid sees.
    This is the default.
  - `remove`: the core's `GumbelTopKRouter`: top-k on Gumbel-perturbed keep
    log-probabilities, the exact scheduled count, a straight-through mask on the kept
    features (`m`) and on the removed ones' features in the pyramid's dense layout (`1 - m`);
    removed tokens leave the computation, which makes training cheaper (masking runs every
    block at full width, DynamicViT issue #38), and the predictor's only gradient through a
    removed token is what its early features do in the pyramid. With the mask on kept
    features only (the `remove` figures below marked "kept only") the predictor's only signal
    was whether scaling a kept token up helps, which taught it to drop exactly the cars.

  Measured on the tiny preset with the abl1 grid's protocol (300 fine-tune steps from the
  shipped dense checkpoint, 150 of them warming up, seeds 0-2, NDS mean +- std): from the
  current checkpoint `mask` 0.2486 +- 0.0212 at TKR 0.5 and 0.2217 +- 0.0239 at 0.3,
  `remove` 0.2131 +- 0.0151 and 0.1886 +- 0.0036 (kept only: 0.1970 +- 0.0148 and
  0.1832 +- 0.0095, and `sparsekit viz` showed its predictor keeping sky and road and
  dropping the cars); from the previous checkpoint (before the centre head's focal depth)
  `mask` 0.2408 +- 0.0096 and 0.2230 +- 0.0013, `remove` (kept only) 0.2441 +- 0.0134 and
  0.2312 +- 0.0126. A masked training step costs 290-356 ms against
  233-244 ms (two threads, 40 steps, alternating).
- The ratio loss `sum_i (mean(keep_i) - rho_i)^2`, each term averaged over images and the sum
  divided by the number of sites, times `ratio_weight = 2.0` (as `DiffPruningLoss`); `rho_i` is
  the scheduled ratio at that step of the warm-up. With `mask`, `keep_i` is the hard policy
  (straight-through), as in DynamicViT. With `remove` the exact count always meets its ratio,
  so the loss reads the soft keep probabilities: `mean(keep_i)` is the expected kept fraction
  of the dense layout at site i (removed tokens count 0).
- Learning rates: DynamicViT trains the pretrained backbone at `bone_lr_scale = 0.01` of the
  new predictors' rate (`optim_factory.py`). Recipes say it with `[train] init_lr_scale`
  (the tiny recipes: predictors at 1e-3, the detector at 0.02 of it).
- Inference: plain top-k, tokens really removed.
- Drop buffer: the dense layout for the feature pyramid takes each dropped token's features
  from the block before which it was dropped (`DropBuffer`).

Measured on the shipped checkpoint without distillation (README, "Measured accuracy"): after
the grid's 300 steps the keep probabilities are still soft, so training samples keep sets
almost at random while inference takes their top-k, which the detector never trained on;
that, not what the predictor keeps (90% of the object tokens), is what costs DynamicViT its
accuracy. The ratio loss at 2.0 also leaves training at about 0.80 of the tokens against the
scheduled 0.70 (`ratio_weight = 20` meets it, and helps a little).

- Distillation from the dense teacher (`DistillDiffPruningLoss_dynamic` with `mse_token`, as
  DynamicViT's training scripts set it), each term times `distill_weight = 0.5`: the teacher is
  the dense detector with the weights of `train.init`, frozen, run by the trainer on every
  training batch (`wants_teacher`). Token distillation: the mean squared difference between
  the student's and the teacher's backbone output (the dense layout the pyramid reads) over the
  tokens kept to the last site. Logit distillation: DynamicViT's KL between the classifier's
  class distributions becomes, for this detector, the KL between the teacher's and the
  student's per-token class heat maps (the centre head's sigmoid per class, summed over
  classes, averaged over tokens): the one prediction teacher and student make at the same
  places (their decoders' query sets differ, as their image-lifted queries follow their own
  heat-map peaks). A detector without the centre head distils the tokens only.
  With the abl1 grid's protocol (seeds 0-2) it lifts NDS from 0.2192 +- 0.0060 to
  0.2379 +- 0.0248 at TKR 0.5 and from 0.2058 +- 0.0029 to 0.2146 +- 0.0135 at 0.3 (mAP
  0.0857 to 0.1294, 0.0683 to 0.0858); a training step runs the teacher's backbone and centre
  head besides (2.3 steps/s on one thread beside a second such run, tiny preset).

Queries are never touched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.sparsity import (
    KEY_POLICY,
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
from sparsekit.sparsity.plan import SparseConfig, StreamPlan, check_ratio_count
from sparsekit.sparsity.routers import check_tau, gumbel_noise
from sparsekit.sparsity.scorers import KEEP, LocalGlobalScorer, predictor_sites


@dataclass
class DynamicViTConfig(SparseConfig):
    """DynamicViT keys.

    Attributes:
        rho: keep rate per site (site k keeps `rho ** k`); None derives it from `tkr`.
        tau: temperature of the Gumbel top-k relaxation in training.
        ratio_weight: weight of the ratio loss (DynamicViT: 2.0).
        distill_weight: weight of each distillation loss, token and heat map, against the
            dense teacher that `train.init` holds (DynamicViT: 0.5; 0 trains without one).
        train_mode: `mask` (DynamicViT's own: dropped tokens masked out as attention keys)
            or `remove` (top-k removal in training too); inference always removes.
        queries: DynamicViT thins image tokens only; must stay disabled.
    """

    name: str = "dynamicvit"
    rho: float | None = None
    tau: float = 1.0
    ratio_weight: float = 2.0
    distill_weight: float = 0.5
    train_mode: Literal["mask", "remove"] = "mask"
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
        check_tau(self.tau)
        if self.ratio_weight < 0:
            raise ValueError(f"ratio_weight: {self.ratio_weight!r} is negative; use e.g. 2.0")
        if not 0 <= self.distill_weight < math.inf:
            raise ValueError(
                f"distill_weight: {self.distill_weight!r} is not a finite weight >= 0; use e.g. "
                "0.5 (DynamicViT), or 0 to train without the dense teacher"
            )
        if self.train_mode not in ("mask", "remove"):
            raise ValueError(f"train_mode: {self.train_mode!r} is unknown; use 'mask' or 'remove'")

    def keep_schedule(self, spec: DetectorSpec) -> KeepSchedule:
        """Sites and keep ratios: `rho^k` at `L/4, L/2, 3L/4` unless the recipe says otherwise."""
        depth = spec.backbone_layers
        layers = self.tokens.layers or predictor_sites(depth)
        if max(layers) >= depth:
            raise ValueError(
                f"tokens.layers: {layers} has a layer beyond the backbone's {depth} blocks; "
                f"use 0 .. {depth - 1}"
            )
        check_ratio_count("tokens", self.tokens, layers, f"a {depth}-block backbone")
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
            scores.losses["ratio"] = self.loss(kept, target)
        return scores

    def loss(self, kept: Tensor, target: float) -> Tensor:
        """The weighted ratio loss of one site: kept fractions `[B]` against the target."""
        return self.weight * torch.mean((kept - target) ** 2)


# The features each token had when the mask-mode policy dropped it (`MaskedPolicy`).
FROZEN = "dynamicvit.frozen"
# `[B * V, N]` bool: the tokens kept to the backbone's last site, in training (distillation).
KEPT = "dynamicvit.kept"


class MaskedPolicy(StreamPolicy):
    """DynamicViT's training: hard Gumbel-softmax keep decisions, tokens masked out as keys.

    In training no token leaves the stream: the cumulative policy `[B, N]` travels as the
    stream's `KEY_POLICY` field (the backbone's attention weights keys by it), and `finish`
    builds the dense layout from each token's features at the site that dropped it. At
    inference it is the plain `StreamPolicy` (top-k, tokens removed, drop buffer).
    """

    def __init__(self, scorer: RatioLossScorer, schedule: KeepSchedule, tau: float) -> None:
        super().__init__(scorer, GumbelTopKRouter(tau), DropBuffer(), schedule)
        self.tau = tau

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if not ctx.training:
            return super().enter(stream, ctx, state)
        target = self.schedule.keep_ratio_at(ctx.layer, ctx.step)
        if target is None or target >= 1.0:
            return stream
        scorer = self.scorer
        assert isinstance(scorer, RatioLossScorer)
        predictors = scorer.scorer.predictors  # type: ignore[union-attr]
        prev = stream.fields.get(KEY_POLICY)
        if prev is None:
            prev = stream.x.new_ones(stream.x.shape[:2])
        log_probs = predictors[str(ctx.layer)](stream.x, active=prev)  # [B, N, 2]
        noisy = log_probs + gumbel_noise(log_probs, ctx.generator)
        soft = (noisy / self.tau).softmax(-1)[..., KEEP]
        hard = (soft > 0.5).to(soft.dtype)  # the argmax of two classes
        policy = prev * (hard + (soft - soft.detach()))  # straight-through
        dropped = (prev - policy).unsqueeze(-1)
        state.stash[FROZEN] = state.stash.get(FROZEN, 0.0) + dropped * stream.x
        if scorer.weight > 0:
            state.add_loss("ratio", scorer.loss(policy.mean(1), target))
        return replace(stream, fields={**stream.fields, KEY_POLICY: policy})

    def finish(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        policy = stream.fields.get(KEY_POLICY)
        if policy is None:
            return super().finish(stream, state, key)
        fields = {k: v for k, v in stream.fields.items() if k != KEY_POLICY}
        x = policy.unsqueeze(-1) * stream.x + state.stash.pop(FROZEN)
        return replace(stream, x=x, fields=fields)


class DynamicViTStrategy(ComposedStrategy):
    """DynamicViT: a local+global predictor drops image tokens at 1/4, 2/4, 3/4 of the depth."""

    config_class = DynamicViTConfig

    def __init__(self, config: DynamicViTConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        schedule = config.keep_schedule(spec)
        predictors = LocalGlobalScorer(spec.backbone_dim, schedule.schedule.ratios())
        scorer = RatioLossScorer(predictors, schedule, config.ratio_weight)
        if config.train_mode == "mask":
            self.policies["backbone"] = MaskedPolicy(scorer, schedule, config.tau)
        else:
            self.policies["backbone"] = StreamPolicy(
                scorer=scorer,
                router=GumbelTopKRouter(config.tau),
                buffer=DropBuffer(),
                schedule=schedule,
            )
        self.wants_teacher = config.distill_weight > 0
        self.distill_weight = config.distill_weight

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        stream = super().enter(stream, ctx, state)
        policy = stream.fields.get(KEY_POLICY)
        if policy is not None:  # masked training: the share of tokens still kept
            state.fractions[ctx.name] = float(policy.detach().mean())
        return stream

    def finish(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if ctx.training and ctx.kind == "backbone" and self.wants_teacher:
            policy = stream.fields.get(KEY_POLICY)
            if policy is not None:  # masked: the hard policy's forward values are 0 or 1
                kept = policy.detach() > 0.5
            else:  # removed: the tokens still in the stream
                kept = torch.zeros(stream.x.shape[0], stream.total, dtype=torch.bool)
                kept = kept.to(stream.x.device).scatter_(1, stream.index, True)
            state.stash[KEPT] = kept
        return super().finish(stream, ctx, state)

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        """The ratio loss, and with a teacher in `targets` the two distillation losses."""
        losses = super().losses(state, targets)
        teacher, out = targets.get("teacher"), targets.get("output")
        kept = state.stash.pop(KEPT, None)
        if teacher is None or out is None or kept is None:
            return losses
        losses.update(distillation(out, teacher, kept, self.distill_weight))
        return losses


def distillation(student: Any, teacher: Any, kept: Tensor, weight: float) -> dict[str, Tensor]:
    """DynamicViT's distillation terms, each times `weight`, between the student's
    `DetectorOutput` and the teacher's `ImageOutputs` (anything with `features` and
    `proposals`).

    `token_distill`: mean squared difference of the backbone outputs (`features`,
    `[B * V, C, h, w]`) over the tokens `kept` `[B * V, h * w]`, 0 where none is kept;
    `heat_distill`: `KL(teacher || student)` of the centre head's per-class sigmoid heat maps,
    summed over classes and averaged over tokens (only where both have the centre head).
    """
    s = student.features.flatten(2).transpose(1, 2)[kept]  # [kept tokens, C]
    t = teacher.features.flatten(2).transpose(1, 2)[kept]
    token = ((s - t) ** 2).mean() if len(s) else student.features.sum() * 0.0
    terms = {"token_distill": weight * token}
    if student.proposals is not None and teacher.proposals is not None:
        target = teacher.proposals.logits.sigmoid()
        cross = F.binary_cross_entropy_with_logits(
            student.proposals.logits, target, reduction="none"
        )
        entropy = F.binary_cross_entropy_with_logits(
            teacher.proposals.logits, target, reduction="none"
        )
        terms["heat_distill"] = weight * (cross - entropy).sum(-1).mean()
    return terms
