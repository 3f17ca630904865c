"""Joint token streams end to end: a SparseViT whose views are ranked together against each
camera image run alone through the same network, keeping the same tokens."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import torch
from torch import nn

from sparsekit.model.vit import SparseViT, ViTConfig
from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    DropBuffer,
    ExplicitSchedule,
    KeepSchedule,
    Scores,
    SiteContext,
    SparsityState,
    StoreBuffer,
    StrategyConfig,
    Stream,
    StreamPolicy,
    TopKRouter,
    WindowTopKRouter,
)
from sparsekit.sparsity.stream import VIEW

SIZE = (96, 160)  # grid 6 x 10: windows of 4 leave partial windows at both edges
GRID = (6, 10)
N = GRID[0] * GRID[1]
VIEWS = 3
SAMPLES = 2


def model_and_spec() -> tuple[SparseViT, DetectorSpec]:
    """A small ViT (4 blocks, global 1 and 3, windows of 4) and its spec for 3 views."""
    torch.manual_seed(0)
    config = ViTConfig(dim=32, depth=4, heads=2, window=4, global_layers=(1, 3), pos_grid=GRID)
    model = SparseViT(config).eval()
    spec = DetectorSpec(
        **model.spec_fields(SIZE), views=VIEWS, decoder_layers=1, decoder_dim=8, num_queries=4
    )
    return model, spec


class Table:
    """Scores every token by a fixed table `[R, total]` of the layout its stream indexes."""

    def __init__(self, table: torch.Tensor) -> None:
        self.table = table

    def __call__(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        return Scores(score=torch.gather(self.table, 1, stream.index))


def strategy(spec, table, ratios, buffer, joint, reactivate_at=None) -> ComposedStrategy:
    out = ComposedStrategy(StrategyConfig(name="test"), spec)
    schedule = KeepSchedule(ExplicitSchedule(ratios), reactivate_at=reactivate_at)
    out.policies["backbone"] = StreamPolicy(
        Table(table), TopKRouter(), buffer, schedule, joint_views=joint
    )
    return out


def run(model, spec, images, strat):
    state = SparsityState()
    ctx = lambda i: SiteContext("backbone", i, spec)  # noqa: E731
    with torch.no_grad():
        return model(images, strat, state, ctx), state


class Skip(nn.Module):
    """A block that leaves its tokens as they are."""

    def forward(self, x: torch.Tensor, *args: object) -> torch.Tensor:
        return x


@contextmanager
def skipping(model: SparseViT, blocks: set[int]) -> Iterator[None]:
    kept = {i: model.blocks[i] for i in blocks}
    for i in blocks:
        model.blocks[i] = Skip()
    try:
        yield
    finally:
        for i, block in kept.items():
            model.blocks[i] = block


def top_counts(table: torch.Tensor, keep: int) -> list[int]:
    """Per image, how many of a sample's `keep` highest scores (all views together) it holds:
    the reference rule of the joint ranking, by a plain sort of each sample's scores."""
    counts = []
    for sample in table:
        order = sorted(range(sample.numel()), key=lambda i: -float(sample[i]))[:keep]
        counts += [sum(1 for i in order if i // N == v) for v in range(VIEWS)]
    return counts


@pytest.mark.parametrize(
    ("buffer", "reactivate_at"), [(StoreBuffer, 3), (StoreBuffer, None), (DropBuffer, None)]
)
def test_a_joint_vit_pass_is_each_image_alone_keeping_its_share(buffer, reactivate_at):
    """Two sites (0.4 then 0.25 of a sample's 180 tokens: 72 then 45), scores that favour
    the views unequally and differently in the two samples: the joint pass's output is, image
    by image, that of the image alone through a per-image policy keeping the count the
    joint ranking gave it (windows, global blocks, RoPE, the store or drop, the split)."""
    model, spec = model_and_spec()
    g = torch.Generator().manual_seed(3)
    images = torch.randn(SAMPLES * VIEWS, 3, *SIZE, generator=g)
    bias = torch.tensor([[0.0, 0.2, -0.15], [-0.2, 0.0, 0.25]]).repeat_interleave(N, 1)
    table = torch.rand(SAMPLES, VIEWS * N, generator=g) + bias  # distinct scores
    ratios = {1: 0.4, 2: 0.25}
    first, second = top_counts(table, 72), top_counts(table, 45)
    assert first == [20, 34, 18, 9, 21, 42] and second == [13, 23, 9, 0, 12, 33]
    joint = strategy(spec, table, ratios, buffer(), True, reactivate_at)
    got, state = run(model, spec, images, joint)
    assert state.indices["backbone.1"].shape == (SAMPLES, 72)
    assert state.indices["backbone.2"].shape == (SAMPLES, 45)
    for r in range(SAMPLES * VIEWS):
        s, v = divmod(r, VIEWS)
        own = table[s : s + 1, v * N : (v + 1) * N]
        if second[r]:
            alone_ratios, skipped = {1: first[r] / N, 2: second[r] / N}, set()
        else:
            # Image 3 keeps none of its tokens at the second site: no block touches them
            # until they return (block 3 with a reactivation; never without one).
            alone_ratios = {1: first[r] / N}
            skipped = {2} if reactivate_at == 3 else {2, 3}
        alone = strategy(spec, own, alone_ratios, buffer(), False, reactivate_at)
        with skipping(model, skipped):
            want, alone_state = run(model, spec, images[r : r + 1], alone)
        assert alone_state.indices["backbone.1"].shape == (1, first[r])
        torch.testing.assert_close(got[r : r + 1], want, atol=2e-5, rtol=1e-5)


def test_a_joint_stream_sorted_by_score_still_attends_image_by_image():
    """A router that hands its kept tokens back in score order (not by position): the joint
    stream's tokens are interleaved across views, and the pass still equals the one whose
    router keeps the same tokens in position order."""

    class ScoreOrder(TopKRouter):
        def route(self, scores, keep, stream, ctx):
            routing = super().route(scores, keep, stream, ctx)
            kept = torch.gather(scores, 1, routing.keep)
            routing.keep = torch.gather(routing.keep, 1, kept.argsort(1, descending=True))
            return routing

    model, spec = model_and_spec()
    g = torch.Generator().manual_seed(5)
    images = torch.randn(SAMPLES * VIEWS, 3, *SIZE, generator=g)
    table = torch.rand(SAMPLES, VIEWS * N, generator=g)
    ratios = {1: 0.4}
    plain = strategy(spec, table, ratios, StoreBuffer(), True, 3)
    want, _ = run(model, spec, images, plain)
    shuffled = strategy(spec, table, ratios, StoreBuffer(), True, 3)
    shuffled.policies["backbone"].router = ScoreOrder()
    seen = []
    original_enter = shuffled.enter

    def enter(stream, ctx, state):
        out = original_enter(stream, ctx, state)
        seen.append(out)
        return out

    shuffled.enter = enter  # type: ignore[method-assign]
    got, _ = run(model, spec, images, shuffled)
    view = seen[1].fields[VIEW]
    assert bool((view[:, 1:] < view[:, :-1]).any())  # not sorted by view
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)


def test_a_complete_joint_stream_is_the_dense_pass():
    """A site at ratio 1.0 (a warm-up's first step) joins the views and thins nothing: the
    images go through windows and global blocks as a complete joint stream (grouped by a
    reshape), and the output is the plain dense path's."""
    model, spec = model_and_spec()
    images = torch.randn(SAMPLES * VIEWS, 3, *SIZE, generator=torch.Generator().manual_seed(7))
    table = torch.zeros(SAMPLES, VIEWS * N)
    seen = []
    joint = strategy(spec, table, {0: 1.0}, StoreBuffer(), True)
    original_enter = joint.enter

    def enter(stream, ctx, state):
        seen.append(original_enter(stream, ctx, state))
        return seen[-1]

    joint.enter = enter  # type: ignore[method-assign]
    got, state = run(model, spec, images, joint)
    assert seen[0].x.shape[:2] == (SAMPLES, VIEWS * N) and VIEW in seen[-1].fields
    with torch.no_grad():
        want = model.forward_dense(images)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_a_window_router_cannot_rank_views_jointly():
    """A window router keeps the same share of every window; on a joint stream its windows
    were a window position of all the views at once (the ids come from the grid position
    alone), so a 50 % split by view kept all of view 1's window and none of view 0's: each
    image's window is not the rule's. Refused, as a merge buffer is."""
    schedule = KeepSchedule(ExplicitSchedule({1: 0.5}))
    with pytest.raises(
        ValueError, match="a window router cannot rank views jointly .* use a top-k router"
    ):
        StreamPolicy(None, WindowTopKRouter(), StoreBuffer(), schedule, joint_views=True)
    StreamPolicy(None, WindowTopKRouter(), StoreBuffer(), schedule)  # per image: fine


def test_token_recall_of_a_joint_site_counts_each_samples_images_alone():
    """Two samples whose views keep different counts: the recall of a joint site is, per
    image, its marked tokens among that image's kept positions (restated: position `v * N + i`
    of sample s is token i of image `s * V + v`)."""
    spec_n = 8  # tokens per image
    state = SparsityState()
    index = torch.tensor([[0, 3, 9, 10, 11, 17], [1, 2, 4, 5, 6, 23]])  # V = 3 views of 8
    ctx = SiteContext("backbone", 1, model_and_spec()[1])
    state.record(ctx, Stream(torch.zeros(2, 6, 1), index, 3 * spec_n))
    marked = torch.zeros(2 * 3, spec_n, dtype=torch.bool)
    marked[0, 3] = marked[1, 1] = marked[1, 2] = marked[2, 1] = True  # sample 0
    marked[3, 4] = marked[3, 7] = marked[5, 7] = True  # sample 1
    kept = 0
    for s, row in enumerate(index.tolist()):
        for p in row:
            kept += int(marked[s * 3 + p // spec_n, p % spec_n])
    assert kept == 6  # images 0: 3; 1: 1, 2; 2: 1; 3: 4; 5: 7 (image 3's 7 was not kept)
    assert state.kept_of("backbone", marked) == {"backbone.1": (kept, 7)}
