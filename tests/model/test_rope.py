"""apply_rope: the complex-number rotation equals the real formula, whatever the layout."""

import pytest
import torch

from sparsekit.model.rope import RopeTables, _pairs_viewable, apply_rope, rotate_pairs


def real_formula(x, cos, sin):
    return x * cos + rotate_pairs(x) * sin


def tables(shape, seed=0):
    angles = torch.randn(*shape[:-1], shape[-1] // 2, generator=torch.Generator().manual_seed(seed))
    angles = angles.repeat_interleave(2, dim=-1)  # one angle per channel pair
    return angles.cos(), angles.sin()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_queries_viewed_out_of_a_fused_projection_rotate_as_the_real_formula(dtype):
    # q, k and v of a fused qkv projection are strided views: q starts at offset 0, k at an
    # even offset; the rotation must equal the formula on both (to the last bit's rounding).
    g, m, heads, d = 3, 10, 2, 8
    qkv = torch.randn(g, m, 3 * heads * d, dtype=dtype, generator=torch.Generator().manual_seed(1))
    q, k, _ = qkv.view(g, m, 3, heads, d).permute(2, 0, 3, 1, 4).unbind(0)
    cos, sin = tables((g, 1, m, d))
    cos, sin = cos.to(dtype), sin.to(dtype)
    ulp = torch.finfo(dtype).eps
    for x in (q, k):
        assert _pairs_viewable(x)  # the complex path, not the fallback
        torch.testing.assert_close(
            apply_rope(x, RopeTables(cos, sin)),
            real_formula(x, cos, sin),
            rtol=2 * ulp,
            atol=2 * ulp,
        )


def test_a_layout_whose_pairs_are_not_adjacent_takes_the_real_formula():
    base = torch.randn(1, 4, 9)
    odd = base[..., 1:]  # pairs start at an odd offset: no complex view of them exists
    assert not _pairs_viewable(odd)
    cos, sin = tables((1, 4, 8))
    assert torch.equal(apply_rope(odd, RopeTables(cos, sin)), real_formula(odd, cos, sin))


def test_bfloat16_takes_the_real_formula():
    x = torch.randn(2, 4, 8).to(torch.bfloat16)
    cos, sin = (t.to(torch.bfloat16) for t in tables((2, 4, 8)))
    assert torch.equal(apply_rope(x, RopeTables(cos, sin)), real_formula(x, cos, sin))


def test_gradients_through_the_rotation_equal_the_formulas():
    x = torch.randn(2, 3, 5, 8, dtype=torch.float64, requires_grad=True)
    cos, sin = (t.to(torch.float64) for t in tables((2, 1, 5, 8)))
    weights = torch.randn(2, 3, 5, 8, dtype=torch.float64)
    (grad,) = torch.autograd.grad((apply_rope(x, RopeTables(cos, sin)) * weights).sum(), x)
    (want,) = torch.autograd.grad((real_formula(x, cos, sin) * weights).sum(), x)
    torch.testing.assert_close(grad, want, rtol=0, atol=1e-12)
