"""What a site tells a strategy: where it is, what the detector looks like, and the pass state."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor

from sparsekit.sparsity.stream import Stream

SiteKind = Literal["backbone", "decoder"]


@dataclass(frozen=True)
class DetectorSpec:
    """The shape of the detector a strategy is built for: which sites exist and their widths.

    Attributes:
        backbone_layers: number of ViT blocks; sites `backbone.0 .. backbone.{n-1}`.
        backbone_dim: token width C.
        global_layers: 0-based indices of the blocks with global attention.
        window: window size (tokens per side) of the windowed blocks.
        grid: token grid (rows, cols) of one camera image.
        views: cameras per sample.
        decoder_layers: number of decoder layers; sites `decoder.0 .. decoder.{n-1}`.
        decoder_dim: query width D.
        num_queries: queries entering the decoder (initialised + propagated).
        pc_range: detection range `(x0, y0, z0, x1, y1, z1)` in metres, ego frame.
    """

    backbone_layers: int
    backbone_dim: int
    global_layers: tuple[int, ...]
    window: int
    grid: tuple[int, int]
    views: int
    decoder_layers: int
    decoder_dim: int
    num_queries: int
    pc_range: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)

    def layers(self, kind: SiteKind) -> int:
        """Number of sites of one kind."""
        return self.backbone_layers if kind == "backbone" else self.decoder_layers

    def dim(self, kind: SiteKind) -> int:
        """Width of the items streamed at sites of one kind."""
        return self.backbone_dim if kind == "backbone" else self.decoder_dim


@dataclass
class AttentionTaps:
    """Where a decoder layer's deformable cross-attention read the images, query by query.

    Each active query takes S samples (its sampling points, in the views that see them); a
    sample's weight is its attention weight summed over pyramid levels and averaged over
    heads, so a query's weights sum to 1 (to 0 when no camera sees it). Detached.

    Attributes:
        view: `[B, Q, S]` (int64) the camera of each sample.
        uv: `[B, Q, S, 2]` its position in that camera's image, normalised to [-1, 1] (x
            right, y down; `grid_sample`'s convention with `align_corners=False`); -2, off
            the map, for a sample in a camera slot that does not see its point (weight 0).
        weight: `[B, Q, S]` its attention weight.
    """

    view: Tensor
    uv: Tensor
    weight: Tensor

    def rows(self, count: int) -> AttentionTaps:
        """The taps of the first `count` queries of each row."""
        return AttentionTaps(self.view[:, :count], self.uv[:, :count], self.weight[:, :count])


@dataclass
class SiteContext:
    """Everything a site hands a strategy besides the stream itself.

    Attributes:
        kind: "backbone" (image tokens, one row per camera image) or "decoder" (object queries).
        layer: 0-based index of the block or decoder layer the site precedes.
        spec: the detector's shape.
        training: whether the model is in training mode.
        step: the optimiser step (drives keep-ratio warm-up).
        generator: the seeded random generator for this forward pass.
        batch: the input batch (camera calibration `intrinsics` `[B, V, 3, 3]`, `extrinsics`
            camera-from-ego `[B, V, 4, 4]`, `ego_pose` `[B, 4, 4]`, ...), when the model has one.
        queries: the current object queries (`x` `[B, Q, D]`, field `"ref"` `[B, Q, 3]`). At
            backbone sites these are the queries that will enter the decoder (initialised and
            propagated), so token scorers can use them from the first frame on; a detector
            that makes some queries from the backbone's output (image-lifted ones) leaves their
            slots out (`index` gives each query's position in the decoder's layout).
        memory: the detector's temporal memory (propagated queries of previous frames), if any.
        attention: at decoder sites, in `exit`, where the layer's cross-attention sampled the
            images (`AttentionTaps` of the active queries), when the strategy asks for it
            (`Strategy.wants_attention`) in a training pass; None otherwise.
    """

    kind: SiteKind
    layer: int
    spec: DetectorSpec
    training: bool = False
    step: int = 0
    generator: torch.Generator | None = None
    batch: dict[str, Any] | None = None
    queries: Stream | None = None
    memory: Any = None
    attention: AttentionTaps | None = None

    @property
    def name(self) -> str:
        """The site's name, e.g. `backbone.3`."""
        return f"{self.kind}.{self.layer}"

    @property
    def num_layers(self) -> int:
        """Number of sites of this kind."""
        return self.spec.layers(self.kind)

    @property
    def is_global(self) -> bool:
        """Whether the backbone block at this site attends globally."""
        return self.kind == "backbone" and self.layer in self.spec.global_layers


@dataclass
class SparsityState:
    """Per-forward-pass state: buffers' stashes, losses and the keep fractions seen at each site.

    The detector creates one per forward pass and hands it to every site, so strategies stay
    stateless modules and nothing hangs on the model between passes.
    """

    stash: dict[str, Any] = field(default_factory=dict)
    losses: dict[str, Tensor] = field(default_factory=dict)
    fractions: dict[str, float] = field(default_factory=dict)
    indices: dict[str, Tensor] = field(default_factory=dict)
    totals: dict[str, int] = field(default_factory=dict)
    masks: dict[str, list[Tensor]] = field(default_factory=dict)
    peak_buffer_bytes: int = 0

    def add_loss(self, name: str, value: Tensor) -> None:
        """Accumulate an auxiliary loss under `name`."""
        self.losses[name] = self.losses[name] + value if name in self.losses else value

    def record(self, ctx: SiteContext, stream: Stream) -> None:
        """Remember what fraction of the dense layout the block at `ctx` processes, and which
        original items (`stream.index`, of a layout of `stream.total`)."""
        self.fractions[ctx.name] = stream.keep_fraction
        self.indices[ctx.name] = stream.index
        self.totals[ctx.name] = stream.total

    def kept_of(self, kind: SiteKind, marked: Tensor) -> dict[str, tuple[int, int]]:
        """Per recorded site of a kind: how many of the items `marked` (`[R, total]` boolean,
        in the dense layout) its block processed, and how many are marked.

        Merged representatives (positions past the layout, ToC3D's) stand for no marked item.
        A site whose stream is joint (`join_views`: one row per sample) reads the rows of a
        sample's images side by side, as its layout holds them.
        """
        rows, width = marked.shape
        count = int(marked.sum())
        out = {}
        for name, index in self.indices.items():
            if not name.startswith(kind + "."):
                continue
            total = self.totals.get(name, width)
            if index.shape[0] * total != rows * width or total % width:
                raise ValueError(
                    f"marked: {rows} rows of {width}, but site {name} streams {index.shape[0]} "
                    f"rows of a {total}-item layout; mark the dense layout of that stream"
                )
            layout = marked.reshape(index.shape[0], total)  # a joint stream's samples
            active = marked.new_zeros(layout.shape[0], total + 1)
            active.scatter_(1, index.clamp(max=total).to(marked.device), True)
            out[name] = (int((active[:, :total] & layout).sum()), count)
        return out

    def mean_fraction(self, kind: SiteKind) -> float:
        """Mean fraction of items processed per layer of one kind (1.0 if nothing was recorded)."""
        values = [v for k, v in self.fractions.items() if k.startswith(kind + ".")]
        return sum(values) / len(values) if values else 1.0
