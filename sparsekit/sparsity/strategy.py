"""Strategies: what a recipe names. A strategy is called at every site of the detector."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, cast

from torch import Tensor, nn

from sparsekit.sparsity.buffers import MergeBuffer
from sparsekit.sparsity.interfaces import Buffer, Router, Scorer
from sparsekit.sparsity.routers import WindowTopKRouter
from sparsekit.sparsity.schedules import KeepSchedule, keep_count, layer_fractions
from sparsekit.sparsity.site import DetectorSpec, SiteContext, SiteKind, SparsityState
from sparsekit.sparsity.stream import Scores, Stream, join_views, split_views


@dataclass
class StrategyConfig:
    """The recipe's `[strategy]` table. Strategies subclass it to add keys of their own.

    Attributes:
        name: the registered strategy.
        tkr: total keep ratio, in (0, 1].
    """

    name: str = "dense"
    tkr: float = 1.0

    def validate(self) -> None:
        """Raise `ValueError("key: what is wrong; what is valid")` for values out of range."""
        if not 0.0 < self.tkr <= 1.0:
            raise ValueError(f"tkr: {self.tkr!r} is outside (0, 1]; use a ratio such as 0.5")


class Strategy(nn.Module):
    """A sparsity strategy: the detector calls `enter` before and `exit` after every block.

    Subclasses set `config_class` to their config dataclass, and override the three hooks or
    compose `StreamPolicy`s through `ComposedStrategy`. A strategy holds trainable scorers but
    no per-pass state: that lives in the `SparsityState` the detector hands to every call.

    Args:
        config: the validated `[strategy]` table.
        spec: the detector the strategy is built for.
    """

    config_class: ClassVar[type[StrategyConfig]] = StrategyConfig
    # True where `losses` distils from a dense teacher (set on the class or the instance): the
    # trainer then runs the dense detector with the weights of `train.init`, frozen, on every
    # training batch and hands its `image_outputs` (backbone features, centre-head
    # predictions) to `losses` as `targets["teacher"]`.
    wants_teacher: bool = False
    # True where the strategy reads where the decoder's cross-attention looked: in training
    # passes each decoder site's `exit` then gets it as `ctx.attention` (`AttentionTaps`).
    wants_attention: bool = False

    def __init__(self, config: StrategyConfig, spec: DetectorSpec) -> None:
        super().__init__()
        self.config = config
        self.spec = spec

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        """The stream the block at `ctx` processes."""
        state.record(ctx, stream)
        return stream

    def exit(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        """The stream after the block at `ctx` ran (merge buffers unmerge here)."""
        return stream

    def finish(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        """The complete stream, every original item in order, after the last site of a kind."""
        return stream

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        """Auxiliary losses of this pass (ratio, relevance, ...), already weighted."""
        return dict(state.losses)

    def planned_ratios(self, kind: SiteKind) -> dict[int, float]:
        """Target keep ratio per site layer of one kind (empty where the stream is not thinned)."""
        return {}

    def planned_fractions(self, kind: SiteKind) -> list[float]:
        """Fraction of the dense layout each layer of one kind processes at inference."""
        return [1.0] * self.spec.layers(kind)

    def count_tolerance(self, kind: SiteKind) -> int:
        """How far (items per row) a site's kept count may fall from `planned_fractions`."""
        return 1


class StreamPolicy(nn.Module):
    """Scorer, router, buffer and schedule for one kind of stream (tokens or queries).

    Args:
        scorer: gives relevance to items; None scores every item equally (for random routing).
        router: turns scores into a split.
        buffer: what happens to the rest.
        schedule: keep ratio per site, warm-up and reactivation.
        joint_views: for tokens (a backbone policy; queries, one row per sample already,
            ignore it), rank the tokens of all of a sample's camera images together
            (one keep count per sample, so a view full of objects may keep more than an
            empty one) rather than each image alone (the same count in every image). From
            the first site on, the stream is joint (`join_views`: one row per sample, field
            `VIEW`); `finish` hands back one row per image. Stash buffers only (store, drop):
            a merge buffer's groups are windows of one image. Not with a window router: it
            keeps the same share of every window (so of every image), and its window ids
            come from the grid position alone, which on a joint stream would lump the same
            window of all the views together.
    """

    def __init__(
        self,
        scorer: Scorer | None,
        router: Router,
        buffer: Buffer,
        schedule: KeepSchedule,
        joint_views: bool = False,
    ) -> None:
        super().__init__()
        if joint_views and isinstance(buffer, MergeBuffer):
            # No "key: " prefix: the strategy's code chose this, not a recipe key.
            raise ValueError(
                "a merge buffer cannot rank views jointly (StreamPolicy joint_views=True), as "
                "its groups are one image's windows; use a StoreBuffer or a DropBuffer"
            )
        if joint_views and isinstance(router, WindowTopKRouter):
            raise ValueError(
                "a window router cannot rank views jointly (StreamPolicy joint_views=True), "
                "as it keeps the same share of every image's windows; use a top-k router"
            )
        self.scorer = scorer
        self.router = router
        self.buffer = buffer
        self.schedule = schedule
        self.joint_views = joint_views

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        key = ctx.kind
        if self.schedule.reactivate_at == ctx.layer:
            stream = self.buffer.reactivate(stream, state, key)
        ratio = self.ratio_at(ctx.layer, ctx)
        if self.joint_views and ctx.kind == "backbone" and ratio is not None:
            stream = join_views(stream, ctx.spec.views)
        keep = keep_count(ratio, stream.total) if ratio is not None else None
        if keep is not None and keep < stream.count:
            scores = self.score(stream, ctx, state)
            for name, value in scores.losses.items():
                state.add_loss(name, value)
            routing = self.router.route(scores.score, keep, stream, ctx)
            if routing.mask is not None:
                state.masks.setdefault(key, []).append(routing.mask)
            stream = self.buffer.split(stream, routing, scores.score, state, key)
        return stream

    def ratio_at(self, layer: int, ctx: SiteContext) -> float | None:
        """Keep ratio at site `layer` (None: not a site): the warm-up's ratio in training, the
        target's at inference."""
        return self.schedule.keep_ratio_at(layer, ctx.step if ctx.training else None)

    def keep_at(self, layer: int, ctx: SiteContext, total: int) -> int | None:
        """Items of a `total`-item layout to keep at site `layer` (None: not a site)."""
        ratio = self.ratio_at(layer, ctx)
        return keep_count(ratio, total) if ratio is not None else None

    def score(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        if self.scorer is None:
            return Scores(score=stream.x.new_zeros(stream.x.shape[:2]))
        return self.scorer(stream, ctx, state)

    def exit(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return self.buffer.after_block(stream, state, key)

    def finish(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return self.buffer.restore(stream, state, key)


class ComposedStrategy(Strategy):
    """A strategy made of one `StreamPolicy` per stream kind; kinds without one pass through.

    Subclasses build their policies in `__init__` and assign `self.policies`.
    """

    def __init__(self, config: StrategyConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        self.policies = nn.ModuleDict()

    def policy(self, kind: SiteKind) -> StreamPolicy | None:
        """The policy of stream `kind`, or None where that stream passes through."""
        return cast(StreamPolicy, self.policies[kind]) if kind in self.policies else None

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if (policy := self.policy(ctx.kind)) is not None:
            stream = policy.enter(stream, ctx, state)
        state.record(ctx, stream)
        return stream

    def exit(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if (policy := self.policy(ctx.kind)) is not None:
            stream = policy.exit(stream, state, ctx.kind)
        return stream

    def finish(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if (policy := self.policy(ctx.kind)) is not None:
            # A joint stream (`joint_views`) leaves as one row per image again.
            stream = split_views(policy.finish(stream, state, ctx.kind), ctx.spec.views)
        return stream

    def planned_ratios(self, kind: SiteKind) -> dict[int, float]:
        policy = self.policy(kind)
        return {} if policy is None else policy.schedule.schedule.ratios()

    def planned_fractions(self, kind: SiteKind) -> list[float]:
        policy = self.policy(kind)
        if policy is None:
            return super().planned_fractions(kind)
        return layer_fractions(
            policy.schedule.schedule.ratios(),
            self.spec.layers(kind),
            policy.schedule.reactivate_at,
            restore_each_block=isinstance(policy.buffer, MergeBuffer),
        )

    def count_tolerance(self, kind: SiteKind) -> int:
        policy = self.policy(kind)
        if policy is None:
            return 1
        # A router of one's own need only `route`; rounding then costs at most one item a row.
        tolerance_of = getattr(policy.router, "count_tolerance", None)
        tolerance = 1 if tolerance_of is None else int(tolerance_of(self.spec))
        # A merge buffer adds one representative per routing group; a router's tolerance is
        # one item per group, so the representatives add as much again.
        return 2 * tolerance if isinstance(policy.buffer, MergeBuffer) else tolerance
