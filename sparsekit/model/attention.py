"""Windowed and global multi-head attention over a sparse token stream.

A sparse stream is a rectangular `[B, N, C]` of kept tokens per image at any grid positions.
Global attention is plain attention within each row. Windowed attention groups the kept
tokens by the window their grid position falls in and runs one batched attention call over all
windows of all images, `[G, M, C]` with `M` the largest kept count of any window:

- every window holds the same count (the dense grid when windows tile it, or ToC3D-style
  per-window top-k): the groups are exactly rectangular and the call needs no mask;
- otherwise windows are padded to `M` slots and the padding is masked out as keys.
  Empty windows are dropped, so no query row is ever fully masked.

A joint stream (`sparsekit.sparsity.stream.join_views`: one row per sample, whose images may
keep different counts) is grouped the same way: its windows are windows of each token's own
image, and its global attention groups the tokens by image, each padded to the largest count.

Windows tile the grid from the top-left (`sparsekit.sparsity.routers.window_ids`); the last row
and column of windows may be partial. A partial window is a smaller window: its missing
positions are absent, not zero tokens. (ViTDet pads the grid with zero tokens that take part in
attention; here padding never does, so the sparse and the dense paths agree exactly.)

The projections run on the kept tokens only (never on padding); grouping moves rows into
window order and back, so what is thinned is saved in every matrix product.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.model.rope import RopeTables, Rotary2D, apply_rope
from sparsekit.sparsity.routers import window_ids
from sparsekit.sparsity.stream import group_ranks


@dataclass
class WindowLayout:
    """Where each token of a stream goes in the batched window layout `[G, M, ...]`.

    Attributes:
        dest: slot of each token `[B * N]` (row-major over the stream) in the flat `[G * M]`.
        source: token of each slot `[G * M]`; padding slots name some token of the stream, whose
            finite values the key mask then ignores.
        groups: number of non-empty windows over all images, G.
        slots: slots per window, M (the largest kept count of any window).
        mask: key mask `[G, M]`, True where a slot holds a token; None when every window is full.
        rows: B, and `tokens`: N, of the stream the layout was built for.
        identity: the stream's tokens are in slot order already (grouping is a reshape).
    """

    dest: Tensor
    source: Tensor
    groups: int
    slots: int
    mask: Tensor | None
    rows: int
    tokens: int
    identity: bool = False

    @classmethod
    def build(
        cls,
        pos: Tensor,
        grid: tuple[int, int],
        window: int,
        view: Tensor | None = None,
        views: int = 1,
    ) -> WindowLayout:
        """The layout for tokens at grid positions `pos` `[B, N, 2]` in windows of `window`
        (of each token's image `view` `[B, N]` out of `views` for a joint stream)."""
        ids, per_image = window_ids(pos, grid, window)
        if view is not None:
            ids, per_image = view * per_image + ids, views * per_image
        return cls.of_groups(ids, per_image)

    @classmethod
    def of_groups(cls, ids: Tensor, per_row: int) -> WindowLayout:
        """The layout of tokens in groups `ids` `[B, N]` (each in `0 .. per_row - 1`) of their
        row."""
        b, n = ids.shape
        offsets = torch.arange(b, device=ids.device).unsqueeze(1) * per_row
        flat = (ids + offsets).flatten()  # group id over all rows, [B * N]
        counts, order, rank = group_ranks(flat, b * per_row)
        sorted_ids = flat[order]
        occupied = counts > 0
        compact = torch.cumsum(occupied, 0) - 1
        filled = counts[occupied]
        slots = int(filled.max())
        sorted_dest = compact[sorted_ids] * slots + rank
        dest = torch.empty_like(order).scatter_(0, order, sorted_dest)
        source = order.new_zeros(filled.numel() * slots).scatter_(0, sorted_dest, order)
        full = bool((filled == slots).all())
        mask = None if full else torch.arange(slots, device=ids.device) < filled.unsqueeze(1)
        # Tokens already in group order, groups full (a complete joint stream by image): the
        # grouping is a view, not a copy.
        identity = full and bool((order == torch.arange(b * n, device=ids.device)).all())
        return cls(dest, source, filled.numel(), slots, mask, rows=b, tokens=n, identity=identity)

    @property
    def padding_fraction(self) -> float:
        """Fraction of the `G * M` slots that hold padding rather than a token."""
        return 1.0 - self.rows * self.tokens / (self.groups * self.slots)

    def group(self, t: Tensor) -> Tensor:
        """Per-token values `[B, N, D]` in window layout `[G, M, D]`."""
        # A gather (index_select) rather than a scatter into the slots: on the CPU it runs at
        # copy speed, and padding slots then hold real, finite values for masked keys to skip.
        d = t.shape[-1]
        if self.identity:
            return t.reshape(self.groups, self.slots, d)
        return t.reshape(-1, d).index_select(0, self.source).view(self.groups, self.slots, d)

    def ungroup(self, t: Tensor) -> Tensor:
        """Window-layout values `[G, M, D]` back in stream order `[B, N, D]`."""
        d = t.shape[-1]
        if self.identity:
            return t.reshape(self.rows, self.tokens, d)
        return t.reshape(-1, d).index_select(0, self.dest).view(self.rows, self.tokens, d)


class TokenGeometry:
    """What attention needs to know about a stream's positions, built once per distinct stream.

    Consecutive blocks between two routing sites see the same tokens; the model keeps one
    geometry for as long as the stream's `pos` tensor is the same object.

    Args:
        pos: grid positions `[B, N, 2]` (row, col) of the stream's tokens.
        grid: the token grid (rows, cols) of one image.
        window: window side of the windowed layers.
        rotary: the RoPE tables' maker, or None without RoPE.
        dtype: dtype of the RoPE tables.
        view: for a joint stream (one row per sample), the image of each token `[B, N]`.
        views: images per sample of a joint stream.
    """

    def __init__(
        self,
        pos: Tensor,
        grid: tuple[int, int],
        window: int,
        rotary: Rotary2D | None,
        dtype: torch.dtype,
        view: Tensor | None = None,
        views: int = 1,
    ) -> None:
        self.pos = pos
        self.grid = grid
        self.window = window
        self.rotary = rotary
        self.dtype = dtype
        self.view = view
        self.views = views

    @cached_property
    def windows(self) -> WindowLayout:
        """The window layout of the windowed layers."""
        return WindowLayout.build(self.pos, self.grid, self.window, self.view, self.views)

    @cached_property
    def images(self) -> WindowLayout | None:
        """For a joint stream, its tokens grouped by image for global layers; else None."""
        if self.view is None:
            return None
        return WindowLayout.of_groups(self.view, self.views)

    def _rope_tables(self, span: int) -> RopeTables:
        """RoPE tables `[B, N, d]` of the stream's tokens, looked up in tables of the grid.

        One cos/sin per grid cell rather than per token of every image: a lookup is a copy.
        """
        assert self.rotary is not None
        rows, cols = self.grid
        cells = torch.stack(
            torch.meshgrid(
                torch.arange(rows, device=self.pos.device),
                torch.arange(cols, device=self.pos.device),
                indexing="ij",
            ),
            -1,
        ).view(-1, 2)
        tables = self.rotary.tables(cells, span, self.dtype)  # [rows * cols, d]
        flat = self.pos[..., 0] * cols + self.pos[..., 1]  # [B, N]
        return tables.map(lambda t: t[flat])

    @cached_property
    def rope_global(self) -> RopeTables | None:
        """RoPE tables `[B, 1, N, d]` for global layers (the grid's long side maps to ref_grid);
        `[G, 1, M, d]` by image (`images`) for a joint stream."""
        if self.rotary is None:
            return None
        tables = self._rope_tables(max(self.grid))
        images = self.images
        if images is not None:
            return tables.map(lambda t: images.group(t).unsqueeze(1))
        return tables.map(lambda t: t.unsqueeze(1))

    @cached_property
    def rope_window(self) -> RopeTables | None:
        """RoPE tables `[G, 1, M, d]` in window layout for windowed layers."""
        if self.rotary is None:
            return None
        return self._rope_tables(self.window).map(lambda t: self.windows.group(t).unsqueeze(1))


class Attention(nn.Module):
    """Multi-head attention with a fused `qkv` projection (EVA-02 / timm weight layout).

    Args:
        dim: token width C.
        heads: number of heads; `dim // heads` channels each.
        inner_norm: EVA-02's sub-LN: a LayerNorm on the attention output before `proj`.
    """

    def __init__(self, dim: int, heads: int, inner_norm: bool = False) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.norm = nn.LayerNorm(dim) if inner_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(
        self,
        x: Tensor,
        geometry: TokenGeometry,
        is_global: bool,
        key_policy: Tensor | None = None,
    ) -> Tensor:
        """Attention over the stream's tokens `x` `[B, N, C]`; returns `[B, N, C]`.

        Args:
            key_policy: optional `[B, N]` weights in [0, 1] of the tokens as keys (a token
                always sees itself); see `policy_attention`.
        """
        if is_global and geometry.images is None:
            out = self.attend(self.qkv(x), geometry.rope_global, None, key_policy)
            return self.proj(self.norm(out))
        # Windows, or a joint stream's images.
        layout = geometry.images if is_global else geometry.windows
        assert layout is not None
        rope = geometry.rope_global if is_global else geometry.rope_window
        policy = None if key_policy is None else layout.group(key_policy.unsqueeze(-1))[..., 0]
        if layout.mask is None:
            # Full windows: group the C-wide input (a third of the 3C-wide qkv's traffic, as
            # many rows), so the sparse path moves no more memory than the dense partition.
            out = self.attend(self.qkv(layout.group(x)), rope, None, policy)
        else:
            # Padded windows: project the tokens first, so no matrix product runs on padding.
            qkv = layout.group(self.qkv(x))  # [G, M, 3C]
            out = self.attend(qkv, rope, layout.mask, policy)
        return self.proj(self.norm(layout.ungroup(out)))

    def attend(
        self,
        qkv: Tensor,
        rope: RopeTables | None,
        key_mask: Tensor | None,
        key_policy: Tensor | None = None,
    ) -> Tensor:
        """Scaled dot-product attention inside each group of `qkv` `[G, M, 3C]`: `[G, M, C]`.

        Args:
            qkv: projected queries, keys and values, grouped (an image, or a window).
            rope: RoPE tables broadcastable to `[G, heads, M, d]`, or None.
            key_mask: `[G, M]`, True where a key takes part; None when all do.
            key_policy: `[G, M]` soft key weights (`policy_attention`), or None.
        """
        g, m, c3 = qkv.shape
        q, k, v = qkv.view(g, m, 3, self.heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        if key_policy is None:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [G, heads, M, d]
        else:
            out = policy_attention(q, k, v, key_policy, mask)
        return out.transpose(1, 2).reshape(g, m, c3 // 3)

    def forward_grid(self, x: Tensor, geometry: GridGeometry, is_global: bool) -> Tensor:
        """Plain dense attention over a full grid `x` `[B, H, W, C]` (ViTDet-style partition).

        The reference the sparse path is tested and benchmarked against: windows by reshape,
        the grid padded to whole windows, padding masked as keys (see the module docstring).
        """
        b, h, w, c = x.shape
        if is_global:
            out = self.attend(self.qkv(x.view(b, h * w, c)), geometry.rope_global, None)
            return self.proj(self.norm(out.view(b, h, w, c)))
        (hp, wp), window = geometry.padded, geometry.window
        windows = partition_windows(F.pad(x, (0, 0, 0, wp - w, 0, hp - h)), window)
        out = self.attend(self.qkv(windows), geometry.rope_window, geometry.window_mask)
        out = unpartition_windows(out, window, b, hp, wp)[:, :h, :w]
        return self.proj(self.norm(out))


# DynamicViT's `softmax_with_policy` epsilon.
POLICY_EPS = 1e-6


def policy_attention(
    q: Tensor, k: Tensor, v: Tensor, policy: Tensor, mask: Tensor | None = None
) -> Tensor:
    """Attention whose keys are weighted by a differentiable keep policy (DynamicViT training).

    DynamicViT's `softmax_with_policy` (raoyongming/DynamicViT, `models/dyvit.py`): the
    exponentiated scores are multiplied by each key's policy `p_j` (1 on the diagonal: a token
    always sees itself) and normalised with a small epsilon, `a_ij = (e_ij p_j + eps / N) /
    (sum_j e_ij p_j + eps)`. With a hard 0/1 policy dropped tokens are masked out as keys, and
    the policy's straight-through gradient tells the predictor what each key was worth.

    Args:
        q, k, v: `[G, heads, M, d]`.
        policy: `[G, M]` key weights in [0, 1].
        mask: optional `[G, 1, 1, M]` boolean, True where a key exists (padding is False).
    """
    m = q.shape[-2]
    logits = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5  # [G, heads, M, M]
    if mask is not None:
        logits = logits.masked_fill(~mask, -torch.inf)
    p = policy[:, None, None, :].to(torch.float32)
    eye = torch.eye(m, dtype=p.dtype, device=p.device)
    p = p + (1.0 - p) * eye
    weights = (logits - logits.amax(-1, keepdim=True)).float().exp() * p
    weights = (weights + POLICY_EPS / m) / (weights.sum(-1, keepdim=True) + POLICY_EPS)
    if mask is not None:
        weights = weights * mask
    return weights.to(v.dtype) @ v


class GridGeometry:
    """The dense path's counterpart of `TokenGeometry` for a full grid, built once per forward.

    Args:
        batch: images B.
        grid: the token grid (rows, cols).
        window: window side of the windowed layers.
        rotary: the RoPE tables' maker, or None without RoPE.
        dtype: dtype of the RoPE tables.
        device: where the tables live.
    """

    def __init__(
        self,
        batch: int,
        grid: tuple[int, int],
        window: int,
        rotary: Rotary2D | None,
        dtype: torch.dtype,
        device: torch.device,
    ) -> None:
        self.batch, self.grid, self.window = batch, grid, window
        self.rotary, self.dtype, self.device = rotary, dtype, device
        # ViTDet pads the grid to whole windows.
        self.padded = (-(-grid[0] // window) * window, -(-grid[1] // window) * window)

    def _positions(self, size: tuple[int, int]) -> Tensor:
        rows, cols = torch.meshgrid(
            torch.arange(size[0], device=self.device),
            torch.arange(size[1], device=self.device),
            indexing="ij",
        )
        return torch.stack((rows, cols), -1).unsqueeze(0)  # [1, H, W, 2]

    @cached_property
    def window_mask(self) -> Tensor | None:
        """Key mask `[B * nW, ws * ws]` of the padded grid's windows; None without padding."""
        if self.padded == tuple(self.grid):
            return None
        pos = self._positions(self.padded)
        valid = (pos[..., 0:1] < self.grid[0]) & (pos[..., 1:2] < self.grid[1])
        return partition_windows(valid, self.window).squeeze(-1).repeat(self.batch, 1)

    @cached_property
    def rope_window(self) -> RopeTables | None:
        """RoPE tables `[B * nW, 1, ws * ws, d]` of the padded grid's windows."""
        if self.rotary is None:
            return None
        pos = partition_windows(self._positions(self.padded), self.window)
        tables = self.rotary.tables(pos, self.window, self.dtype)
        return tables.map(lambda t: t.repeat(self.batch, 1, 1).unsqueeze(1))

    @cached_property
    def rope_global(self) -> RopeTables | None:
        """RoPE tables `[1, 1, H * W, d]` of the whole grid."""
        if self.rotary is None:
            return None
        pos = self._positions(self.grid).flatten(1, 2)
        return self.rotary.tables(pos, max(self.grid), self.dtype).map(lambda t: t.unsqueeze(1))


def partition_windows(x: Tensor, window: int) -> Tensor:
    """`[B, H, W, C]` with H, W multiples of `window` -> `[B * nW, window * window, C]`."""
    b, h, w, c = x.shape
    x = x.view(b, h // window, window, w // window, window, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, window * window, c)


def unpartition_windows(x: Tensor, window: int, b: int, h: int, w: int) -> Tensor:
    """Inverse of `partition_windows`: `[B * nW, window * window, C]` -> `[B, H, W, C]`."""
    x = x.view(b, h // window, w // window, window, window, -1)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, -1)


__all__ = [
    "Attention",
    "GridGeometry",
    "TokenGeometry",
    "WindowLayout",
    "partition_windows",
    "policy_attention",
    "unpartition_windows",
]
