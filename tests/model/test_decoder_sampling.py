"""The decoder's cross-attention: projection into cameras, table sampling, and the layer stack."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from rig import forward_camera

from sparsekit.model.config import DecoderConfig
from sparsekit.model.decoder import Decoder, MemoryKeys
from sparsekit.model.deformable import (
    MultiViewDeformableAttention,
    feature_table,
    mosaic,
    mosaic_grid,
    project_points,
    sampling_maps,
    weighted_sample,
)
from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    ExplicitSchedule,
    KeepSchedule,
    SiteContext,
    SparsityState,
    StoreBuffer,
    Strategy,
    StrategyConfig,
    Stream,
    StreamPolicy,
    TopKRouter,
)

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def test_point_on_the_optical_axis_projects_to_the_image_centre() -> None:
    cams = forward_camera()
    grid, valid = project_points(torch.tensor([[[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]]]), cams)
    assert torch.allclose(grid[0, 0, 0], torch.zeros(2), atol=1e-6)
    assert valid[0, 0].tolist() == [True, False]  # the second point is behind the camera


def test_point_one_metre_left_at_ten_metres_lands_focal_over_ten_pixels_left() -> None:
    cams = forward_camera(h=32, w=64)
    grid, valid = project_points(torch.tensor([[[10.0, 1.0, 0.0]]]), cams)
    u = (grid[0, 0, 0, 0] + 1) / 2 * 64 - 0.5  # back to OpenCV pixel coordinates
    assert valid.all()
    assert math.isclose(float(u), 31.5 - 3.2, abs_tol=1e-4)


def table_sample(features, views, heads, grid, view, weights):
    """Weighted bilinear samples `[B, Q, C]` through the table: grid `[B, Q, K, 2]`, view ids
    `[B, Q, K]`, weights `[B, Q, heads, K, L]`."""
    b = grid.shape[0]
    item = torch.arange(b).view(b, 1, 1) * views
    table = feature_table(features, heads)
    return weighted_sample(table, grid, item + view, weights.transpose(-1, -2))


def per_view_sample(features, views, heads, grid, view, weights):
    """The same sum the plain way: `grid_sample` of each view and level, then weighted."""
    b, q, k, _ = grid.shape
    c = features[0].shape[1]
    out = torch.zeros(b, q, heads, c // heads, dtype=grid.dtype)
    for lvl, f in enumerate(features):
        maps = f.view(b, views, heads, c // heads, *f.shape[-2:])
        for i in range(b):
            for v in range(views):
                here = view[i] == v  # [Q, K]
                g = torch.where(here[..., None], grid[i], torch.full_like(grid[i], -3.0))
                s = F.grid_sample(
                    maps[i, v].reshape(1, c, *f.shape[-2:]),
                    g.view(1, q * k, 1, 2),
                    mode="bilinear",
                    padding_mode="zeros",
                    align_corners=False,
                ).view(heads, c // heads, q, k)
                w = weights[i, :, :, :, lvl] * here[:, None]  # [Q, heads, K]
                out[i] = out[i] + torch.einsum("hcqk,qhk->qhc", s, w)
    return out.reshape(b, q, c)


def test_table_sampling_equals_grid_sample_per_view_with_zeros_padding() -> None:
    torch.manual_seed(0)
    b, views, heads, c, q, k = 2, 3, 2, 6, 9, 5
    features = [torch.randn(b * views, c, 6, 7), torch.randn(b * views, c, 3, 4)]
    grid = torch.rand(b, q, k, 2) * 2.4 - 1.2  # some samples off the map, some at its edges
    grid[0, 0, 0] = torch.tensor([-0.999, -0.999])
    grid[0, 0, 1] = torch.tensor([0.999, 0.999])
    view = torch.randint(0, views, (b, q, k))
    weights = torch.rand(b, q, heads, k, 2)
    expected = per_view_sample(features, views, heads, grid, view, weights)
    assert torch.allclose(
        table_sample(features, views, heads, grid, view, weights), expected, atol=1e-5
    )


def test_table_sampling_has_grid_samples_gradients() -> None:
    torch.manual_seed(1)
    b, views, heads, c, q, k = 1, 2, 2, 4, 5, 3
    features = [torch.randn(b * views, c, 5, 6, dtype=torch.float64, requires_grad=True)]
    grid = (torch.rand(b, q, k, 2, dtype=torch.float64) * 1.8 - 0.9).requires_grad_()
    view = torch.randint(0, views, (b, q, k))
    weights = torch.rand(b, q, heads, k, 1, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(b, q, c, dtype=torch.float64)
    inputs = [*features, grid, weights]
    mine = torch.autograd.grad(
        (table_sample(features, views, heads, grid, view, weights) * upstream).sum(), inputs
    )
    plain = torch.autograd.grad(
        (per_view_sample(features, views, heads, grid, view, weights) * upstream).sum(), inputs
    )
    for a, e in zip(mine, plain, strict=True):
        assert torch.allclose(a, e, atol=1e-10)


def test_mosaic_sampling_equals_sampling_each_view_with_zeros_padding() -> None:
    torch.manual_seed(0)
    views, c, h, w = 3, 5, 6, 7
    maps = torch.randn(views, c, h, w)
    # Include points just inside the edges, where bilinear sampling reaches the padding.
    grid = torch.rand(1, views, 40, 2) * 2 - 1
    grid[0, :, 0] = torch.tensor([-0.999, -0.999])
    grid[0, :, 1] = torch.tensor([0.999, 0.999])
    per_view = F.grid_sample(maps, grid[0].unsqueeze(2), align_corners=False)  # [V, C, 40, 1]
    view = torch.arange(views).view(1, views, 1).expand(1, views, 40)
    g = mosaic_grid(grid, view, w, views).view(1, views * 40, 1, 2)
    joint = F.grid_sample(mosaic(maps, views), g, align_corners=False).view(c, views, 40)
    assert torch.allclose(joint.permute(1, 0, 2), per_view[..., 0], atol=1e-5)


def test_the_table_and_the_mosaics_give_the_layer_the_same_context_and_gradients() -> None:
    torch.manual_seed(2)
    attn = MultiViewDeformableAttention(16, 8, 2, 2, 2, 4, offset_scale=2.0, view_slots=2)
    torch.nn.init.normal_(attn.weights.weight, std=0.5)
    cams = forward_camera(views=2, h=32, w=64)
    features = [torch.randn(2, 8, 8, 16, requires_grad=True), torch.randn(2, 8, 4, 8)]
    query = torch.randn(1, 12, 16)
    ref = torch.rand(1, 12, 3) * torch.tensor([20.0, 8.0, 2.0]) + torch.tensor([4.0, -4.0, -1.0])
    with torch.no_grad():
        table = sampling_maps(features, 2, 2)
    mosaics = sampling_maps(features, 2, 2)
    assert not isinstance(mosaics, type(table))
    a, b = attn(query, ref, table, cams), attn(query, ref, mosaics, cams)
    assert torch.allclose(a, b, atol=1e-5)
    upstream = torch.randn_like(a)
    ga = torch.autograd.grad((a * upstream).sum(), [attn.weights.weight, attn.offsets.weight])
    gb = torch.autograd.grad((b * upstream).sum(), [attn.weights.weight, attn.offsets.weight])
    for x, y in zip(ga, gb, strict=True):
        assert torch.allclose(x, y, atol=1e-4)


def test_attention_weights_are_laid_out_heads_views_levels_points() -> None:
    """A logit of `weights` at (head, view, level, point) weighs that point's sample of that
    level in that view for that head: with every other logit far below, each head's context
    is exactly that one bilinear sample (the layout checkpoints are stored in)."""
    torch.manual_seed(3)
    heads, views, levels, points, c = 2, 3, 2, 2, 8
    attn = MultiViewDeformableAttention(c, c, heads, views, levels, points, view_slots=2)
    cams = forward_camera(views=views, h=32, w=64)  # identical views: slots are views 0 and 1
    with torch.no_grad():
        attn.offsets.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0, 1.3, -0.4]))
        chosen = {0: (1, 1, 1), 1: (0, 0, 0)}  # head -> (view, level, point)
        bias = torch.full((heads, views, levels, points), -1e4)
        for head, (view, level, point) in chosen.items():
            bias[head, view, level, point] = 0.0
        attn.weights.bias.copy_(bias.flatten())
        attn.output_proj.weight.copy_(torch.eye(c))
        attn.output_proj.bias.zero_()
    features = [torch.randn(views, c, 8, 16), torch.randn(views, c, 4, 8)]
    ref = torch.tensor([[[12.0, 0.5, 0.3]]])
    query = torch.zeros(1, 1, c)
    expected = torch.zeros(c)
    for head, (view, level, point) in chosen.items():
        grid, _ = project_points(ref + attn.offsets.bias.view(points, 3)[point], cams)
        sample = F.grid_sample(
            features[level][view : view + 1], grid[:, view].view(1, 1, 1, 2), align_corners=False
        ).flatten()
        part = slice(head * c // heads, (head + 1) * c // heads)
        expected[part] = sample[part]
    with torch.no_grad():
        by_table = attn(query, ref, sampling_maps(features, views, heads), cams)
    by_mosaic = attn(query, ref, sampling_maps(features, views, heads), cams)
    assert torch.allclose(by_table[0, 0], expected, atol=1e-5)
    assert torch.allclose(by_mosaic[0, 0], expected, atol=1e-5)


def test_recorded_taps_carry_each_samples_view_position_and_weight() -> None:
    """With each head's weight on one (view, level, point), a query's taps put half its weight
    (heads average) on each of the two samples, where those points project; a query behind
    the cameras has no weight anywhere."""
    torch.manual_seed(3)
    heads, views, levels, points, c = 2, 3, 2, 2, 8
    attn = MultiViewDeformableAttention(c, c, heads, views, levels, points, view_slots=2)
    cams = forward_camera(views=views, h=32, w=64)
    with torch.no_grad():
        attn.offsets.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0, 1.3, -0.4]))
        bias = torch.full((heads, views, levels, points), -1e4)
        bias[0, 1, 1, 1] = bias[1, 0, 0, 0] = 0.0
        attn.weights.bias.copy_(bias.flatten())
    features = [torch.randn(views, c, 8, 16), torch.randn(views, c, 4, 8)]
    ref = torch.tensor([[[12.0, 0.5, 0.3], [-20.0, 0.0, 0.0]]])
    record: list = []
    with torch.no_grad():
        attn(torch.zeros(1, 2, c), ref, sampling_maps(features, views, heads), cams, record)
    (taps,) = record
    assert taps.view.shape == taps.weight.shape == (1, 2, points * 2)
    assert torch.equal(taps.weight[0, 1], torch.zeros(points * 2))
    carried = {(int(v), tuple(uv.tolist())): float(w)
               for v, uv, w in zip(taps.view[0, 0], taps.uv[0, 0], taps.weight[0, 0], strict=True)
               if w > 1e-6}  # fmt: skip
    expected = {}
    for view, point in ((1, 1), (0, 0)):
        grid, _ = project_points(ref[:, :1] + attn.offsets.bias.view(points, 3)[point], cams)
        expected[(view, tuple(grid[0, view, 0].tolist()))] = 0.5
    assert carried.keys() == expected.keys()
    assert all(abs(carried[k] - 0.5) < 1e-6 for k in expected)


def test_queries_seen_by_no_camera_get_no_image_context() -> None:
    torch.manual_seed(0)
    attn = MultiViewDeformableAttention(16, 8, 2, 1, 1, 4, offset_scale=0.5)
    cams = forward_camera()
    table = feature_table([torch.randn(1, 8, 4, 8)], 2)
    behind = torch.tensor([[[-20.0, 0.0, 0.0]]])
    out = attn(torch.randn(1, 1, 16), behind, table, cams)
    assert torch.allclose(out[0, 0], attn.output_proj.bias)


def test_context_depends_on_the_features_at_the_projected_point() -> None:
    torch.manual_seed(0)
    attn = MultiViewDeformableAttention(16, 8, 2, 1, 1, 1, offset_scale=0.0)
    cams = forward_camera(h=32, w=64)
    # A single point on the optical axis samples the map's centre only.
    level = torch.zeros(1, 8, 32, 64)
    level[..., 15:17, 31:33] = 1.0
    table = feature_table([level], 2)
    out = attn(torch.zeros(1, 1, 16), torch.tensor([[[10.0, 0.0, 0.0]]]), table, cams)
    expected = attn.output_proj(torch.ones(8))
    assert torch.allclose(out[0, 0], expected, atol=1e-5)


def tiny_decoder(layers: int = 3) -> Decoder:
    cfg = DecoderConfig(dim=32, layers=layers, heads=2, ffn_dim=64, dropout=0.0,
                        num_init_queries=12, num_propagated=4)  # fmt: skip
    return Decoder(cfg, feature_dim=16, views=2, levels=2, num_classes=10, pc_range=PC_RANGE)


def spec(layers: int = 3) -> DetectorSpec:
    return DetectorSpec(2, 16, (1,), 2, (2, 4), 2, layers, 32, 16)


def run(decoder: Decoder, strategy: Strategy, memory: MemoryKeys | None = None):
    torch.manual_seed(1)
    cams = forward_camera(views=2)
    features = [torch.randn(2, 16, 8, 16), torch.randn(2, 16, 4, 8)]
    ref = torch.rand(1, 16, 3) * torch.tensor([30.0, 10.0, 2.0]) + torch.tensor([5.0, -5.0, -1.0])
    queries = Stream.dense(torch.randn(1, 16, 32), {"ref": ref})
    seen: list[SiteContext] = []

    def site(i: int, stream: Stream) -> SiteContext:
        ctx = SiteContext("decoder", i, spec(len(decoder.layers)), queries=stream)
        seen.append(ctx)
        return ctx

    state = SparsityState()
    outputs, final, _ = decoder(queries, memory, features, cams, strategy, state, site)
    return outputs, final, seen, state


def test_every_layer_predicts_for_every_query_and_refines_detached_references() -> None:
    decoder = tiny_decoder()
    outputs, final, seen, _ = run(decoder, Strategy(StrategyConfig(), spec()))
    assert [ctx.name for ctx in seen] == ["decoder.0", "decoder.1", "decoder.2"]
    assert [o.logits.shape for o in outputs] == [torch.Size([1, 16, 10])] * 3
    assert final.count == 16
    assert torch.equal(final.fields["boxes"], outputs[-1].boxes)
    assert torch.equal(final.fields["ref"], outputs[-1].boxes[..., :3])
    assert not final.fields["ref"].requires_grad
    assert final.fields["context"].shape == (1, 16, 32)


def test_memory_keys_change_the_queries_and_masked_slots_do_not() -> None:
    decoder = tiny_decoder(layers=1)
    dense = Strategy(StrategyConfig(), spec(1))
    torch.manual_seed(3)
    mem = MemoryKeys(
        torch.randn(1, 5, 32), torch.randn(1, 5, 32), torch.ones(1, 5, dtype=torch.bool)
    )
    _, with_memory, _, _ = run(decoder, dense, mem)
    _, without, _, _ = run(decoder, dense, None)
    masked = MemoryKeys(mem.x, mem.pos, torch.zeros(1, 5, dtype=torch.bool))
    masked.valid[0, 0] = True  # a real entry keeps attention well defined
    only_first = MemoryKeys(mem.x[:, :1], mem.pos[:, :1], mem.valid[:, :1])
    _, a, _, _ = run(decoder, dense, masked)
    _, b, _, _ = run(decoder, dense, only_first)
    assert not torch.allclose(with_memory.x, without.x)
    assert torch.allclose(a.x, b.x, atol=1e-5)


def test_stored_queries_come_back_complete_with_their_last_prediction() -> None:
    decoder = tiny_decoder()
    strategy = ComposedStrategy(StrategyConfig(), spec())
    strategy.policies["decoder"] = StreamPolicy(
        None, TopKRouter(), StoreBuffer(),
        KeepSchedule(ExplicitSchedule({1: 0.5}), reactivate_at=2),
    )  # fmt: skip
    outputs, final, _, state = run(decoder, strategy)
    assert [o.index.shape[1] for o in outputs] == [16, 8, 16]
    assert final.count == 16
    assert torch.equal(final.index[0], torch.arange(16))
    assert state.fractions == {"decoder.0": 1.0, "decoder.1": 0.5, "decoder.2": 1.0}


class TapsReader(ComposedStrategy):
    """Thins the queries to half at layer 1 and keeps what each decoder site's exit gets."""

    def __init__(self, wants: bool) -> None:
        super().__init__(StrategyConfig(), spec())
        self.wants_attention = wants
        self.policies["decoder"] = StreamPolicy(
            None, TopKRouter(), StoreBuffer(),
            KeepSchedule(ExplicitSchedule({1: 0.5}), reactivate_at=2),
        )  # fmt: skip
        self.seen: list = []

    def exit(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        self.seen.append((stream.count, ctx.attention))
        return super().exit(stream, ctx, state)


def test_the_decoder_hands_its_taps_to_exit_in_training_when_asked() -> None:
    decoder = tiny_decoder()
    asks, ignores = TapsReader(wants=True), TapsReader(wants=False)
    run(decoder.train(), asks)
    run(decoder.train(), ignores)
    assert [n for n, _ in asks.seen] == [16, 8, 16]
    for n, taps in asks.seen:
        assert taps.weight.shape == (1, n, decoder.cfg.points * 2)
        total = taps.weight.sum(-1)  # 1 for a query some camera sees, 0 for one none sees
        assert bool((((total - 1).abs() < 1e-5) | (total == 0)).all())
        assert int((total > 0).sum()) > n // 2
    assert all(taps is None for _, taps in ignores.seen)
    asks.seen.clear()
    run(decoder.eval(), asks)
    assert all(taps is None for _, taps in asks.seen)


def test_denoising_queries_never_leak_into_the_matching_queries() -> None:
    decoder = tiny_decoder(layers=2)
    dense = Strategy(StrategyConfig(), spec(2))
    torch.manual_seed(1)
    cams = forward_camera(views=2)
    features = [torch.randn(2, 16, 8, 16), torch.randn(2, 16, 4, 8)]
    ref = torch.rand(1, 16, 3) * 10 + torch.tensor([5.0, -5.0, -1.0])
    queries = Stream.dense(torch.randn(1, 16, 32), {"ref": ref})
    extra = Stream.dense(torch.randn(1, 6, 32), {"ref": ref[:, :6] + 0.5})
    groups = torch.arange(6) // 3
    mask = groups[:, None] != groups[None, :]

    def site(i: int, stream: Stream) -> SiteContext:
        return SiteContext("decoder", i, spec(2), queries=stream)

    _, final, _ = decoder(queries, None, features, cams, dense, SparsityState(), site)
    _, final_dn, extra_out = decoder(
        queries, None, features, cams, dense, SparsityState(), site, extra, mask
    )
    assert torch.allclose(final.x, final_dn.x, atol=1e-5)
    assert [o.logits.shape[1] for o in extra_out] == [6, 6]
    # The second group cannot see the first: changing group 0 leaves group 1 alone.
    moved = Stream.dense(extra.x.clone(), {"ref": extra.fields["ref"]})
    moved.x[:, :3] += 1.0
    _, _, moved_out = decoder(
        queries, None, features, cams, dense, SparsityState(), site, moved, mask
    )
    assert torch.allclose(moved_out[-1].logits[:, 3:], extra_out[-1].logits[:, 3:], atol=1e-5)
    assert not torch.allclose(moved_out[-1].logits[:, :3], extra_out[-1].logits[:, :3])


def test_projection_is_float32_under_a_bfloat16_autocast():
    """Before: bfloat16 pixel coordinates, 2-4 px apart across a mosaic of six views, so
    training sampled features up to 5 cells off where evaluation (float32) sampled."""
    from sparsekit.model.deformable import pixel_coordinates

    cams = forward_camera(views=2, h=320, w=800, focal=400.0)
    points = torch.tensor([[[30.0, 7.3, 0.4], [12.5, -3.1, 1.2], [55.0, 20.0, -0.5]]])
    want = pixel_coordinates(points, cams.intrinsics, cams.extrinsics)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = pixel_coordinates(points, cams.intrinsics, cams.extrinsics)
    assert got[0].dtype == torch.float32
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
