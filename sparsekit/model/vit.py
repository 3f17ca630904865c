"""The ViT backbone, EVA-02 style, whose every block runs on a sparse token stream.

Per camera image (`[B * V, 3, H, W]`): a patch embedding (or a small convolutional stem) to a
stride-`patch` grid, an absolute position table interpolated to that grid, then `depth` blocks
of windowed or global attention (optional 2D RoPE) and an MLP (GELU, or EVA-02's SwiGLU with a
sub-LN). Before and after every block the strategy may thin, stash, merge or restore the stream
(sites `backbone.<i>`); after the last block it restores the complete grid, which leaves as a
dense map `[B * V, C, h, w]` for the feature pyramid.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparsekit.errors import UserError
from sparsekit.model.attention import Attention, GridGeometry, TokenGeometry
from sparsekit.model.rope import Rotary2D
from sparsekit.sparsity.site import SiteContext, SparsityState
from sparsekit.sparsity.strategy import Strategy
from sparsekit.sparsity.stream import KEY_POLICY, VIEW, Stream

# No detector is wider or deeper (ViT-22B: 6,144 wide, 48 deep, MLP 24,576): a larger width or
# count overflowed torch's size arithmetic, and a deeper stack took hours to build, before any
# step could say so.
SIZE_MAX = 2**16
DEPTH_MAX = 2**10


def check_sizes(config: Any, keys: tuple[str, ...], most: int) -> None:
    """Raise `ValueError("key: ...")` for the first of `keys` of `config` above `most`."""
    for key in keys:
        value = getattr(config, key)
        if value > most:
            raise ValueError(f"{key}: {value} is beyond any detector; use at most {most:,}")


@dataclass
class ViTConfig:
    """The recipe's `[model.vit]` table.

    Attributes:
        patch: patch size in pixels (the output stride).
        dim: token width C.
        depth: number of blocks.
        heads: attention heads (`dim // heads` channels each).
        mlp: "gelu" (two layers) or "swiglu" (EVA-02: SiLU-gated, hidden `mlp_ratio * dim`).
        mlp_ratio: hidden width of the MLP over `dim` (EVA-02 uses 4 * 2 / 3 with SwiGLU).
        mlp_norm: EVA-02's sub-LN inside the MLP, before its output layer.
        attn_norm: a sub-LN on the attention output, before its projection (EVA-CLIP's
            `inner_attn_ln`, timm's `scale_attn_inner`). EVA-02's MIM-pretrained B and L
            (timm's `eva02_*_patch14_*`) and its detection backbones have none: their sub-LN
            is the MLP's (`mlp_norm`), so no preset sets it.
        drop_path: stochastic depth of the last block (linear from 0 over depth).
        window: window side, in tokens, of the windowed blocks.
        global_layers: 0-based indices of the blocks with global attention.
        rope: 2D rotary position embedding in every block.
        rope_theta: RoPE's frequency base.
        rope_ref_grid: the grid side RoPE positions are rescaled to (EVA-02: 16).
        pos_grid: (rows, cols) of the absolute position table; interpolated when the image's
            grid differs.
        stem: "patch" (one strided convolution) or "conv" (stride-2 3x3 convolutions, then 1x1).
    """

    patch: int = 16
    dim: int = 128
    depth: int = 6
    heads: int = 4
    mlp: Literal["gelu", "swiglu"] = "gelu"
    mlp_ratio: float = 4.0
    mlp_norm: bool = False
    attn_norm: bool = False
    drop_path: float = 0.0
    window: int = 11
    global_layers: tuple[int, ...] = (2, 5)
    rope: bool = True
    rope_theta: float = 10000.0
    rope_ref_grid: int = 16
    pos_grid: tuple[int, int] = (8, 22)
    stem: Literal["patch", "conv"] = "conv"

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ViTConfig:
        """A named preset (`tiny`, `vit-b`, `vit-l`), with fields overridden by keyword."""
        if name not in PRESETS:
            raise ValueError(f"preset: {name!r} is unknown; use one of {sorted(PRESETS)}")
        return replace(PRESETS[name], **overrides)

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    @property
    def mlp_hidden(self) -> int:
        return int(self.dim * self.mlp_ratio)

    def validate(self) -> None:
        """Raise `ValueError("key: what is wrong; what is valid")` for inconsistent values."""
        for key in ("patch", "dim", "depth", "heads", "window", "rope_ref_grid"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key}: {getattr(self, key)!r} must be a positive integer")
        check_sizes(self, ("patch", "dim", "heads", "window", "rope_ref_grid"), SIZE_MAX)
        check_sizes(self, ("depth",), DEPTH_MAX)
        if self.dim % self.heads:
            raise ValueError(
                f"heads: {self.heads} does not divide dim {self.dim}; use a divisor of dim "
                "(or a dim that heads divides)"
            )
        if self.rope and self.head_dim % 4:
            raise ValueError(
                f"rope: head width {self.head_dim} (dim / heads) must be divisible by 4 for 2D "
                "RoPE; change heads or set rope = false"
            )
        if self.mlp not in ("gelu", "swiglu"):
            raise ValueError(f"mlp: {self.mlp!r} is unknown; use 'gelu' or 'swiglu'")
        if self.stem not in ("patch", "conv"):
            raise ValueError(f"stem: {self.stem!r} is unknown; use 'patch' or 'conv'")
        if self.stem == "conv" and (self.patch & (self.patch - 1) or self.patch < 2):
            raise ValueError(f"patch: {self.patch} must be a power of two >= 2 with stem = 'conv'")
        if not 0.0 <= self.drop_path < 1.0:
            raise ValueError(f"drop_path: {self.drop_path!r} is outside [0, 1)")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio: {self.mlp_ratio!r} must be positive")
        if self.dim * self.mlp_ratio > SIZE_MAX:  # before `mlp_hidden`: int(inf) raises
            raise ValueError(
                f"mlp_ratio: {self.mlp_ratio!r} gives the MLP a hidden width of "
                f"{self.dim * self.mlp_ratio:g} (dim {self.dim} times the ratio), beyond any "
                f"detector; use a ratio of at most {SIZE_MAX // self.dim:,}, e.g. 4"
            )
        if self.mlp_hidden < 1:
            raise ValueError(
                f"mlp_ratio: {self.mlp_ratio!r} gives the MLP a hidden width of "
                f"{self.mlp_hidden} (dim {self.dim} times the ratio); use a ratio of at least "
                f"1 / dim, e.g. 4"
            )
        if self.rope and self.rope_theta <= 1:
            # Frequencies theta ** (-k / n) that do not fall with k (or are not even finite).
            raise ValueError(
                f"rope_theta: {self.rope_theta!r} is not a frequency base above 1; use e.g. 10000"
            )
        bad = [i for i in self.global_layers if not 0 <= i < self.depth]
        if bad:
            raise ValueError(f"global_layers: {bad} outside 0..{self.depth - 1} (0-based)")
        if len(self.pos_grid) != 2 or min(self.pos_grid) < 1:
            raise ValueError(f"pos_grid: {self.pos_grid!r} must be (rows, cols), both positive")
        if max(self.pos_grid) > SIZE_MAX:
            raise ValueError(
                f"pos_grid: {list(self.pos_grid)} is beyond any detector; use at most "
                f"{SIZE_MAX:,} rows and columns"
            )


PRESETS: dict[str, ViTConfig] = {
    # Trains on two CPU cores at 128x352 per view (grid 8x22): window 11 splits the grid into
    # two equal 8x11 windows, so dense windowed attention needs no padding.
    "tiny": ViTConfig(),
    # The paper's supplement, at 320x800 (grid 20x50); EVA-02 MLP and RoPE.
    "vit-b": ViTConfig(
        dim=768,
        depth=12,
        heads=12,
        mlp="swiglu",
        mlp_ratio=4 * 2 / 3,
        mlp_norm=True,
        drop_path=0.1,
        window=14,
        global_layers=(1, 3, 5, 7, 9, 11),
        pos_grid=(20, 50),
        stem="patch",
    ),  # fmt: skip
    "vit-l": ViTConfig(
        dim=1024,
        depth=24,
        heads=16,
        mlp="swiglu",
        mlp_ratio=4 * 2 / 3,
        mlp_norm=True,
        drop_path=0.3,
        window=16,
        global_layers=tuple(range(2, 24, 3)),
        pos_grid=(20, 50),
        stem="patch",
    ),  # fmt: skip
}


def drop_path(
    x: Tensor, p: float, training: bool, view: Tensor | None = None, views: int = 1
) -> Tensor:
    """Stochastic depth: zero a residual branch per image with probability `p`.

    An image is a row `[N, C]` of `x`, or for a joint stream (one row per sample) the tokens
    of one `view` `[B, N]` of `views`: the same draws either way, one per image.
    """
    if p == 0.0 or not training:
        return x
    if view is None:
        keep = x.new_empty(x.shape[0], *[1] * (x.dim() - 1)).bernoulli_(1.0 - p)
    else:
        per_image = x.new_empty(x.shape[0] * views).bernoulli_(1.0 - p).view(-1, views)
        keep = torch.gather(per_image, 1, view).unsqueeze(-1)  # [B, N, 1]
    return x * keep / (1.0 - p)


class Mlp(nn.Module):
    """GELU MLP, or SwiGLU with `fc1` packing gate then value (timm's GluMlp layout)."""

    def __init__(self, dim: int, hidden: int, kind: str, norm: bool) -> None:
        super().__init__()
        self.gated = kind == "swiglu"
        self.fc1 = nn.Linear(dim, 2 * hidden if self.gated else hidden)
        self.norm = nn.LayerNorm(hidden) if norm else nn.Identity()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        h = self.fc1(x)
        if self.gated:
            gate, value = h.chunk(2, dim=-1)
            h = F.silu(gate) * value
        else:
            h = F.gelu(h)
        return self.fc2(self.norm(h))


class Block(nn.Module):
    """Pre-norm transformer block: attention (windowed or global), then MLP."""

    def __init__(self, config: ViTConfig, drop: float) -> None:
        super().__init__()
        self.drop = drop
        self.norm1 = nn.LayerNorm(config.dim)
        self.attn = Attention(config.dim, config.heads, inner_norm=config.attn_norm)
        self.norm2 = nn.LayerNorm(config.dim)
        self.mlp = Mlp(config.dim, config.mlp_hidden, config.mlp, config.mlp_norm)

    def forward(
        self,
        x: Tensor,
        geometry: TokenGeometry,
        is_global: bool,
        key_policy: Tensor | None = None,
    ) -> Tensor:
        """The block on a stream's tokens `x` `[B, N, C]` at the positions of `geometry`
        (`key_policy` `[B, N]`: optional soft weights of the tokens as attention keys)."""
        attn = self.attn(self.norm1(x), geometry, is_global, key_policy)
        view, views = geometry.view, geometry.views
        x = x + drop_path(attn, self.drop, self.training, view, views)
        return x + drop_path(self.mlp(self.norm2(x)), self.drop, self.training, view, views)

    def forward_grid(self, x: Tensor, geometry: GridGeometry, is_global: bool) -> Tensor:
        """The block on a full grid `x` `[B, H, W, C]` by the plain dense path."""
        attn = self.attn.forward_grid(self.norm1(x), geometry, is_global)
        x = x + drop_path(attn, self.drop, self.training)
        return x + drop_path(self.mlp(self.norm2(x)), self.drop, self.training)


class ConvStem(nn.Module):
    """Stride-2 3x3 convolutions with BatchNorm and ReLU, then a 1x1 projection (Xiao et al. 2021).

    Widths double from `dim / 2**(steps - 1)` to `dim`; `steps = log2(patch)`.
    """

    def __init__(self, patch: int, dim: int, in_chans: int = 3) -> None:
        super().__init__()
        steps = int(math.log2(patch))
        widths = [max(16, dim >> (steps - 1 - i)) for i in range(steps)]
        layers: list[nn.Module] = []
        for c_in, c_out in zip([in_chans, *widths[:-1]], widths, strict=True):
            conv = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False)
            layers += [conv, nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Conv2d(widths[-1], dim, 1)

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(self.convs(images))


class PatchEmbed(nn.Module):
    """One `patch x patch` convolution with stride `patch` (the timm layout: `proj`)."""

    def __init__(self, patch: int, dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, patch, stride=patch)

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(images)


def grid_positions(grid: tuple[int, int], device: torch.device | None = None) -> Tensor:
    """(row, col) of every cell of `grid` in raster order, `[rows * cols, 2]` (int64)."""
    rows, cols = torch.meshgrid(
        torch.arange(grid[0], device=device), torch.arange(grid[1], device=device), indexing="ij"
    )
    return torch.stack((rows, cols), -1).view(-1, 2)


class SparseViT(nn.Module):
    """EVA-02-style ViT whose blocks run on whatever token stream the strategy hands them.

    Args:
        config: a validated `ViTConfig`.
    """

    def __init__(self, config: ViTConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        if config.stem == "conv":
            self.stem: nn.Module = ConvStem(config.patch, config.dim)
        else:
            self.patch_embed = PatchEmbed(config.patch, config.dim)
        self.pos_embed = nn.Parameter(
            torch.zeros(1, config.pos_grid[0] * config.pos_grid[1], config.dim)
        )
        self.rotary = (
            Rotary2D(config.head_dim, config.rope_theta, config.rope_ref_grid)
            if config.rope
            else None
        )
        drops = [config.drop_path * i / max(1, config.depth - 1) for i in range(config.depth)]
        self.blocks = nn.ModuleList(Block(config, d) for d in drops)
        self.global_layers = frozenset(config.global_layers)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """timm's ViT initialisation: truncated normal (std 0.02) weights, zero biases."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    @property
    def embed(self) -> nn.Module:
        """The module from images to the token grid (patch embedding or convolutional stem)."""
        return self.stem if self.config.stem == "conv" else self.patch_embed

    def grid(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """Token grid (rows, cols) of an image of `image_size` (H, W) pixels."""
        h, w = image_size
        p = self.config.patch
        if h % p or w % p or h < p or w < p:
            raise UserError(
                f"image size {h}x{w} is not a positive multiple of the patch size {p}; "
                f"use e.g. {max(p, h // p * p)}x{max(p, w // p * p)}",
                key="images",
            )
        return h // p, w // p

    def spec_fields(self, image_size: tuple[int, int]) -> dict[str, Any]:
        """The `DetectorSpec` fields this backbone determines, for images of `image_size` (H, W)."""
        return {
            "backbone_layers": self.config.depth,
            "backbone_dim": self.config.dim,
            "global_layers": tuple(sorted(self.global_layers)),
            "window": self.config.window,
            "grid": self.grid(image_size),
        }

    def position_table(self, grid: tuple[int, int]) -> Tensor:
        """Absolute position embedding for `grid`, `[1, rows * cols, C]` (bicubic if resized)."""
        if grid == tuple(self.config.pos_grid):
            return self.pos_embed
        table = self.pos_embed.view(1, *self.config.pos_grid, -1).permute(0, 3, 1, 2)
        table = F.interpolate(table, size=grid, mode="bicubic", align_corners=False)
        return table.flatten(2).transpose(1, 2)

    def tokens(self, images: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """Embedded tokens `[B * V, N, C]` of images `[B * V, 3, H, W]`, and their grid."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise UserError(
                f"expected camera images [B * V, 3, H, W], got shape {list(images.shape)}",
                key="images",
            )
        grid = self.grid((images.shape[-2], images.shape[-1]))
        # Token-major memory: the residual stream keeps the layout of its first tensor, and a
        # channel-major one would make every norm and projection of every block copy it first.
        x = self.embed(images).flatten(2).transpose(1, 2).contiguous()  # [B * V, N, C]
        return x + self.position_table(grid), grid

    def forward(
        self,
        images: Tensor,
        strategy: Strategy,
        state: SparsityState,
        context: Callable[[int], SiteContext],
    ) -> Tensor:
        """Dense features `[B * V, C, h, w]` of camera images `[B * V, 3, H, W]`.

        Args:
            images: one row per camera image.
            strategy: called at every site `backbone.<i>` (enter, exit) and once at the end.
            state: this pass's sparsity state.
            context: the site context of block `i`.
        """
        x, grid = self.tokens(images)
        pos = grid_positions(grid, x.device).expand(x.shape[0], -1, -1)  # [B * V, N, 2]
        stream = Stream.dense(x, {"pos": pos})
        geometry: TokenGeometry | None = None
        ctx: SiteContext | None = None
        for i, block in enumerate(self.blocks):
            ctx = context(i)
            stream = strategy.enter(stream, ctx, state)
            if geometry is None or geometry.pos is not stream.fields["pos"]:
                geometry = TokenGeometry(
                    stream.fields["pos"],
                    grid,
                    self.config.window,
                    self.rotary,
                    x.dtype,
                    stream.fields.get(VIEW),
                    stream.total // (grid[0] * grid[1]),
                )
            policy = stream.fields.get(KEY_POLICY)
            stream = stream.with_x(block(stream.x, geometry, i in self.global_layers, policy))
            stream = strategy.exit(stream, ctx, state)
        if ctx is not None:
            stream = strategy.finish(stream, ctx, state)
        if stream.count != stream.total:
            raise RuntimeError(
                f"strategy {type(strategy).__name__} finished the backbone with {stream.count} of "
                f"{stream.total} tokens; its buffer must restore every position"
            )
        # Buffers restore the original order, so the scatter is usually an identity: skip it.
        in_order = bool((stream.index == torch.arange(stream.total, device=x.device)).all())
        dense = stream.x if in_order else stream.scatter_dense()  # [B * V, N, C]
        return dense.transpose(1, 2).reshape(x.shape[0], -1, *grid)

    def grid_geometry(self, batch: int, grid: tuple[int, int], like: Tensor) -> GridGeometry:
        """Padding, masks and RoPE tables of the dense path for `batch` images of `grid`."""
        return GridGeometry(batch, grid, self.config.window, self.rotary, like.dtype, like.device)

    def forward_dense(self, images: Tensor) -> Tensor:
        """The same network by the plain dense path (no strategy, no stream): `[B * V, C, h, w]`.

        The reference the sparse path is tested and benchmarked against.
        """
        x, grid = self.tokens(images)
        x = x.view(x.shape[0], *grid, -1)  # [B * V, h, w, C]
        geometry = self.grid_geometry(x.shape[0], grid, x)
        for i, block in enumerate(cast("list[Block]", self.blocks)):
            x = block.forward_grid(x, geometry, i in self.global_layers)
        return x.permute(0, 3, 1, 2)


__all__ = ["PRESETS", "Block", "SparseViT", "ViTConfig", "grid_positions"]
