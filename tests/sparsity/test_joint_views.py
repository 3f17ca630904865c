"""Joint token streams: a sample's camera images ranked together, attended image by image."""

from __future__ import annotations

import pytest
import torch

from sparsekit.model.attention import Attention, TokenGeometry
from sparsekit.model.rope import Rotary2D
from sparsekit.model.vit import grid_positions
from sparsekit.sparsity import (
    ComposedStrategy,
    ExplicitSchedule,
    KeepSchedule,
    MergeBuffer,
    Scores,
    SiteContext,
    SparsityState,
    StoreBuffer,
    Stream,
    StreamPolicy,
    TopKRouter,
)
from sparsekit.sparsity.stream import VIEW, join_views, split_views, view_rows
from sparsekit.testing.conformance import SPEC

GRID = (4, 6)
N = GRID[0] * GRID[1]


def per_image_stream(b: int, v: int, c: int = 8, seed: int = 0) -> Stream:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b * v, N, c, generator=g)
    pos = grid_positions(GRID).expand(b * v, -1, -1)
    return Stream.dense(x, {"pos": pos})


def test_join_puts_a_samples_views_side_by_side_and_split_undoes_it():
    stream = per_image_stream(2, 3)
    joint = join_views(stream, 3)
    assert joint.x.shape == (2, 3 * N, 8) and joint.total == 3 * N
    assert torch.equal(joint.x[1, N : 2 * N], stream.x[4])  # sample 1, view 1
    assert torch.equal(joint.index[1], torch.arange(3 * N))
    assert torch.equal(joint.fields[VIEW][0], torch.arange(3).repeat_interleave(N))
    assert torch.equal(joint.fields["pos"][0, N + 7], stream.fields["pos"][1, 7])
    assert join_views(joint, 3) is joint
    back = split_views(joint, 3)
    assert back.total == N and VIEW not in back.fields
    for got, want in ((back.x, stream.x), (back.index, stream.index)):
        assert torch.equal(got, want)
    assert torch.equal(back.fields["pos"], stream.fields["pos"])


def test_split_takes_each_view_in_stream_order_and_refuses_unequal_views():
    joint = join_views(per_image_stream(1, 2), 2)
    # The complete stream, its views interleaved: the split sorts by view, stably.
    order = torch.cat([torch.arange(N, 2 * N), torch.arange(N)]).view(1, -1)
    back = split_views(joint.gather(order), 2)
    assert torch.equal(back.index, torch.arange(N).expand(2, N))
    # Five tokens of view 0, three of view 1.
    part = joint.gather(torch.tensor([[0, 1, 2, 3, 4, N, N + 1, N + 2]]))
    with pytest.raises(
        ValueError, match=r"every view holds the same count; its views hold \[\[5, 3\]\]"
    ):
        split_views(part, 2)


def test_view_rows_lists_each_images_positions_then_padding():
    index = torch.tensor([[2, 5, N + 1, 0, 2 * N + 3], [N, N + 2, N + 4, 7, 8]])
    view = index // N
    rows = view_rows(index, view, N, 3)
    assert rows.tolist() == [
        [2, 5, 0],
        [1, -1, -1],
        [3, -1, -1],
        [7, 8, -1],
        [0, 2, 4],
        [-1, -1, -1],
    ]


def subset_attention(attn: Attention, stream: Stream, rows: list[torch.Tensor], window: int, rope):
    """Each image's kept tokens through `attn` alone (a stream of one row), per layer kind."""
    out = {}
    for is_global in (True, False):
        parts = []
        for r, keep in enumerate(rows):
            x = stream.x[r : r + 1, keep]
            pos = stream.fields["pos"][r : r + 1, keep]
            geometry = TokenGeometry(pos, GRID, window, rope, x.dtype)
            parts.append(attn(x, geometry, is_global)[0])
        out[is_global] = parts
    return out


@pytest.mark.parametrize("window", [3, 4])  # whole windows, partial ones
def test_attention_on_a_joint_stream_is_per_image_attention_of_its_images_tokens(window):
    """Views keeping 10, 3 and 17 tokens: windowed and global attention of the joint stream
    equal each image's attention over its own tokens alone (RoPE, padding and all)."""
    torch.manual_seed(0)
    b, v, c = 2, 3, 16
    attn = Attention(c, heads=2).eval()
    rope = Rotary2D(c // 2, 10000.0, 16)
    stream = per_image_stream(b, v, c)
    g = torch.Generator().manual_seed(1)
    sizes = [10, 3, 17, 5, 12, 13]  # per image; each sample keeps 30
    rows = [torch.sort(torch.randperm(N, generator=g)[:k]).values for k in sizes]
    joint = join_views(stream, v)
    keep = torch.stack([torch.cat([rows[s * v + i] + i * N for i in range(v)]) for s in range(b)])
    joint = joint.gather(keep)
    reference = subset_attention(attn, stream, rows, window, rope)
    with torch.no_grad():
        for is_global in (True, False):
            geometry = TokenGeometry(
                joint.fields["pos"], GRID, window, rope, joint.x.dtype, joint.fields[VIEW], v
            )
            got = attn(joint.x, geometry, is_global)
            want = torch.stack(
                [torch.cat(reference[is_global][s * v : (s + 1) * v]) for s in range(b)]
            )
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_a_complete_joint_stream_groups_its_images_without_a_copy():
    stream = join_views(per_image_stream(2, 3), 3)
    geometry = TokenGeometry(
        stream.fields["pos"], GRID, 3, None, stream.x.dtype, stream.fields[VIEW], 3
    )
    images = geometry.images
    assert images is not None and images.identity and images.mask is None
    assert (images.groups, images.slots) == (6, N)
    grouped = images.group(stream.x)
    assert grouped.data_ptr() == stream.x.data_ptr()
    assert torch.equal(grouped, stream.x.reshape(6, N, -1))


class Column:
    """Scores every token by its column: the rightmost columns of every image win."""

    def __call__(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        return Scores(score=stream.fields["pos"][..., 1].float() + stream.index.float() / 1e3)


def joint_strategy(buffer=None) -> ComposedStrategy:
    strategy = ComposedStrategy(None, SPEC)
    schedule = KeepSchedule(ExplicitSchedule({1: 0.4}), reactivate_at=SPEC.backbone_layers - 1)
    strategy.policies["backbone"] = StreamPolicy(
        Column(), TopKRouter(), buffer or StoreBuffer(), schedule, joint_views=True
    )
    return strategy


def test_a_joint_policy_ranks_a_samples_views_together_and_finishes_per_image():
    """Tokens of view 1 score higher (larger index), so it keeps more of column 7.
    `finish` hands back every token of every image in order, and the token recall reads the
    joint sites' rows as a sample's images side by side."""
    grid_tokens = SPEC.grid[0] * SPEC.grid[1]
    x = torch.randn(SPEC.views, grid_tokens, SPEC.backbone_dim)
    stream = Stream.dense(x, {"pos": grid_positions(SPEC.grid).expand(SPEC.views, -1, -1)})
    strategy, state = joint_strategy(), SparsityState()
    out = stream
    for layer in range(SPEC.backbone_layers):
        ctx = SiteContext("backbone", layer, SPEC)
        out = strategy.exit(strategy.enter(out, ctx, state), ctx, state)
        if layer == 1:
            assert out.x.shape[0] == 1 and out.total == SPEC.views * grid_tokens
            # 76 of 192: columns 8-11 of both images, then column 7 of view 1 (its higher
            # indices break the ties) and half of view 0's.
            assert out.count == 76
            per_view = torch.bincount(out.fields[VIEW][0], minlength=SPEC.views)
            assert per_view.tolist() == [36, 40]
    out = strategy.finish(out, ctx, state)
    assert torch.equal(out.x, x) and torch.equal(out.index, stream.index)
    marked = torch.zeros(SPEC.views, grid_tokens, dtype=torch.bool)
    marked[:, -1] = True  # the last token of each image: its rightmost column
    recall = state.kept_of("backbone", marked)
    assert recall["backbone.0"] == (SPEC.views, SPEC.views)
    assert recall["backbone.1"] == (SPEC.views, SPEC.views)


def test_a_merge_buffer_cannot_rank_views_jointly():
    with pytest.raises(
        ValueError,
        match="a merge buffer cannot rank views jointly .* use a StoreBuffer or a DropBuffer",
    ):
        joint_strategy(MergeBuffer())


def test_stochastic_depth_drops_a_joint_streams_residuals_image_by_image():
    """The draws of the per-image path (one per image, in image order), each applied to the
    tokens of its image, so a sample's images do not lose a block together."""
    from sparsekit.model.vit import drop_path

    view = torch.tensor([[0, 0, 1, 1, 2, 2, 2], [0, 1, 1, 1, 1, 2, 2]])
    torch.manual_seed(0)
    per_image = drop_path(torch.ones(6, 1, 1), 0.5, True).flatten()  # 0 or 2 per image
    assert set(per_image.tolist()) == {0.0, 2.0}
    torch.manual_seed(0)
    got = drop_path(torch.ones(2, 7, 3), 0.5, True, view, 3)
    for b in range(2):
        for i in range(7):
            assert got[b, i].tolist() == [float(per_image[b * 3 + view[b, i]])] * 3
