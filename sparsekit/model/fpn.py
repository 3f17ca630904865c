"""ViTDet's simple feature pyramid: multi-scale maps from the ViT's single stride-16 map.

Each scale is built from the last backbone map alone (Li et al. 2022, "Exploring Plain Vision
Transformer Backbones for Object Detection"): up by stride-2 transposed convolutions, down by
max pooling, then a 1x1 and a 3x3 convolution with a channel norm to `out_dim` channels. The
input is the dense layout the strategy's buffer restores, so the pyramid never sees sparsity.
"""

from __future__ import annotations

import math
from typing import Literal

import torch.nn.functional as F
from torch import Tensor, nn

Norm = Literal["ln", "bn", "none"]


class LayerNorm2d(nn.Module):
    """LayerNorm over the channels of a `[B, C, H, W]` map (ViTDet's "LN")."""

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels, eps=eps)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def channel_norm(kind: Norm, channels: int) -> nn.Module:
    """The norm layer after each pyramid convolution."""
    if kind == "ln":
        return LayerNorm2d(channels)
    if kind == "bn":
        return nn.BatchNorm2d(channels)
    return nn.Identity()


class Downsample(nn.Module):
    """Max pooling by `factor`; a map whose side is not a multiple pools into ceil-sized bins.

    Adaptive bins cover the whole input, so cell `i` of every level spans the same fraction of
    the image; normalised sampling coordinates then agree across levels.
    """

    def __init__(self, factor: int) -> None:
        super().__init__()
        self.factor = factor

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        return F.adaptive_max_pool2d(x, (-(-h // self.factor), -(-w // self.factor)))


def resample(in_dim: int, scale: float, norm: Norm) -> tuple[nn.Module, int]:
    """The module taking the stride-16 map to `scale` times its resolution, and its width."""
    if scale >= 1:
        steps = round(math.log2(scale))
        layers: list[nn.Module] = []
        dim = in_dim
        for i in range(steps):
            if i:
                layers += [channel_norm(norm, dim), nn.GELU()]
            layers.append(nn.ConvTranspose2d(dim, dim // 2, 2, stride=2))
            dim //= 2
        return (nn.Sequential(*layers) if layers else nn.Identity()), dim
    return Downsample(round(1 / scale)), in_dim


class SimpleFeaturePyramid(nn.Module):
    """Maps `[B, C, h, w]` at stride `in_stride` to one map `[B, out_dim, h * s, w * s]` per scale.

    Args:
        in_dim: channels of the backbone map.
        out_dim: channels of every level (D = 256 in the paper's presets).
        scales: resolution of each level relative to the input, each a power of two; the
            default gives strides 8, 16, 32, 64 from a stride-16 backbone.
        norm: "ln" (ViTDet), "bn", or "none".
        in_stride: stride of the input map in pixels.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int = 256,
        scales: tuple[float, ...] = (2.0, 1.0, 0.5, 0.25),
        norm: Norm = "ln",
        in_stride: int = 16,
    ) -> None:
        super().__init__()
        bad = [s for s in scales if s <= 0 or not float(math.log2(s)).is_integer()]
        if bad or not scales:
            raise ValueError(f"scales: {list(scales)} must be powers of two, e.g. [2, 1, 0.5]")
        if norm not in ("ln", "bn", "none"):
            raise ValueError(f"norm: {norm!r} is unknown; use 'ln', 'bn' or 'none'")
        if any(s > 1 and in_dim % round(s) for s in scales):
            raise ValueError(f"in_dim: {in_dim} cannot be halved for every upsampling step")
        self.scales = tuple(scales)
        self.strides = tuple(round(in_stride / s) for s in scales)
        self.stages = nn.ModuleList()
        for scale in scales:
            up_or_down, dim = resample(in_dim, scale, norm)
            self.stages.append(
                nn.Sequential(
                    up_or_down,
                    nn.Conv2d(dim, out_dim, 1, bias=norm == "none"),
                    channel_norm(norm, out_dim),
                    nn.Conv2d(out_dim, out_dim, 3, padding=1, bias=norm == "none"),
                    channel_norm(norm, out_dim),
                )
            )

    def forward(self, x: Tensor) -> list[Tensor]:
        """One map per scale, finest first: `[B, out_dim, ceil(h * s), ceil(w * s)]`."""
        return [stage(x) for stage in self.stages]


__all__ = ["LayerNorm2d", "SimpleFeaturePyramid"]
