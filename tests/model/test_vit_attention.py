"""Windowed and global attention on sparse streams equals brute-force masked attention."""

import math

import pytest
import torch

from sparsekit.model.attention import Attention, GridGeometry, TokenGeometry, WindowLayout
from sparsekit.model.rope import Rotary2D
from sparsekit.model.vit import grid_positions
from sparsekit.sparsity.routers import WindowTopKRouter, top_k_split
from sparsekit.sparsity.site import DetectorSpec, SiteContext
from sparsekit.sparsity.stream import Stream, gather_rows

DIM, HEADS = 32, 2


def brute_rope(x, pos, span, ref_grid=16, theta=10000.0):
    """RoPE by complex multiplication: channel pairs of the first half turn by the row, then col."""
    head_dim = x.shape[-1]
    bands = head_dim // 4
    freqs = theta ** (-torch.arange(bands, dtype=torch.float64) / bands)
    scale = ref_grid / span
    angles = torch.cat([pos[..., 0:1] * scale * freqs, pos[..., 1:2] * scale * freqs], -1)
    z = torch.view_as_complex(x.double().reshape(*x.shape[:-1], -1, 2).contiguous())
    return torch.view_as_real(z * torch.polar(torch.ones_like(angles), angles)).flatten(-2)


def brute_attention(attn, x, pos, allowed, rope_span):
    """Attention of every token over the tokens `allowed[b, i, j]` lets it see, in float64."""
    b, n, c = x.shape
    qkv = torch.nn.functional.linear(x.double(), attn.qkv.weight.double(), attn.qkv.bias.double())
    q, k, v = qkv.view(b, n, 3, HEADS, c // HEADS).unbind(2)  # [B, N, heads, d]
    if rope_span is not None:
        p = pos.double().unsqueeze(2)
        q, k = brute_rope(q, p, rope_span), brute_rope(k, p, rope_span)
    logits = torch.einsum("bihd,bjhd->bhij", q, k) / math.sqrt(c // HEADS)
    logits = logits.masked_fill(~allowed.unsqueeze(1), float("-inf"))
    out = torch.einsum("bhij,bjhd->bihd", logits.softmax(-1), v).reshape(b, n, c)
    return torch.nn.functional.linear(out, attn.proj.weight.double(), attn.proj.bias.double())


def random_subset(b, grid, keep, seed):
    """Kept grid positions `[B, K, 2]` (a different random subset per image), in raster order."""
    g = torch.Generator().manual_seed(seed)
    n = grid[0] * grid[1]
    kept, _ = top_k_split(torch.rand(b, n, generator=g), keep)
    return gather_rows(grid_positions(grid).expand(b, n, 2), kept)


def same_window(pos, window):
    win = torch.div(pos, window, rounding_mode="floor")
    return (win.unsqueeze(2) == win.unsqueeze(1)).all(-1)  # [B, N, N]


@pytest.mark.parametrize("rope", [False, True])
@pytest.mark.parametrize("is_global", [False, True])
@pytest.mark.parametrize("keep", [70, 23])
def test_attention_on_kept_subset_equals_brute_force_masked_attention(rope, is_global, keep):
    torch.manual_seed(0)
    grid, window, b = (7, 10), 4, 3  # partial windows at the bottom and right edges
    attn = Attention(DIM, HEADS).double()
    pos = random_subset(b, grid, keep, seed=keep)
    x = torch.randn(b, keep, DIM, dtype=torch.float64)
    rotary = Rotary2D(DIM // HEADS) if rope else None
    geometry = TokenGeometry(pos, grid, window, rotary, torch.float64)
    out = attn(x, geometry, is_global)
    allowed = torch.ones(b, keep, keep, dtype=torch.bool) if is_global else same_window(pos, window)
    span = None if not rope else (max(grid) if is_global else window)
    ref = brute_attention(attn, x, pos, allowed, span)
    torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("rope", [False, True])
@pytest.mark.parametrize("window", [None, 4, 5])
def test_dense_grid_path_equals_sparse_path_on_the_full_grid(rope, window):
    torch.manual_seed(1)
    grid, b = (8, 10), 2
    attn = Attention(DIM, HEADS)
    x = torch.randn(b, *grid, DIM)
    rotary = Rotary2D(DIM // HEADS) if rope else None
    dense_geometry = GridGeometry(b, grid, window or 4, rotary, x.dtype, x.device)
    dense = attn.forward_grid(x, dense_geometry, is_global=window is None)
    pos = grid_positions(grid).expand(b, -1, -1)
    geometry = TokenGeometry(pos, grid, window or 4, rotary, x.dtype)
    sparse = attn(x.view(b, -1, DIM), geometry, is_global=window is None)
    torch.testing.assert_close(sparse, dense.view(b, -1, DIM), rtol=1e-5, atol=1e-5)


def test_full_windows_group_without_mask_and_partial_windows_are_masked():
    pos = grid_positions((8, 12)).expand(2, -1, -1)
    full = WindowLayout.build(pos, (8, 12), 4)
    assert full.mask is None and (full.groups, full.slots) == (12, 16)
    assert full.padding_fraction == 0.0
    partial = WindowLayout.build(grid_positions((6, 10)).expand(2, -1, -1), (6, 10), 4)
    assert partial.mask is not None and (partial.groups, partial.slots) == (12, 16)
    assert partial.mask.sum().item() == 2 * 60


@pytest.mark.parametrize("rope", [False, True])
def test_rectangular_window_top_k_subset_equals_brute_force(rope):
    torch.manual_seed(2)
    grid, window, b = (8, 12), 4, 2
    spec = DetectorSpec(4, DIM, (), window, grid, 1, 1, 8, 4)
    full = Stream.dense(torch.zeros(b, 96, 1), {"pos": grid_positions(grid).expand(b, -1, -1)})
    ctx = SiteContext("backbone", 0, spec)
    pos = full.gather(WindowTopKRouter().route(torch.randn(b, 96), 36, full, ctx).keep).fields[
        "pos"
    ]
    attn = Attention(DIM, HEADS).double()
    x = torch.randn(b, pos.shape[1], DIM, dtype=torch.float64)
    rotary = Rotary2D(DIM // HEADS) if rope else None
    geometry = TokenGeometry(pos, grid, window, rotary, torch.float64)
    assert geometry.windows.mask is None
    ref = brute_attention(attn, x, pos, same_window(pos, window), window if rope else None)
    torch.testing.assert_close(attn(x, geometry, is_global=False), ref, rtol=1e-9, atol=1e-9)


def test_window_top_k_streams_take_the_rectangular_path():
    grid, window = (8, 12), 4
    spec = DetectorSpec(4, DIM, (), window, grid, 1, 1, 8, 4)
    stream = Stream.dense(torch.randn(3, 96, DIM), {"pos": grid_positions(grid).expand(3, -1, -1)})
    routing = WindowTopKRouter().route(
        torch.randn(3, 96), 48, stream, SiteContext("backbone", 0, spec)
    )
    layout = WindowLayout.build(stream.gather(routing.keep).fields["pos"], grid, window)
    assert layout.mask is None and layout.slots == 8


def test_group_then_ungroup_returns_every_token():
    pos = random_subset(2, (7, 9), 30, seed=3)
    layout = WindowLayout.build(pos, (7, 9), 4)
    x = torch.randn(2, 30, 5)
    assert torch.equal(layout.ungroup(layout.group(x)), x)
    assert 0.0 < layout.padding_fraction < 1.0


def test_gradients_reach_every_kept_token_and_weight():
    attn = Attention(DIM, HEADS)
    pos = random_subset(2, (8, 8), 20, seed=4)
    x = torch.randn(2, 20, DIM, requires_grad=True)
    geometry = TokenGeometry(pos, (8, 8), 4, Rotary2D(DIM // HEADS), x.dtype)
    attn(x, geometry, is_global=False).square().sum().backward()
    assert torch.isfinite(x.grad).all() and (x.grad.abs().sum(-1) > 0).all()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in attn.parameters())


@pytest.mark.parametrize("is_global", [False, True])
def test_gradients_equal_those_of_brute_force_attention(is_global):
    torch.manual_seed(5)
    grid, window, b, keep = (7, 10), 4, 2, 31
    attn = Attention(DIM, HEADS).double()
    pos = random_subset(b, grid, keep, seed=6)
    rotary = Rotary2D(DIM // HEADS)
    geometry = TokenGeometry(pos, grid, window, rotary, torch.float64)
    x = torch.randn(b, keep, DIM, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(attn(x, geometry, is_global).square().sum(), x)
    allowed = torch.ones(b, keep, keep, dtype=torch.bool) if is_global else same_window(pos, window)
    span = max(grid) if is_global else window
    ref = brute_attention(attn, x, pos, allowed, span)
    (ref_grad,) = torch.autograd.grad(ref.square().sum(), x)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("is_global", [False, True])
def test_key_policy_masks_dropped_keys_and_every_token_still_sees_itself(is_global):
    # DynamicViT's softmax_with_policy with a hard 0/1 policy is attention over the kept keys
    # plus the query's own token (up to its epsilon of 1e-6).
    torch.manual_seed(7)
    grid, window, b, keep = (7, 10), 4, 2, 40  # partial windows: padding and policy together
    attn = Attention(DIM, HEADS).double()
    pos = random_subset(b, grid, keep, seed=8)
    x = torch.randn(b, keep, DIM, dtype=torch.float64)
    policy = (torch.rand(b, keep, generator=torch.Generator().manual_seed(9)) < 0.5).double()
    geometry = TokenGeometry(pos, grid, window, Rotary2D(DIM // HEADS), torch.float64)
    out = attn(x, geometry, is_global, key_policy=policy)
    allowed = torch.ones(b, keep, keep, dtype=torch.bool) if is_global else same_window(pos, window)
    allowed = allowed & (policy.bool().unsqueeze(1) | torch.eye(keep, dtype=torch.bool))
    ref = brute_attention(attn, x, pos, allowed, max(grid) if is_global else window)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
    ones = attn(x, geometry, is_global, key_policy=torch.ones(b, keep, dtype=torch.float64))
    torch.testing.assert_close(ones, attn(x, geometry, is_global), rtol=1e-5, atol=1e-5)


def test_key_policy_gradient_reaches_the_dropped_keys():
    # The predictor learns what a dropped key was worth: d(out)/d(policy_j) is not zero there.
    attn = Attention(DIM, HEADS)
    pos = grid_positions((4, 4)).expand(1, -1, -1)
    geometry = TokenGeometry(pos, (4, 4), 4, None, torch.float32)
    x = torch.randn(1, 16, DIM)
    policy = torch.tensor([[1.0, 0.0] * 8], requires_grad=True)
    (grad,) = torch.autograd.grad(attn(x, geometry, True, key_policy=policy).square().sum(), policy)
    assert torch.isfinite(grad).all() and (grad[0, 1::2].abs() > 0).all()
