"""SparseViT end to end: the sparse path under real strategies against the plain dense path."""

import dataclasses

import pytest
import torch

from sparsekit.errors import UserError
from sparsekit.model.vit import SparseViT, ViTConfig
from sparsekit.sparsity import (
    KEY_POLICY,
    ComposedStrategy,
    DetectorSpec,
    DropBuffer,
    ExplicitSchedule,
    KeepSchedule,
    MergeBuffer,
    RandomRouter,
    SiteContext,
    SparsityState,
    StoreBuffer,
    Strategy,
    StrategyConfig,
    StreamPolicy,
    WindowTopKRouter,
)

SIZE = (96, 160)  # grid 6x10: windows of 4 leave partial windows at both edges
VIEWS = 3


def small_config(**overrides):
    base = dict(dim=32, depth=4, heads=2, window=4, global_layers=(1, 3), pos_grid=(6, 10))
    return ViTConfig(**{**base, **overrides})


def spec_for(model, size=SIZE):
    return DetectorSpec(
        **model.spec_fields(size), views=VIEWS, decoder_layers=1, decoder_dim=8, num_queries=4
    )


def run(model, images, strategy, seed=0):
    spec, g = strategy.spec, torch.Generator().manual_seed(seed)
    state = SparsityState()
    ctx = lambda i: SiteContext("backbone", i, spec, training=model.training, generator=g)  # noqa: E731
    return model(images, strategy, state, ctx), state


def thinning(spec, router, buffer, ratios, reactivate_at=None):
    strategy = ComposedStrategy(StrategyConfig(name="test"), spec)
    schedule = KeepSchedule(ExplicitSchedule(ratios), reactivate_at=reactivate_at)
    strategy.policies["backbone"] = StreamPolicy(None, router, buffer, schedule)
    return strategy


@pytest.mark.parametrize("rope", [False, True])
@pytest.mark.parametrize("stem", ["patch", "conv"])
def test_dense_strategy_gives_the_dense_path_result(rope, stem):
    torch.manual_seed(0)
    model = SparseViT(small_config(rope=rope, stem=stem)).eval()
    images = torch.randn(2 * VIEWS, 3, *SIZE)
    out, state = run(model, images, Strategy(StrategyConfig(), spec_for(model)))
    assert out.shape == (2 * VIEWS, 32, 6, 10)
    torch.testing.assert_close(out, model.forward_dense(images), rtol=1e-5, atol=1e-5)
    assert state.mean_fraction("backbone") == 1.0


@pytest.mark.parametrize("stem", ["patch", "conv"])
def test_the_residual_stream_is_token_major_through_every_block(stem):
    """Tokens `[B * V, N, C]` leave the stem token-major and every block keeps them so (a
    residual add keeps its first input's layout: a channel-major stream would make each
    block's norms and projections copy it first); the map handed to the pyramid is then
    channels-last, which its pooling runs fastest on."""
    torch.manual_seed(0)
    model = SparseViT(small_config(stem=stem)).eval()
    images = torch.randn(VIEWS, 3, *SIZE)
    x, _ = model.tokens(images)
    assert x.is_contiguous()
    outputs = []
    for block in model.blocks:
        block.register_forward_hook(lambda m, a, out: outputs.append(out))
    out, _ = run(model, images, Strategy(StrategyConfig(), spec_for(model)))
    assert len(outputs) == len(model.blocks)
    assert all(o.is_contiguous() for o in outputs)
    assert out.is_contiguous(memory_format=torch.channels_last)


def dense_after(model, images, blocks):
    """Token features `[B, N, C]` after the first `blocks` blocks, by the dense path."""
    x, grid = model.tokens(images)
    x = x.view(x.shape[0], *grid, -1)
    geometry = model.grid_geometry(x.shape[0], grid, x)
    for i in range(blocks):
        x = model.blocks[i].forward_grid(x, geometry, i in model.global_layers)
    return x.flatten(1, 2)


def test_dropped_tokens_keep_their_features_from_the_moment_they_left():
    torch.manual_seed(1)
    model = SparseViT(small_config()).eval()
    images = torch.randn(2 * VIEWS, 3, *SIZE)
    strategy = thinning(spec_for(model), RandomRouter(), DropBuffer(), {2: 0.5})
    out, state = run(model, images, strategy)
    out = out.flatten(2).transpose(1, 2)  # [B, N, C]
    at_drop = dense_after(model, images, 2)
    same = torch.isclose(out, at_drop, rtol=1e-5, atol=1e-5).all(-1)  # [B, N]
    assert (same.sum(1) == 30).all()  # exactly the 30 of 60 dropped positions are unchanged
    assert state.fractions["backbone.3"] == 0.5


def test_stored_tokens_return_and_the_output_is_complete():
    model = SparseViT(small_config()).eval()
    images = torch.randn(VIEWS, 3, *SIZE)
    strategy = thinning(spec_for(model), RandomRouter(), StoreBuffer(), {1: 0.5}, reactivate_at=3)
    out, state = run(model, images, strategy)
    assert out.shape == (VIEWS, 32, 6, 10) and torch.isfinite(out).all()
    assert [state.fractions[f"backbone.{i}"] for i in range(4)] == [1.0, 0.5, 0.5, 1.0]


def test_window_top_k_with_merged_representatives_runs_every_block():
    model = SparseViT(small_config(window=5, pos_grid=(6, 10))).eval()
    images = torch.randn(VIEWS, 3, *SIZE)
    strategy = thinning(spec_for(model), WindowTopKRouter(), MergeBuffer(), {0: 0.5, 2: 0.5})
    out, _ = run(model, images, strategy)
    assert out.shape == (VIEWS, 32, 6, 10) and torch.isfinite(out).all()


def test_gradients_flow_through_a_thinned_stream_to_every_parameter():
    model = SparseViT(small_config(drop_path=0.1)).train()
    images = torch.randn(2 * VIEWS, 3, *SIZE)
    strategy = thinning(spec_for(model), RandomRouter(), DropBuffer(), {1: 0.5, 3: 0.25})
    out, _ = run(model, images, strategy)
    out.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_position_table_is_interpolated_to_another_grid():
    model = SparseViT(small_config()).eval()
    images = torch.randn(2, 3, 64, 224)
    out = model.forward_dense(images)
    assert out.shape == (2, 32, 4, 14)
    spec = DetectorSpec(**model.spec_fields((64, 224)), views=2, decoder_layers=1,
                        decoder_dim=8, num_queries=4)  # fmt: skip
    sparse, _ = run(model, images, Strategy(StrategyConfig(), spec))
    torch.testing.assert_close(sparse, out, rtol=1e-5, atol=1e-5)


def test_image_size_off_the_patch_grid_is_a_user_error():
    model = SparseViT(small_config())
    with pytest.raises(UserError, match="100x160 is not a positive multiple of the patch size 16"):
        model.forward_dense(torch.randn(1, 3, 100, 160))
    with pytest.raises(UserError, match=r"\[B \* V, 3, H, W\]"):
        model.forward_dense(torch.randn(1, 1, 96, 160))


def test_spec_fields_describe_the_sites():
    model = SparseViT(small_config())
    assert model.spec_fields(SIZE) == {
        "backbone_layers": 4,
        "backbone_dim": 32,
        "global_layers": (1, 3),
        "window": 4,
        "grid": (6, 10),
    }


class MaskOneToken(Strategy):
    """Masks token 0 of every image out as an attention key from block 0 on (`KEY_POLICY`)."""

    def enter(self, stream, ctx, state):
        policy = torch.ones(stream.x.shape[:2])
        policy[:, 0] = 0.0
        return dataclasses.replace(stream, fields={**stream.fields, KEY_POLICY: policy})

    def finish(self, stream, ctx, state):
        fields = {k: v for k, v in stream.fields.items() if k != KEY_POLICY}
        return dataclasses.replace(stream, fields=fields)


def test_a_key_policy_field_reaches_every_block_s_attention():
    # A token masked out as a key in every block cannot influence any other token's output.
    torch.manual_seed(0)
    model = SparseViT(small_config(stem="patch")).eval()
    images = torch.randn(VIEWS, 3, *SIZE)
    strategy = MaskOneToken(StrategyConfig(name="test"), spec_for(model))
    out, _ = run(model, images, strategy)
    changed = images.clone()
    changed[:, :, :16, :16] += 1.0  # the pixels of token 0 (patch 16) only
    out2, _ = run(model, changed, strategy)
    others = torch.ones(out.shape[-2:], dtype=torch.bool)
    others[0, 0] = False
    assert not torch.allclose(out[..., 0, 0], out2[..., 0, 0])
    torch.testing.assert_close(out[..., others], out2[..., others], rtol=1e-5, atol=1e-5)
