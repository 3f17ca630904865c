"""The simple feature pyramid: shapes, strides and widths of every level."""

import pytest
import torch

from sparsekit.model.fpn import SimpleFeaturePyramid


def test_default_levels_are_strides_8_to_64_at_out_dim():
    fpn = SimpleFeaturePyramid(64, out_dim=32)
    maps = fpn(torch.randn(2, 64, 20, 50))
    assert fpn.strides == (8, 16, 32, 64)
    assert [tuple(m.shape) for m in maps] == [
        (2, 32, 40, 100),
        (2, 32, 20, 50),
        (2, 32, 10, 25),
        (2, 32, 5, 13),  # 50 / 4 pools into ceil-sized bins covering the whole map
    ]


@pytest.mark.parametrize("norm", ["ln", "bn", "none"])
def test_vitdet_scales_4_to_half_on_the_tiny_grid(norm):
    fpn = SimpleFeaturePyramid(128, out_dim=16, scales=(4.0, 2.0, 1.0, 0.5), norm=norm)
    maps = fpn(torch.randn(3, 128, 8, 22))
    assert fpn.strides == (4, 8, 16, 32)
    assert [m.shape[-2:] for m in maps] == [(32, 88), (16, 44), (8, 22), (4, 11)]
    assert all(m.shape[:2] == (3, 16) for m in maps)


def test_gradients_reach_the_backbone_map():
    x = torch.randn(1, 32, 6, 10, requires_grad=True)
    sum(m.sum() for m in SimpleFeaturePyramid(32, out_dim=8)(x)).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_scales_that_are_not_powers_of_two_are_rejected():
    with pytest.raises(ValueError, match=r"scales: \[3.0\] must be powers of two"):
        SimpleFeaturePyramid(32, scales=(3.0,))
