"""The recipe's `[model]` table: backbone, decoder, losses, input shape; presets by name."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from sparsekit.data.config import MAX_METRES
from sparsekit.eval.detection import MAX_BOXES_PER_SAMPLE
from sparsekit.model.vit import DEPTH_MAX, SIZE_MAX, ViTConfig, check_sizes

PresetName = Literal["tiny", "vit-b", "vit-l"]
PRESETS: tuple[str, ...] = ("tiny", "vit-b", "vit-l")


@dataclass
class DecoderConfig:
    """The DETR3D-style decoder and its temporal memory (`[model.decoder]`).

    Attributes:
        dim: query width D.
        layers: decoder layers (sites `decoder.0 ..`).
        heads: attention heads, in self- and cross-attention.
        ffn_dim: hidden width of the FFN.
        dropout: dropout in attention and FFN.
        points: 3D sampling points per query in the deformable cross-attention.
        offset_scale: metres of the initial ring of sampling points around a reference point.
        view_slots: cameras each sampling point reads, the first that see it (2 covers the
            overlaps of a nuScenes-like rig; more only costs time).
        num_init_queries: queries from learned anchors.
        image_queries: how many of the `num_init_queries` take their reference points from
            the images instead of their anchors: the best peaks of a per-token 2D centre head,
            lifted to 3D by its predicted depth (`proposals.py`; MV2D / Far3D style). 0 turns
            the head off (StreamPETR's queries) unless `aux_head` keeps it.
        aux_head: train the 2D centre head as an auxiliary loss even where no query is
            lifted from it (`image_queries = 0`): SToRe3D's `lambda_aux L_aux`, the 2D
            classification and regression terms on image-space targets of StreamPETR's EVA-02
            configs (its `img_roi_head`), here the centre head's heat map, depth and offset
            (`proposals.py`, weight `loss.proposal_weight`). It runs in training only then, so
            inference and its cost are the plain detector's.
        image_prior: add the centre head's class logits at an image query's peak (detached)
            to that query's class logits in every layer, so that it starts from the heat
            map's confidence and the decoder learns a correction (two-stage DETRs score their
            proposals alike).
        focal_depth: the centre head predicts depth relative to each view's focal length
            (`depth = exp(output) * fx / (W * REFERENCE_FOCAL)`, `proposals.py`): an object's
            apparent size and its ground contact fix depth only together with the focal
            length, which differs between a rig's cameras and changes with every resize the
            augmentation makes, so a head that cannot see it learns their average.
        ray_channels: the centre head also reads, per cell, where its ray points and the
            view's focal length (`proposals.camera_channels`), which crops and lenses change.
        num_propagated: memory queries of the previous frame that join the queries (top-K).
        memory_frames: frames the FIFO memory holds, each `num_propagated` queries; all but
            the newest frame are extra keys in self-attention.
        denoise: add denoising queries (noised ground truth) in training.
        dn_groups: denoising groups.
        dn_noise: box noise scale (fraction of box size) of the denoising queries.
    """

    dim: int = 256
    layers: int = 6
    heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    points: int = 4
    offset_scale: float = 1.0
    view_slots: int = 2
    num_init_queries: int = 644
    image_queries: int = 0
    aux_head: bool = False
    image_prior: bool = False
    focal_depth: bool = False
    ray_channels: bool = False
    num_propagated: int = 256
    memory_frames: int = 4
    denoise: bool = False
    dn_groups: int = 10
    dn_noise: float = 1.0

    @property
    def num_queries(self) -> int:
        """Queries entering the decoder: initialised + propagated."""
        return self.num_init_queries + self.num_propagated

    def validate(self) -> None:
        for key in (
            "dim",
            "layers",
            "heads",
            "ffn_dim",
            "points",
            "num_init_queries",
            "memory_frames",
            "view_slots",
            "dn_groups",
        ):
            if getattr(self, key) < 1:
                raise ValueError(f"{key}: {getattr(self, key)} is below 1; use a positive integer")
        check_sizes(self, ("layers",), DEPTH_MAX)
        sizes = ("dim", "heads", "ffn_dim", "points", "num_init_queries", "num_propagated")
        check_sizes(self, (*sizes, "memory_frames", "view_slots", "dn_groups"), SIZE_MAX)
        if not 0 <= self.image_queries <= self.num_init_queries:
            raise ValueError(
                f"image_queries: {self.image_queries} is outside [0, num_init_queries = "
                f"{self.num_init_queries}]"
            )
        if self.num_propagated < 0:
            raise ValueError(f"num_propagated: {self.num_propagated} is negative; use 0 or more")
        if self.dim % self.heads:
            raise ValueError(f"heads: {self.heads} does not divide dim {self.dim}; use a divisor")
        if self.dim % 2:
            raise ValueError(f"dim: {self.dim} is odd; the 3D sine embedding needs an even width")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: {self.dropout} is outside [0, 1)")
        if self.dn_noise < 0:  # the noise is symmetric: a negative scale hides a sign slip
            raise ValueError(
                f"dn_noise: {self.dn_noise} is negative; give the noise as a fraction of the "
                "box size, 0 or more, e.g. 1.0"
            )
        if abs(self.offset_scale) > MAX_METRES:
            # The ring is a float32 bias: beyond float32 it is infinite, and any ring far
            # beyond the map samples nothing (the first step's gradients were NaN).
            raise ValueError(
                f"offset_scale: {self.offset_scale} is beyond any map; give metres of at most "
                f"{MAX_METRES:,.0f}, e.g. 1.0"
            )


# DETR3D's L1 weights of the encoded box: velocity at a fifth.
DETR3D_CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)


@dataclass
class LossConfig:
    """Loss weights and Hungarian matching costs (`[model.loss]`), StreamPETR's by default.

    Attributes:
        cls_weight: focal classification loss weight.
        l1_weight: L1 box regression loss weight.
        focal_alpha, focal_gamma: focal loss parameters (loss and matching cost).
        match_cls: weight of the focal cost in matching.
        match_l1: weight of the L1 cost (encoded boxes without velocity) in matching.
        code_weights: per-coordinate L1 weights of the encoded box
            `[x, y, z, log l, log w, log h, sin, cos, vx, vy]`: StreamPETR's doubles x and y
            and weighs velocity fully (DETR3D's, `DETR3D_CODE_WEIGHTS`, has 0.2 on velocity).
        dn_weight: weight of the denoising losses relative to the matched ones.
        proposal_weight: weight of the image-lifted queries' centre-head losses (heat map,
            depth, offset; only with `decoder.image_queries`).
        skip_unseen: train only on boxes that some camera sees (`num_pts > 0` in the batch),
            as StreamPETR trains on boxes with lidar or radar points; the evaluation drops
            the others too, and a box no image shows cannot be learnt from the images.
    """

    cls_weight: float = 2.0
    l1_weight: float = 0.25
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match_cls: float = 2.0
    match_l1: float = 0.25
    code_weights: tuple[float, ...] = (2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    dn_weight: float = 1.0
    proposal_weight: float = 1.0
    skip_unseen: bool = True

    def validate(self) -> None:
        if len(self.code_weights) != 10:
            raise ValueError(
                f"code_weights: {len(self.code_weights)} values; give 10, one per encoded "
                "coordinate [x, y, z, log l, log w, log h, sin, cos, vx, vy]"
            )
        for key in (
            "cls_weight",
            "l1_weight",
            "match_cls",
            "match_l1",
            "dn_weight",
            "proposal_weight",
        ):
            if getattr(self, key) < 0:
                raise ValueError(f"{key}: {getattr(self, key)} is negative; use 0 or more")
        if any(w < 0 for w in self.code_weights):
            # A negative weight rewards a box error: the loss falls without bound.
            raise ValueError(
                f"code_weights: {list(self.code_weights)} has a negative weight; use weights >= 0"
            )
        if not 0 <= self.focal_alpha <= 1:
            raise ValueError(
                f"focal_alpha: {self.focal_alpha} is outside [0, 1] (the weight of positives, "
                "1 - alpha that of negatives); use e.g. 0.25"
            )
        if self.focal_gamma < 0:
            raise ValueError(
                f"focal_gamma: {self.focal_gamma} is negative (it would weigh the easy examples "
                "most); use 0 or more, e.g. 2"
            )


@dataclass
class DetectorConfig:
    """The whole detector (`[model]`): input shape, backbone, pyramid, decoder, losses.

    Attributes:
        image_size: (H, W) of every camera image, multiples of the ViT's patch size.
        views: cameras per sample.
        pc_range: detection range `(x0, y0, z0, x1, y1, z1)` in metres, ego frame.
        fpn_dim: channels of the feature pyramid.
        fpn_scales: pyramid levels, as resolutions relative to the ViT's stride-16 map (powers
            of two: 2.0 is stride 8); the decoder samples all of them.
        max_boxes: boxes per sample kept by post-processing.
        nms_radius: metres of the class-wise circle NMS on box centres before the best
            `max_boxes` are kept (`postprocess.circle_nms`); 0 for none (DETR3D's and
            StreamPETR's NMS-free output).
        vit: the ViT backbone (`[model.vit]`).
        decoder: the decoder and its memory.
        loss: loss weights and matching costs.
    """

    image_size: tuple[int, int] = (320, 800)
    views: int = 6
    pc_range: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    fpn_dim: int = 256
    fpn_scales: tuple[float, ...] = (2.0, 1.0, 0.5, 0.25)
    max_boxes: int = 300
    nms_radius: float = 0.0
    vit: ViTConfig = field(default_factory=lambda: ViTConfig.preset("vit-b"))
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    @classmethod
    def preset(cls, name: str) -> DetectorConfig:
        """The named preset: `tiny` (two CPU cores), `vit-b` or `vit-l` (the paper's)."""
        if name == "tiny":
            return cls(
                image_size=(128, 352),
                fpn_dim=128,
                # One stride-16 level and two points per query: a step costs 0.23 s instead
                # of 0.35 s, and half as many steps again in 30 minutes beat the finer
                # sampling (mAP 0.180 against 0.152, `checkpoints/README.md`).
                fpn_scales=(1.0,),
                # Its image-lifted, anchored and memory queries often find one object twice,
                # about a metre apart: NMS within 1.5 m lifts the shipped checkpoint's mAP
                # from 0.228 to 0.248 (`checkpoints/README.md`).
                nms_radius=1.5,
                vit=ViTConfig.preset("tiny"),
                decoder=DecoderConfig(
                    dim=128,
                    layers=3,
                    heads=4,
                    ffn_dim=512,
                    dropout=0.0,
                    points=2,
                    num_init_queries=200,
                    image_queries=100,
                    image_prior=True,
                    # Depth relative to the focal length, and each cell's ray as input: mAP
                    # 0.198 against 0.180 after 30 minutes' training (`checkpoints/README.md`).
                    focal_depth=True,
                    ray_channels=True,
                    num_propagated=100,
                    memory_frames=2,
                ),
                # The shipped checkpoint's weights: StreamPETR's scored mAP 0.231 against
                # 0.248 in 30 minutes' training (`checkpoints/README.md`).
                loss=LossConfig(code_weights=DETR3D_CODE_WEIGHTS),
            )
        if name in ("vit-b", "vit-l"):
            # StreamPETR's training: 10 denoising groups at noise scale 1.0.
            return cls(vit=ViTConfig.preset(name), decoder=DecoderConfig(denoise=True))
        raise ValueError(f"preset: {name!r} is unknown; valid presets: {', '.join(PRESETS)}")

    def validate(self) -> None:
        h, w = self.image_size
        p = self.vit.patch
        if h <= 0 or w <= 0 or h % p or w % p:
            raise ValueError(
                f"image_size: {list(self.image_size)} is not a positive multiple of the patch "
                f"size {p} per side; use e.g. [128, 352] or [320, 800]"
            )
        if self.views < 1:
            raise ValueError(f"views: {self.views} is below 1; use the number of cameras, e.g. 6")
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        if len(self.pc_range) != 6 or any(a >= b for a, b in zip(lo, hi, strict=False)):
            raise ValueError(
                f"pc_range: {list(self.pc_range)} is not [x0, y0, z0, x1, y1, z1] with each "
                "minimum below its maximum"
            )
        if not self.fpn_scales or any(
            s <= 0 or not math.log2(s).is_integer() for s in self.fpn_scales
        ):
            raise ValueError(
                f"fpn_scales: {list(self.fpn_scales)} must be powers of two, e.g. [2, 1, 0.5]"
            )
        if min(self.fpn_scales) < 1 / SIZE_MAX:
            # A level is the stride-16 map pooled by 1 / scale: below 2^-1023 that factor is
            # no float, and far above it every level is one cell already.
            raise ValueError(
                f"fpn_scales: {list(self.fpn_scales)} has a level {min(self.fpn_scales):g} "
                f"coarser than any token grid; use scales of at least 1/{SIZE_MAX:,} "
                "(2^-16), e.g. [2, 1, 0.5]"
            )
        if any(abs(v) > MAX_METRES for v in self.pc_range):
            raise ValueError(
                f"pc_range: {list(self.pc_range)} has a bound beyond any map; give metres of "
                f"magnitude at most {MAX_METRES:,.0f}"
            )
        if not 1 <= self.max_boxes <= MAX_BOXES_PER_SAMPLE:
            # More would make a submission the evaluation refuses, after the whole split ran.
            raise ValueError(
                f"max_boxes: {self.max_boxes} is outside [1, {MAX_BOXES_PER_SAMPLE}]; nuScenes "
                f"allows up to {MAX_BOXES_PER_SAMPLE} boxes per sample"
            )
        if not (math.isfinite(self.nms_radius) and self.nms_radius >= 0):
            raise ValueError(
                f"nms_radius: {self.nms_radius} is not a distance; give metres >= 0 (0: no NMS)"
            )
        self.vit.validate()
        self.decoder.validate()
        self.loss.validate()
        # An upsampling level halves the ViT's width at each doubling of the resolution.
        up = max(self.fpn_scales)
        if up > 1 and (up > SIZE_MAX or self.vit.dim % round(up)):
            raise ValueError(
                f"fpn_scales: {list(self.fpn_scales)} upsamples by {up:g}, halving "
                f"vit.dim {self.vit.dim} at each doubling; use scales up to "
                f"{self.vit.dim & -self.vit.dim} (the largest power of two dividing vit.dim)"
            )
        grid = (h // p) * (w // p)
        if self.decoder.image_queries > self.views * grid:
            raise ValueError(
                f"decoder.image_queries: {self.decoder.image_queries} exceeds the "
                f"{self.views * grid} image tokens a sample has ({self.views} views of "
                f"{h // p}x{w // p}); use at most that many"
            )
        check_sizes(self, ("fpn_dim",), SIZE_MAX)
        if self.fpn_dim < 1 or self.fpn_dim % self.decoder.heads:
            raise ValueError(
                f"fpn_dim: {self.fpn_dim} is not a positive multiple of decoder.heads "
                f"{self.decoder.heads} (each head samples its share of the channels); use e.g. "
                f"{self.decoder.heads * max(1, 256 // self.decoder.heads)}"
            )


__all__ = [
    "DETR3D_CODE_WEIGHTS",
    "PRESETS",
    "DecoderConfig",
    "DetectorConfig",
    "LossConfig",
    "PresetName",
]
