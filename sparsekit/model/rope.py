"""2D rotary position embedding (EVA-02 / timm layout), computed per token from its grid position.

Each head's channels are split in two halves: the first rotates by the token's row, the second
by its column, in adjacent channel pairs `(2i, 2i + 1)` with frequencies
`theta ** (-k / (head_dim / 4))`. This is the layout of EVA-02's `VisionRotaryEmbeddingFast` and of
timm's `RotaryEmbeddingCat`, so pretrained attention weights see the rotation they were trained
with.

Rotary embedding is relative: `<rot(q, p), rot(k, p')>` depends only on `p - p'`. A windowed
layer therefore gets the same attention from absolute grid positions as from positions inside
its window, and a sparse stream can carry absolute positions everywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor


class Rotary2D:
    """Rotation tables for 2D RoPE; no parameters.

    Args:
        head_dim: channels per head; must be divisible by 4 (two axes, channel pairs).
        theta: the frequency base.
        ref_grid: the pretraining grid side the positions are rescaled to (EVA-02: 224 / 14 = 16).
    """

    def __init__(self, head_dim: int, theta: float = 10000.0, ref_grid: int = 16) -> None:
        if head_dim % 4:
            raise ValueError(f"head_dim: {head_dim} is not divisible by 4; 2D RoPE needs that")
        self.head_dim = head_dim
        self.theta = theta
        self.ref_grid = ref_grid

    def frequencies(self) -> Tensor:
        """Angular frequency of each channel pair of one axis, `[head_dim // 4]` (float64)."""
        bands = self.head_dim // 4
        return self.theta ** (-torch.arange(bands, dtype=torch.float64) / bands)

    def tables(self, pos: Tensor, span: int, dtype: torch.dtype) -> RopeTables:
        """The tables (`cos`, `sin` `[B, N, head_dim]`) of grid positions `pos` `[B, N, 2]`.

        Args:
            pos: (row, col) of each token.
            span: tokens per side of the region the layer attends over (the window, or the grid);
                it maps onto `ref_grid`, as EVA-02 does when fine-tuning at a new resolution.
            dtype: dtype of the returned tables.
        """
        scale = self.ref_grid / span
        work = torch.promote_types(dtype, torch.float32)  # float64 tables for float64 tests
        freqs = self.frequencies().to(pos.device, work)
        angles = pos.to(work).unsqueeze(-1) * scale * freqs
        # [B, N, 2, bands] -> [B, N, 2 * bands], rows first, each angle twice (one channel pair).
        angles = angles.flatten(-2).repeat_interleave(2, dim=-1)
        return RopeTables(angles.cos().to(dtype), angles.sin().to(dtype))


def rotate_pairs(x: Tensor) -> Tensor:
    """`(x0, x1, x2, x3, ...) -> (-x1, x0, -x3, x2, ...)` over the last dimension."""
    pairs = x.unflatten(-1, (-1, 2))
    return torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)


@dataclass(frozen=True)
class RopeTables:
    """The rotation of every token's channel pairs: `cos` and `sin` `[..., N, head_dim]` (each
    angle twice, once per channel of its pair), broadcastable to the queries and keys."""

    cos: Tensor
    sin: Tensor

    @cached_property
    def turn(self) -> Tensor:
        """The same rotation as complex numbers `[..., N, head_dim // 2]`, made once per table
        (a geometry's tables serve every block until the stream is routed again)."""
        return torch.complex(self.cos[..., 0::2], self.sin[..., 0::2])

    def map(self, fn: Callable[[Tensor], Tensor]) -> RopeTables:
        """`fn` (a lookup, a regrouping, a new axis) applied to both tables."""
        return RopeTables(fn(self.cos), fn(self.sin))


def apply_rope(x: Tensor, tables: RopeTables) -> Tensor:
    """Rotate queries or keys `x` `[..., N, head_dim]` by `tables`.

    Each channel pair `(x0, x1)` turns by its angle: `(x0 cos - x1 sin, x1 cos + x0 sin)`. As
    complex numbers that is one multiplication, a single pass over `x` where the real formula
    takes five (negate, interleave, two products, a sum: 6 ms a ViT-B block against 0.3 on two
    cores). The vectorised kernel rounds as the real formula does (the tiny and bench presets
    train and infer bit-identically either way); short rows may differ in the last bit.
    Half-precision inputs (autocast) have no complex type to view them as and take the real
    formula, with the tables in their precision.
    """
    if x.dtype in _COMPLEX and _pairs_viewable(x):
        turn = tables.turn.to(_COMPLEX[x.dtype])
        pairs = torch.view_as_complex(x.unflatten(-1, (-1, 2)))
        return torch.view_as_real(pairs * turn).flatten(-2)
    cos, sin = tables.cos.to(x.dtype), tables.sin.to(x.dtype)
    return x * cos + rotate_pairs(x) * sin


_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}


def _pairs_viewable(x: Tensor) -> bool:
    """Whether `x`'s channel pairs can be viewed as complex numbers in place: adjacent in
    memory, every other stride and the offset even, as `torch.view_as_complex` requires."""
    return (
        x.stride(-1) == 1
        and x.storage_offset() % 2 == 0
        and all(stride % 2 == 0 for stride in x.stride()[:-1])
    )


__all__ = ["RopeTables", "Rotary2D", "apply_rope", "rotate_pairs"]
