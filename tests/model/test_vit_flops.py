"""The FLOP counter sees the CPU attention kernel, forward and backward, as counted by hand."""

import torch
import torch.nn.functional as F

from sparsekit.model.attention import Attention, TokenGeometry
from sparsekit.model.flops import count_flops
from sparsekit.model.vit import grid_positions


def test_one_attention_call_counts_its_two_matrix_products():
    b, h, sq, sk, d = 2, 3, 17, 23, 8
    q, k, v = torch.randn(b, h, sq, d), torch.randn(b, h, sk, d), torch.randn(b, h, sk, d)
    mask = torch.rand(b, 1, 1, sk) > 0.3
    mask[..., 0] = True
    flops = count_flops(lambda: F.scaled_dot_product_attention(q, k, v, attn_mask=mask))
    # q @ k^T and softmax @ v, 2 FLOPs (multiply, add) per multiply-accumulate.
    assert flops == 2 * (2 * b * h * sq * sk * d)


def test_attention_backward_counts_five_more_products():
    b, h, n, d = 1, 2, 16, 8
    q, k, v = (torch.randn(b, h, n, d, requires_grad=True) for _ in range(3))
    flops = count_flops(lambda: F.scaled_dot_product_attention(q, k, v).sum().backward())
    per_product = 2 * b * h * n * n * d
    # 2 forward (q k^T, p v); 5 backward: the flash kernel recomputes q k^T, then dp, dv, dq, dk.
    assert flops == 7 * per_product


def test_windowed_attention_module_matches_a_hand_count():
    dim, heads, grid, window, rows = 32, 2, (8, 12), 4, 3
    attn = Attention(dim, heads)
    pos = grid_positions(grid).expand(rows, -1, -1)
    geometry = TokenGeometry(pos, grid, window, None, torch.float32)
    x = torch.randn(rows, grid[0] * grid[1], dim)
    n = x.shape[0] * x.shape[1]
    windows, tokens = rows * 6, window * window
    projections = 2 * n * dim * 3 * dim + 2 * n * dim * dim
    attention = 2 * 2 * windows * tokens * tokens * dim  # heads x head width = dim
    assert count_flops(lambda: attn(x, geometry, is_global=False)) == projections + attention
