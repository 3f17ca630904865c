"""Rules of the sparsity vocabulary that no other test pinned (found by a mutation audit).

Each test restates its rule from the docstring it comes from and checks it on small hand-made
data, so that a plausible wrong rule (an off-by-one, a swapped index, a lost epsilon) fails.
"""

from __future__ import annotations

import math

import torch

from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    ExplicitSchedule,
    GumbelTopKRouter,
    KeepSchedule,
    MergeBuffer,
    Routing,
    Scores,
    SiteContext,
    SparsityState,
    StoreBuffer,
    Stream,
    StreamPolicy,
    TopKRouter,
    WindowTopKRouter,
)
from sparsekit.sparsity.routers import split_by_keep_mask, window_ids
from sparsekit.sparsity.schedules import keep_count, layer_fractions
from sparsekit.sparsity.stream import VIEW, join_views, split_views

# 4 blocks, windows of 2 on a 5 x 5 grid (partial windows on the last row and column).
SPEC = DetectorSpec(4, 4, (1, 3), 2, (5, 5), 1, 3, 4, 6)


def routing_of(
    keep_mask: list[list[bool]], groups: torch.Tensor | None = None, num_groups: int = 1
) -> Routing:
    keep, rest = split_by_keep_mask(torch.tensor(keep_mask))
    return Routing(keep=keep, rest=rest, groups=groups, num_groups=num_groups)


def test_join_views_offsets_a_thinned_images_positions_by_its_dense_layout():
    """Position `i` of view `v` becomes `v * total + i`, `total` being the image's dense
    layout, not the count it still holds: two views of 6 tokens, 2 kept in each."""
    x = torch.arange(4.0).reshape(2, 2, 1)  # rows: sample 0's views 0 and 1
    thinned = Stream(x=x, index=torch.tensor([[1, 4], [0, 5]]), total=6)
    joint = join_views(thinned, 2)
    assert joint.total == 12
    assert joint.index.tolist() == [[1, 4, 6 + 0, 6 + 5]]
    assert joint.fields[VIEW].tolist() == [[0, 0, 1, 1]]
    assert joint.x.flatten().tolist() == [0.0, 1.0, 2.0, 3.0]


def test_split_views_hands_back_each_views_own_tokens_in_view_order():
    """A complete joint stream whose views arrive interleaved (view 1 first) splits into one
    row per image, view 0's row first, each row that view's features and fields."""
    x = torch.arange(6.0).reshape(2, 3, 1)  # views 0 and 1 of one sample, 3 tokens each
    pos = torch.tensor([[[0, 0], [0, 1], [0, 2]], [[1, 0], [1, 1], [1, 2]]])
    joint = join_views(Stream.dense(x, {"pos": pos}), 2)
    interleaved = joint.gather(torch.tensor([[3, 4, 5, 0, 1, 2]]))
    back = split_views(interleaved, 2)
    assert back.x.flatten().tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert back.index.tolist() == [[0, 1, 2], [0, 1, 2]]
    assert torch.equal(back.fields["pos"], pos)


def test_keep_count_floors_the_exact_decimal_product():
    """`floor(ratio * total)`: 0.29 of 100 is 29 and 0.57 of 100 is 57, although the float
    products are 28.999... and 56.999..."""
    assert 0.29 * 100 < 29 and 0.57 * 100 < 57  # the float error the rule must absorb
    assert keep_count(0.29, 100) == 29
    assert keep_count(0.57, 100) == 57
    assert keep_count(0.999, 100) == 99  # still a floor, not a round


def test_layer_fractions_ignore_a_site_ratio_above_the_current_fraction():
    """Routing only thins: a later site at 0.8 after one at 0.5 leaves the stream at 0.5."""
    assert layer_fractions({2: 0.5, 4: 0.8}, 6) == [1.0, 1.0, 0.5, 0.5, 0.5, 0.5]


def test_layer_fractions_reactivate_before_routing_at_the_same_layer():
    """At a layer that both reactivates and routes, the stream is made complete and then
    thinned to the site's ratio (as `StreamPolicy.enter` does)."""
    assert layer_fractions({1: 0.5, 3: 0.25}, 4, reactivate_at=3) == [1.0, 0.5, 0.5, 0.25]


def test_a_policy_reactivating_and_routing_at_one_site_thins_the_complete_stream():
    """The enter order behind the rule above: 8 items, 0.5 at layer 1, 0.25 at layer 3 which
    also reactivates; layer 3 keeps 2 of the 8 (its best by score), not of the 4 active."""

    class ByIndex:
        def __call__(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
            return Scores(score=stream.index.float())

    schedule = KeepSchedule(ExplicitSchedule({1: 0.5, 3: 0.25}), reactivate_at=3)
    policy = StreamPolicy(ByIndex(), TopKRouter(), StoreBuffer(), schedule)
    state, stream = SparsityState(), Stream.dense(torch.randn(1, 8, 2))
    counts = []
    for layer in range(4):
        stream = policy.enter(stream, SiteContext("decoder", layer, SPEC), state)
        counts.append(stream.count)
    assert counts == [8, 4, 4, 2]
    assert stream.index.tolist() == [[6, 7]]


def test_gumbel_mask_gradient_is_the_midpoint_sigmoid_of_the_perturbed_scores():
    """Keep the top-k of `s + g` (g standard Gumbel, `-log(-log(u))` with u drawn from the
    pass's generator); the mask's forward value is that hard 0/1 decision and its gradient
    that of `sigmoid((s + g - t) / tau)`, t midway between the k-th and (k+1)-th perturbed
    scores: d(sum w * mask)/ds = w * sig * (1 - sig) / tau."""
    seed, tau, keep = 11, 0.5, 3
    scores = torch.tensor(
        [[0.3, 0.2, 0.1, 0.0, -0.1, -0.2, -0.3, -0.4], [0.0, 0.4, 0.1, -0.2, 0.3, 0.2, -0.1, 0.5]],
        requires_grad=True,
    )
    u = torch.rand(scores.shape, generator=torch.Generator().manual_seed(seed))
    perturbed = scores.detach() + (-torch.log(-torch.log(u)))
    ranked = perturbed.sort(1, descending=True).values
    threshold = (ranked[:, keep - 1 : keep] + ranked[:, keep : keep + 1]) / 2
    sig = torch.sigmoid((perturbed - threshold) / tau)
    want_keep = perturbed.topk(keep, 1).indices.sort(1).values
    plain_keep = scores.detach().topk(keep, 1).indices.sort(1).values
    assert not torch.equal(want_keep, plain_keep)  # the noise changes the choice here

    ctx = SiteContext(
        "backbone", 1, SPEC, training=True, generator=torch.Generator().manual_seed(seed)
    )
    stream = Stream.dense(torch.zeros(2, 8, 1))
    routing = GumbelTopKRouter(tau=tau).route(scores, keep, stream, ctx)
    assert torch.equal(routing.keep, want_keep)
    hard = torch.zeros(2, 8).scatter(1, want_keep, 1.0)
    assert torch.equal(routing.mask.detach(), hard)
    w = torch.linspace(-1.0, 2.0, 16).reshape(2, 8)
    (routing.mask * w).sum().backward()
    torch.testing.assert_close(scores.grad, w * sig * (1 - sig) / tau)


def grid_stream(rows: int, cols: int) -> Stream:
    pos = torch.stack(torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij"), -1)
    return Stream.dense(torch.zeros(1, rows * cols, 1), {"pos": pos.reshape(1, -1, 2)})


def reference_window(r: int, c: int, cols: int, window: int) -> int:
    """Windows numbered row by row from the top-left; a partial last window still counts."""
    per_row = math.ceil(cols / window)
    return (r // window) * per_row + c // window


def test_window_ids_number_windows_row_major_with_partial_ones():
    for rows, cols in ((4, 6), (3, 5), (5, 2)):
        stream = grid_stream(rows, cols)
        ids, count = window_ids(stream.fields["pos"], (rows, cols), 2)
        want = [reference_window(r, c, cols, 2) for r in range(rows) for c in range(cols)]
        assert ids[0].tolist() == want
        assert count == math.ceil(rows / 2) * math.ceil(cols / 2)


def test_window_top_k_keeps_the_floor_of_each_windows_share_but_at_least_one():
    """Each window keeps `floor(size * keep / N)` of its best tokens, at least one: on a 5 x 5
    grid with windows of 2 and keep 10 of 25, the 4-token windows keep 1 (1.6), the 2-token
    and 1-token edge windows 1 (0.8 and 0.4, raised to one): 9 in all."""
    stream = grid_stream(5, 5)
    scores = torch.arange(25.0).reshape(1, 25) * ((-1) ** torch.arange(25)).float()
    routing = WindowTopKRouter(window=2).route(scores, 10, stream, SiteContext("backbone", 1, SPEC))
    members: dict[int, list[int]] = {}
    for i in range(25):
        members.setdefault(reference_window(i // 5, i % 5, 5, 2), []).append(i)
    want = []
    for items in members.values():
        quota = max(1, len(items) * 10 // 25)
        want += sorted(items, key=lambda i: -float(scores[0, i]))[:quota]
    assert routing.keep.tolist() == [sorted(want)]
    assert len(want) == 9


def test_window_router_tolerance_is_one_item_per_window():
    """Rounding happens per window: the tolerance is the number of windows (9 on 5 x 5)."""
    assert WindowTopKRouter().count_tolerance(SPEC) == 9
    assert WindowTopKRouter(window=5).count_tolerance(SPEC) == 1


def test_merge_gives_no_representative_to_a_group_without_merged_items():
    """Three groups, merged items only in groups 0 and 2: two representatives, in group order,
    each the (equal-score) mean of its group, indexed past the layout from `total` on."""
    x = torch.tensor([[[1.0], [2.0], [4.0], [8.0], [16.0]]])
    routing = routing_of(
        [[True, False, False, False, False]], groups=torch.tensor([[0, 0, 2, 2]]), num_groups=3
    )
    active = MergeBuffer().split(Stream.dense(x), routing, torch.zeros(1, 5), SparsityState(), "t")
    assert active.x.flatten().tolist() == [1.0, 3.0, 12.0]
    assert active.index.tolist() == [[0, 5, 6]]


def test_merge_weights_stay_finite_for_groups_of_very_unlike_scores():
    """The softmax is taken within each group: a group of log-probabilities near -1000 merges
    with weights e / (1 + e) and 1 / (1 + e), whatever another group's scores are."""
    x = torch.tensor([[[0.0], [1.0], [3.0], [10.0], [20.0]]])
    scores = torch.tensor([[0.0, 0.0, -1.0, -1000.0, -1001.0]])
    routing = routing_of(
        [[True, False, False, False, False]], groups=torch.tensor([[0, 0, 1, 1]]), num_groups=2
    )
    active = MergeBuffer().split(Stream.dense(x), routing, scores, SparsityState(), "t")
    e = math.e
    want = [0.0, (e * 1.0 + 3.0) / (1 + e), (e * 10.0 + 20.0) / (1 + e)]
    torch.testing.assert_close(active.x.flatten(), torch.tensor(want))


def test_merge_representative_integer_field_is_the_rounded_weighted_mean():
    """An integer field (grid positions) of a representative is its weighted mean rounded to
    the nearest integer: merged columns 1 and 2 at weights 0.2 / 0.8 give 1.8 -> 2."""
    x = torch.zeros(1, 3, 1)
    pos = torch.tensor([[[0, 0], [0, 1], [0, 2]]])
    scores = torch.log(torch.tensor([[0.5, 0.1, 0.4]]))
    routing = routing_of([[True, False, False]])
    active = MergeBuffer().split(
        Stream.dense(x, {"pos": pos}), routing, scores, SparsityState(), "t"
    )
    assert active.fields["pos"].tolist() == [[[0, 0], [0, 2]]]
    assert active.fields["pos"].dtype == torch.int64


def test_kept_of_does_not_count_a_representative_as_the_last_item():
    """A merged representative (position `total` or beyond) stands for no marked item: a
    site that kept item 0 and a representative processed none of the marked last item."""
    state = SparsityState()
    index = torch.tensor([[0, 4]])  # total 4: position 4 is the representative
    state.record(SiteContext("backbone", 2, SPEC), Stream(torch.zeros(1, 2, 1), index, 4))
    marked = torch.tensor([[False, False, False, True]])
    assert state.kept_of("backbone", marked) == {"backbone.2": (0, 1)}


def test_peak_buffer_bytes_is_the_passs_maximum_across_streams():
    """The peak over the pass: a token stash of 2 x 9 x 4 floats, restored, then a smaller
    query stash of 1 x 2 x 4 floats leaves the peak at the tokens'."""
    state, buffer = SparsityState(), StoreBuffer()
    tokens = Stream.dense(torch.zeros(2, 10, 4))
    keep_one = [[True] + [False] * 9] * 2
    active = buffer.split(tokens, routing_of(keep_one), torch.zeros(2, 10), state, "backbone")
    buffer.restore(active, state, "backbone")
    queries = Stream.dense(torch.zeros(1, 3, 4))
    buffer.split(queries, routing_of([[True, False, False]]), torch.zeros(1, 3), state, "decoder")
    assert state.peak_buffer_bytes == 2 * 9 * 4 * 4


def test_add_loss_accumulates_losses_of_one_name():
    state = SparsityState()
    state.add_loss("ratio", torch.tensor(1.5))
    state.add_loss("ratio", torch.tensor(2.0))
    state.add_loss("focal", torch.tensor(0.25))
    assert {k: float(v) for k, v in state.losses.items()} == {"ratio": 3.5, "focal": 0.25}


def test_a_merge_buffer_doubles_the_routers_keep_count_tolerance():
    """`ComposedStrategy.count_tolerance`: a router rounds by at most one item per routing
    group, and a merge buffer adds one representative per group on top, so the conformance
    kit's keep-count tolerance doubles with a merge buffer and stays the router's otherwise."""
    schedule = KeepSchedule(ExplicitSchedule({1: 0.5}), reactivate_at=None)
    windows = 9  # 2 x 2 windows over SPEC's 5 x 5 grid, the last row and column partial

    def tolerance(router: TopKRouter, buffer) -> int:
        strategy = ComposedStrategy(None, SPEC)
        strategy.policies["backbone"] = StreamPolicy(None, router, buffer, schedule)
        return strategy.count_tolerance("backbone")

    assert tolerance(WindowTopKRouter(), StoreBuffer()) == windows
    assert tolerance(WindowTopKRouter(), MergeBuffer()) == 2 * windows
    assert tolerance(TopKRouter(), MergeBuffer()) == 2
    assert tolerance(TopKRouter(), StoreBuffer()) == 1
