"""ToC3D (Zhang et al. 2024): history-query-guided token compression for streaming 3D detectors.

What is reproduced (DYZhang09/ToC3D, `backbones/toc3d_eva_vit.py`, `backbones/toc3d_utils.py`,
`losses/token_selection_loss.py`):

- Scoring at 1/4, 2/4, 3/4 of the depth (one scorer per stage), each at the next windowed
  block where that one is global (`windowed_sites`: ToC3D asserts that no scoring layer is a
  global one; explicit `tokens.layers` are taken as they are). With a valid temporal memory
  the scorer reads the newest `history` (64) memory queries, which the memory already moved
  into the current ego frame; their reference points are position-encoded, and queries and
  positions are modulated by StreamPETR's motion-aware layer norm; scores are the scaled dot
  products of the projected tokens with these queries, then `Linear(64 -> 2)` and a
  log-softmax. On the first frame of a sequence (no valid memory slot for a sample) that
  sample's tokens are scored by DynamicViT's `PredictorLG` instead. In training both branches
  run and each sample takes its own, as ToC3D does, so every parameter is in the graph.
- Every block from the first stage on is accelerated with the ratio of its stage: inside each
  window the top `floor(size * k / N)` tokens stay, at least one (`WindowTopKRouter`: k the
  stage's keep count of the N tokens, so `floor(size * ratio)` but for k's own rounding; the
  same count in every full window), the rest of the window is merged into one
  score-weighted representative that goes through the block with them, the merged tokens
  receive the representative's attention and MLP residuals, and the full grid is restored
  after the block (`MergeBuffer`).
  A stage is scored once, at its first block, as in ToC3D; since the grid comes back complete
  after every block, every block of the stage keeps the same tokens, so the split is made once
  and reused (`StagePolicy`). Global blocks are routed within the windows of windowed ones
  (ToC3D accelerates them within windows of their own, `global_window_size = 20`).
  Within a stage the unmerge is carried instead of repeated: a representative is the
  weighted mean of its merged tokens (weights summing to 1), and each block adds the same
  residual to all of them, so re-merging after an unmerge gives back exactly the
  representative's output. The stream therefore stays thinned from a stage's first block to
  its last, and the merged tokens receive the sum of the stage's residuals once, at its end:
  the same result as restoring the grid after every block, at a third of the copies.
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
  representative, and keeps `int(ws^2 * ratio)` slots of every padded window, so that a
  partial window keeps more of its real tokens and its stage more than its ratio says (on
  ViT-L's 20 x 50 grid with window 16, 0.769 / 0.616 / 0.460 of the real tokens at the nominal
  0.7 / 0.5 / 0.3; on the tiny preset's 8 x 22, 0.955 / 0.682 / 0.409); here a partial window is a
  smaller window without padding and keeps `floor(size * k / N)` of its real tokens, so the
  keep ratios are the schedule's and the comparison with other strategies is at the TKR
  stated;
- it supervises a Gumbel-noised soft mask; we supervise the predicted keep probability; and
  on a first frame its mask is the Gumbel softmax of two equal logits (the `PredictorLG`
  score broadcast into both), noise without a gradient, so its first-frame predictor is never
  trained by the focal loss; ours is;
- its 2D target box leaves out the last patch row and column when a box touches the image's
  right or bottom edge (an exclusive end clamped to size - 1); ours ends at the grid's edge;
- each stage's scorer input (both branches, `use_mask`) is multiplied by the previous stage's
  keep mask, a Gumbel-noised soft keep probability (`hard_score` off), at inference too,
  although every token is restored after the stage; here every stage scores the tokens as
  they are.

The memory exposes no per-entry ego pose, so the motion code is `[vx, vy, dt]` only (ToC3D
reads its history queries from StreamPETR's memory before the frame's update, and so feeds the
entry's absolute timestamp, negated, and the 12 entries of its global ego pose at push time;
the elapsed time is the evidently intended input). Queries are never touched.

Not reproduced, and why: ToC3D trains its scorers at the backbone's learning rate (the
image backbone's `lr_mult = 0.1`, 1e-5 against the head's 1e-4) over 24 epochs; the tiny
recipes' 1,500-step fine-tunes train them at 1e-3 with the detector at 0.02 of that, as
DynamicViT's. Its accelerated blocks add their residuals without stochastic depth; ours keep
the block's drop path (0 on the tiny preset; ViT-L's paper recipes train with 0.3). Its
scorers start from timm's truncated-normal initialisation (keep probabilities 0.500 +- 0.001
on a first batch), ours from PyTorch's default (0.456 +- 0.033): with top-k routing this only
changes which arbitrary ranking the first steps use.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import torch
from torch import Tensor, nn

from sparsekit.model.vit import SIZE_MAX, check_sizes
from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    ExplicitSchedule,
    KeepSchedule,
    MergeBuffer,
    Routing,
    Scores,
    SiteContext,
    SparsityState,
    Stream,
    StreamPolicy,
    Warmup,
    WindowTopKRouter,
)
from sparsekit.sparsity.plan import SparseConfig, StreamPlan
from sparsekit.sparsity.scorers import KEEP, PredictorLG, predictor_sites

from .history import HistoryTokenScorer
from .targets import box_patch_mask, ground_truth_boxes, mean_gaussian_focal

SCHEDULES: dict[str, tuple[float, ...]] = {"fast": (0.7, 0.5, 0.5), "faster": (0.5, 0.4, 0.3)}
# Stash keys of this strategy in the pass's `SparsityState`.
STAGE_SPLIT = "toc3d.split"
RELEVANCE = "toc3d.relevance"


@dataclass
class ToC3DConfig(SparseConfig):
    """ToC3D keys.

    Attributes:
        schedule: `fast`, `faster`, or `auto` (by `tkr`); explicit `tokens.ratios` (one per
            stage) replace it.
        history: memory queries that guide the scores (the newest ones).
        relevance_weight: weight of the Gaussian focal loss on the token scores.
        queries: ToC3D thins image tokens only; must stay disabled.
    """

    name: str = "toc3d"
    schedule: Literal["auto", "fast", "faster"] = "auto"
    history: int = 64
    relevance_weight: float = 5.0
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
        check_sizes(self, ("history",), SIZE_MAX)
        if self.relevance_weight < 0:
            raise ValueError(f"relevance_weight: {self.relevance_weight} is negative; use e.g. 5")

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
        starts = sorted(set(self.tokens.layers)) or windowed_sites(predictor_sites(depth), spec)
        ratios = self.stage_ratios()
        if len(ratios) != len(starts) and not self.tokens.ratios:
            # The schedule's stage count: named by the key that makes the other count.
            keep = f"schedule {self.schedule!r} keeps {len(ratios)} stage ratios {list(ratios)}"
            advice = (
                f"give tokens.ratios with one keep ratio per stage ({len(starts)} values, "
                "non-increasing)"
            )
            if depth >= len(ratios):  # else the backbone has too few blocks for the schedule
                advice += f", or tokens.layers with {len(ratios)} blocks"
            if self.tokens.layers:
                raise ValueError(
                    f"tokens.layers: {self.tokens.layers} makes {len(starts)} stages, and "
                    f"{keep}; {advice}"
                )
            raise ValueError(
                f"schedule: {keep.removeprefix('schedule ')}, and the default sites of the "
                f"{depth}-block backbone make {len(starts)} stages, at blocks {starts}; {advice}"
            )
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


def windowed_sites(sites: list[int], spec: DetectorSpec) -> list[int]:
    """`sites` with each global block moved to the next windowed one not taken yet: ToC3D
    refuses to score at a global block (`ToC3DEVAViT`'s assertion). Where the windowed blocks
    cannot hold one site each so (a backbone of alternating blocks), `sites` stay as they are.

    On the SToRe3D supplement's ViT-B layout (global blocks 1, 3, .., 11, 0-based) 3, 6, 9
    become 4, 6, 10; on its ViT-L (global 2, 5, .., 23) ToC3D's 6, 12, 18 stay, as on the tiny
    preset (global 2, 5) its 1, 3, 4 do.
    """
    moved: list[int] = []
    for site in sites:
        later = [
            i
            for i in range(max([site, *(m + 1 for m in moved)]), spec.backbone_layers)
            if i not in spec.global_layers
        ]
        if not later:
            return list(sites)
        moved.append(later[0])
    return moved


class ToC3DScorer(nn.Module):
    """Scores a stage's tokens from history queries where the memory holds them.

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
            HistoryTokenScorer(c, d, config.history, spec.pc_range) for _ in starts
        )

    def stage_of(self, layer: int) -> int:
        """The stage a block belongs to."""
        return bisect.bisect_right(self.starts, layer) - 1

    def forward(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        log_probs = self.log_probs(self.stage_of(ctx.layer), stream, ctx)  # [B * V, N, 2]
        if ctx.training:  # keep logits, whose sigmoid is the keep probability, for the loss
            logits = log_probs[..., KEEP] - log_probs[..., 1 - KEEP]
            dense = logits.new_zeros(stream.x.shape[0], stream.total)
            state.stash.setdefault(RELEVANCE, []).append(dense.scatter(1, stream.index, logits))
        return Scores(score=log_probs[..., KEEP])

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


@dataclass
class _StageSplit:
    stage: int
    keep: int
    routing: Routing
    scores: Tensor
    pos: Tensor | None = None
    carried: Tensor | None = None  # index of the thinned stream the last block left as is


class StagePolicy(StreamPolicy):
    """Scores and routes once per stage and splits every block of the stage the same way.

    The grid is complete and in order again after every block and a stage's scores do not
    change, so each block of a stage keeps the same tokens (ToC3D recomputes that same top-k
    every block). Handing the backbone the very same positions tensor lets it keep its
    attention geometry (window layout, RoPE tables) for the whole stage as well.
    """

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        keep = self.keep_at(ctx.layer, ctx, stream.total)
        if keep is None or keep >= stream.count:
            return stream
        stage = self.scorer.stage_of(ctx.layer)
        split = state.stash.get(STAGE_SPLIT)
        if split is not None and split.carried is not None:
            if stream.index is split.carried and (split.stage, split.keep) == (stage, keep):
                return stream  # still thinned by the stage's split (see `exit_at`)
            # Handed another stream than the one left thinned: forget that split's merge.
            state.stash.pop(ctx.kind, None)
            split.carried = None
        if split is None or (split.stage, split.keep) != (stage, keep):
            scores = self.score(stream, ctx, state)
            for name, value in scores.losses.items():
                state.add_loss(name, value)
            routing = self.router.route(scores.score, keep, stream, ctx)
            split = state.stash[STAGE_SPLIT] = _StageSplit(stage, keep, routing, scores.score)
        out = self.buffer.split(stream, split.routing, split.scores, state, ctx.kind)
        if split.pos is None:
            split.pos = out.fields["pos"]
        return replace(out, fields={**out.fields, "pos": split.pos})

    def exit_at(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        """After block `ctx.layer`: keep the stream thinned when the next block belongs to the
        same stage with the same count, else unmerge (merged tokens get the residuals)."""
        split = state.stash.get(STAGE_SPLIT)
        nxt = ctx.layer + 1
        if split is not None and ctx.kind in state.stash and nxt < ctx.spec.backbone_layers:
            keep = self.keep_at(nxt, ctx, stream.total)
            if self.scorer.stage_of(nxt) == split.stage and keep == split.keep:
                split.carried = stream.index
                return stream
        if split is not None:
            split.carried = None
        return self.buffer.after_block(stream, state, ctx.kind)


class ToC3DStrategy(ComposedStrategy):
    """ToC3D: history-query-guided token scores; per-window top-k, the rest merged each block."""

    config_class = ToC3DConfig

    def __init__(self, config: ToC3DConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        starts, schedule = config.keep_schedule(spec)
        self.policies["backbone"] = StagePolicy(
            scorer=ToC3DScorer(spec, starts, config),
            router=WindowTopKRouter(),
            buffer=MergeBuffer(),
            schedule=schedule,
        )

    def exit(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if ctx.kind != "backbone":
            return stream
        policy = self.policies["backbone"]
        assert isinstance(policy, StagePolicy)
        return policy.exit_at(stream, ctx, state)

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        """The scorers' losses and the Gaussian focal relevance loss of every stage."""
        out = super().losses(state, targets)
        relevance = state.stash.pop(RELEVANCE, [])
        state.stash.pop(STAGE_SPLIT, None)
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
