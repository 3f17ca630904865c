"""The shared detector: sparse-aware ViT, feature pyramid, DETR3D-style decoder, query memory.

`Detector.forward` runs one frame of a batch of scenes. It builds the decoder's queries first
(learned anchors plus the queries propagated from the previous frame), so that every site, in
the backbone as in the decoder, hands the strategy the queries and the temporal memory. After
decoding it pushes the frame's top-K queries into the memory.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError
from sparsekit.model.boxes import VELOCITY, denormalize_points, encode_boxes, normalize_points
from sparsekit.model.config import DetectorConfig
from sparsekit.model.decoder import Decoder, LayerOutput, MemoryKeys, PointEmbedding
from sparsekit.model.deformable import Cameras
from sparsekit.model.fpn import SimpleFeaturePyramid
from sparsekit.model.losses import (
    Targets,
    denoise_loss,
    denoise_queries,
    mean_box_count,
    set_loss,
)
from sparsekit.model.memory import MemoryState, MotionNorm, QueryMemory
from sparsekit.model.postprocess import submission_boxes, top_boxes
from sparsekit.model.proposals import (
    FOCAL_PRIOR_LOGIT,
    ProposalHead,
    Proposals,
    ProposalTargets,
    lift_proposals,
    proposal_losses,
    proposal_targets,
)
from sparsekit.model.vit import SparseViT
from sparsekit.sparsity import DetectorSpec, SiteContext, SparsityState, Strategy, Stream
from sparsekit.sparsity.site import SiteKind
from sparsekit.sparsity.strategy import StrategyConfig
from sparsekit.sparsity.stream import gather_rows

# ImageNet statistics: the ViT expects normalised pixels; batches carry [0, 1].
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


@dataclass
class Denoising:
    """The denoising queries of a training pass and what they should predict.

    Attributes:
        labels: `[B, E]` class ids, -1 for negatives, -2 for padding.
        boxes: `[B, E, 10]` encoded ground truth of each query.
        layers: per decoder layer, the queries' predictions.
    """

    labels: Tensor
    boxes: Tensor
    layers: list[LayerOutput] = field(default_factory=list)


@dataclass
class DetectorOutput:
    """One forward pass.

    Attributes:
        layers: per decoder layer, predictions for the queries that layer processed (with
            their positions in the dense query layout).
        logits: `[B, Q, K]` final class logits of the complete query set.
        boxes: `[B, Q, 10]` final encoded boxes (ego frame) of the complete query set.
        queries: the complete query stream after the decoder (fields `ref`, `logits`, `boxes`,
            `context`; see `decoder.py`).
        state: the pass's sparsity state (strategy losses, keep fractions, buffers).
        memory: the temporal memory as this frame read it.
        denoising: denoising queries and their predictions (training with `denoise` only).
        proposals: the 2D centre head's predictions (with `decoder.image_queries`, or
            `aux_head` in training).
        features: `[B * V, C, h, w]` the backbone's output in the dense layout (what the
            pyramid and the centre head read).
    """

    layers: list[LayerOutput]
    logits: Tensor
    boxes: Tensor
    queries: Stream
    state: SparsityState
    memory: MemoryState
    denoising: Denoising | None = None
    proposals: Proposals | None = None
    features: Tensor | None = None


@dataclass
class ImageOutputs:
    """What the detector computes per image before its decoder (`Detector.image_outputs`).

    Attributes:
        features: `[B * V, C, h, w]` the backbone's output in the dense layout.
        proposals: the centre head's predictions (with `decoder.image_queries` or `aux_head`).
    """

    features: Tensor
    proposals: Proposals | None


class Detector(nn.Module):
    """ViT backbone, simple feature pyramid, decoder with temporal memory, losses, outputs.

    Args:
        cfg: the `[model]` table.
        strategy: the sparsity strategy called at every site; None runs dense.
    """

    def __init__(self, cfg: DetectorConfig, strategy: Strategy | None = None) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        dec = cfg.decoder
        self.num_classes = len(DETECTION_CLASSES)
        self.backbone = SparseViT(cfg.vit)
        self.spec = DetectorSpec(
            **self.backbone.spec_fields(cfg.image_size),
            views=cfg.views,
            decoder_layers=dec.layers,
            decoder_dim=dec.dim,
            num_queries=dec.num_queries,
            pc_range=tuple(cfg.pc_range),
        )
        self.fpn = SimpleFeaturePyramid(
            cfg.vit.dim, cfg.fpn_dim, tuple(cfg.fpn_scales), in_stride=cfg.vit.patch
        )
        self.decoder = Decoder(
            dec, cfg.fpn_dim, cfg.views, len(cfg.fpn_scales), self.num_classes, cfg.pc_range
        )
        # Anchors and the first frame's stand-ins for propagated queries, normalised to the range.
        # Both are trained (StreamPETR freezes its pseudo reference points at their random start).
        self.anchors = nn.Parameter(torch.rand(dec.num_init_queries, 3))
        self.pseudo_anchors = nn.Parameter(torch.rand(dec.num_propagated, 3))
        self.query_init = PointEmbedding(dec.dim)
        self.proposals = (
            ProposalHead(
                cfg.vit.dim, cfg.fpn_dim, self.num_classes, dec.focal_depth, dec.ray_channels
            )
            if dec.image_queries > 0 or dec.aux_head
            else None
        )
        self.proposal_embed = nn.Linear(cfg.vit.dim, dec.dim) if dec.image_queries > 0 else None
        self.motion = MotionNorm(dec.dim)
        self.memory = QueryMemory(dec.dim, dec.num_propagated, dec.memory_frames)
        self.strategy = strategy if strategy is not None else Strategy(StrategyConfig(), self.spec)
        self.register_buffer("pixel_mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def reset_memory(self) -> None:
        """Forget the temporal memory (before evaluating a new split, say)."""
        self.memory.reset()

    def validate_batch(self, batch: Mapping[str, Any]) -> None:
        """Raise `UserError` naming the field, what was expected and what came."""
        check_batch(batch, self.cfg.views, self.cfg.image_size)

    def initial_queries(self, memory: MemoryState) -> tuple[Stream, MemoryKeys | None]:
        """The queries entering the decoder and the older memory as extra keys.

        Queries: `num_init_queries` from learned anchors, content `MLP(PE(anchor))`, then
        `num_propagated` from the previous frame (motion-modulated embeddings at their moved
        reference points; empty slots take a learned anchor, as StreamPETR's pseudo points).
        """
        b = memory.x.shape[0]
        pc = self.cfg.pc_range
        k = self.cfg.decoder.num_propagated
        anchors = torch.cat([self.anchors, self.pseudo_anchors]).clamp(0.0, 1.0)
        content = self.query_init(anchors).expand(b, -1, -1)  # [B, Q, D]
        ref = denormalize_points(anchors, pc).expand(b, -1, -1)  # [B, Q, 3]
        if k:
            newest = memory.newest(k)
            n0 = self.cfg.decoder.num_init_queries
            valid = newest.valid.unsqueeze(-1)
            prop_x = torch.where(valid, self.motion(newest), content[:, n0:])
            prop_ref = torch.where(valid, newest.ref, ref[:, n0:])
            content = torch.cat([content[:, :n0], prop_x], 1)
            ref = torch.cat([ref[:, :n0], prop_ref], 1)
        queries = Stream.dense(content, {"ref": ref})
        older = memory.older(k)
        if older.size == 0:
            return queries, None
        keys = MemoryKeys(
            x=self.motion(older), pos=self.decoder.position_of(older.ref), valid=older.valid
        )
        return queries, keys

    def forward(
        self, batch: Mapping[str, Any], step: int = 0, generator: torch.Generator | None = None
    ) -> DetectorOutput:
        """Detect in one frame per batch element, and update the temporal memory.

        Args:
            batch: see `sparsekit.data.batch`; needs images and calibration, `ego_pose`,
                `timestamp`, `scene`, `frame` (and `boxes`, `labels` in training with
                denoising).
            step: the optimiser step (drives the strategy's keep-ratio warm-up).
            generator: seeded randomness for routers and denoising noise.
        """
        self.validate_batch(batch)
        images = self.normalised_images(batch)
        memory = self.memory.read(batch)
        queries, keys = self.initial_queries(memory)
        state = SparsityState()
        plain_batch = dict(batch)

        def site(kind: SiteKind, i: int, stream: Stream) -> SiteContext:
            return SiteContext(
                kind=kind, layer=i, spec=self.spec, training=self.training, step=step,
                generator=generator, batch=plain_batch, queries=stream, memory=memory,
            )  # fmt: skip

        # The backbone's sites see the queries that exist before the backbone runs: anchors and
        # propagated ones. The first `image_queries` slots are only placeholders until the
        # image-lifted queries, made from the backbone's output, take them.
        early = self.queries_before_backbone(queries)

        def backbone_site(i: int) -> SiteContext:
            return site("backbone", i, early)

        def decoder_site(i: int, stream: Stream) -> SiteContext:
            return site("decoder", i, stream)

        features = self.backbone(images, self.strategy, state, backbone_site)
        levels = self.fpn(features)
        cams = self.cameras(batch)
        proposals = None
        lifts = self.cfg.decoder.image_queries > 0
        if self.proposals is not None and (lifts or self.training):
            proposals = self.proposals(features, self.cfg.views, self.cfg.vit.patch, cams)
        if proposals is not None and lifts:
            # From here on the first `image_queries` stand where the images show objects.
            queries = self.image_queries(queries, proposals, cams, features)
        dn = self._denoising(batch, generator) if self.training else None
        extra, extra_mask = dn[0] if dn is not None else (None, None)
        layers, final, extra_out = self.decoder(
            queries, keys, levels, cams, self.strategy, state, decoder_site, extra, extra_mask
        )
        logits, boxes = final.fields["logits"], final.fields["boxes"]
        self.memory.push(final.x, final.fields["ref"], boxes[..., VELOCITY], logits, batch)
        denoising = None
        if dn is not None:
            denoising = dn[1]
            denoising.layers = extra_out
        return DetectorOutput(
            layers, logits, boxes, final, state, memory, denoising, proposals, features
        )

    def queries_before_backbone(self, queries: Stream) -> Stream:
        """The queries the backbone's sites hand a strategy: without the slots that the
        image-lifted queries take after the backbone (their dense positions stay in `index`,
        so what a strategy says of slot j is of the query the decoder then has at j)."""
        n = self.cfg.decoder.image_queries
        if not n:
            return queries
        b = queries.x.shape[0]
        keep = torch.arange(n, queries.count, device=queries.x.device).expand(b, -1)
        return queries.gather(keep)

    def normalised_images(self, batch: Mapping[str, Any]) -> Tensor:
        """The batch's camera images as the backbone takes them, `[B * V, 3, H, W]`."""
        images = batch["images"].flatten(0, 1).float()
        return (images - self.pixel_mean) / self.pixel_std

    def image_outputs(self, batch: Mapping[str, Any]) -> ImageOutputs:
        """The backbone's features and the centre head's predictions by the plain dense path
        (no strategy, no decoder, the temporal memory untouched): a distilling strategy's
        teacher."""
        self.validate_batch(batch)
        features = self.backbone.forward_dense(self.normalised_images(batch))
        proposals = None
        if self.proposals is not None:
            cams = self.cameras(batch)
            proposals = self.proposals(features, self.cfg.views, self.cfg.vit.patch, cams)
        return ImageOutputs(features, proposals)

    def image_queries(
        self, queries: Stream, proposals: Proposals, cams: Cameras, features: Tensor
    ) -> Stream:
        """Queries whose first `image_queries` take the lifted heat-map peaks as reference
        points; their content is `MLP(PE(p))` of the new point plus a projection of the peak
        token's feature (`features` `[B * V, C, h, w]`, the backbone's map)."""
        n = self.cfg.decoder.image_queries
        pc = self.cfg.pc_range
        points, _, flat = lift_proposals(proposals, cams, n, pc)
        b = points.shape[0]
        tokens = features.flatten(2).transpose(1, 2).reshape(b, -1, features.shape[1])
        assert self.proposal_embed is not None
        content = self.query_init(normalize_points(points, pc).clamp(0.0, 1.0))
        content = content + self.proposal_embed(gather_rows(tokens, flat))
        x = torch.cat([content, queries.x[:, n:].expand(b, -1, -1)], 1)
        ref = torch.cat([points, queries.fields["ref"][:, n:].expand(b, -1, -1)], 1)
        fields = {**queries.fields, "ref": ref}
        if self.cfg.decoder.image_prior:
            picked = gather_rows(proposals.logits.detach().flatten(1, 2), flat)
            # Relative to the heads' 1% start, so an untrained heat map shifts nothing.
            prior = x.new_zeros(b, x.shape[1], picked.shape[-1])
            prior[:, :n] = picked - FOCAL_PRIOR_LOGIT
            fields["score_prior"] = prior
        return Stream.dense(x, fields)

    def _denoising(
        self, batch: Mapping[str, Any], generator: torch.Generator | None
    ) -> tuple[tuple[Stream, Tensor], Denoising] | None:
        """Denoising queries (noised ground truth) when the config asks for them."""
        dec = self.cfg.decoder
        if not dec.denoise:
            return None
        targets = self.targets(batch)
        made = denoise_queries(
            targets, dec.dn_groups, dec.dn_noise, self.cfg.pc_range, generator, dec.num_queries
        )
        if made is None:
            return None
        ref, labels, target_boxes, group_mask = made
        x = self.query_init(normalize_points(ref, self.cfg.pc_range).clamp(0.0, 1.0))
        return (Stream.dense(x, {"ref": ref}), group_mask), Denoising(labels, target_boxes)

    def targets(self, batch: Mapping[str, Any], masks: list[Tensor] | None = None) -> list[Targets]:
        """Ground truth per sample that the losses train on (`target_masks`, unless the masks
        are given), encoded."""
        if masks is None:
            masks = self.target_masks(batch)
        out = []
        for keep, boxes, labels in zip(masks, batch["boxes"], batch["labels"], strict=True):
            boxes = boxes[keep].float().to(self.anchors.device)
            labels = labels[keep].long().to(self.anchors.device)
            out.append(Targets(labels=labels, boxes=encode_boxes(boxes)))
        return out

    def cameras(self, batch: Mapping[str, Any]) -> Cameras:
        """The batch's calibration for the decoder and the centre head."""
        return Cameras(
            batch["intrinsics"].float(), batch["extrinsics"].float(), self.cfg.image_size
        )

    def target_masks(self, batch: Mapping[str, Any]) -> list[Tensor]:
        """Per sample, which of the batch's boxes are training targets: centre inside the
        detection range and, with `loss.skip_unseen`, seen by some camera (`num_pts > 0`)."""
        if "boxes" not in batch or "labels" not in batch:
            raise UserError(
                "the batch has no 'boxes'/'labels'; training needs ground truth", key="boxes"
            )
        masks = []
        for i, boxes in enumerate(batch["boxes"]):
            keep = self.inside_range(boxes)
            if self.cfg.loss.skip_unseen and "num_pts" in batch:
                keep = keep & (torch.as_tensor(batch["num_pts"][i]) > 0)
            masks.append(keep)
        return masks

    def centre_targets(
        self, batch: Mapping[str, Any], masks: list[Tensor] | None = None
    ) -> ProposalTargets:
        """What the centre head should predict on the backbone's token grid, from the boxes
        that `masks` (default `target_masks`) keep."""
        if masks is None:
            masks = self.target_masks(batch)
        boxes = [b[m] for b, m in zip(batch["boxes"], masks, strict=True)]
        labels = [c[m] for c, m in zip(batch["labels"], masks, strict=True)]
        cams, stride = self.cameras(batch), self.cfg.vit.patch
        return proposal_targets(boxes, labels, cams, self.spec.grid, stride, self.num_classes)

    def inside_range(self, boxes: Tensor) -> Tensor:
        """Which boxes `[M, 9]` have their centre inside the detection range (in x and y)."""
        pc = self.cfg.pc_range
        x, y = boxes[:, 0], boxes[:, 1]
        return (x >= pc[0]) & (x <= pc[3]) & (y >= pc[1]) & (y <= pc[4])

    def losses(
        self,
        out: DetectorOutput,
        batch: Mapping[str, Any],
        teacher: ImageOutputs | None = None,
    ) -> dict[str, Tensor]:
        """Weighted loss terms; `"loss"` is their sum.

        Every decoder layer but the last is supervised on the queries it processed
        (`layer<i>.cls`, `layer<i>.l1`); the final predictions of the complete query set take
        the last layer's place (`cls`, `l1`), so queries a strategy set aside are supervised by
        what they finally predict. Strategy losses come from `strategy.losses(state, targets)`
        with targets `{"batch", "output", "gt": list[Targets], "matches": per sample
        (query positions, gt positions) of the final matching, "gt_inside": per sample the
        boolean mask of the batch's boxes that made "gt" (`target_masks`)}`, and `"teacher"`:
        `teacher`, the frozen dense detector's `image_outputs` on the same batch, for
        strategies that set `wants_teacher` (None otherwise).
        """
        masks = self.target_masks(batch)
        gt = self.targets(batch, masks)
        num_gt = mean_box_count(gt)  # averaged over the processes of a distributed run
        cfg = self.cfg.loss
        terms: dict[str, Tensor] = {}
        for i, layer in enumerate(out.layers[:-1]):
            losses, _ = set_loss(layer.logits, layer.boxes, gt, cfg, num_gt)
            terms.update({f"layer{i}.{k}": v for k, v in losses.items()})
        final, matches = set_loss(out.logits, out.boxes, gt, cfg, num_gt)
        terms.update(final)
        if out.denoising is not None:
            dn = out.denoising
            for i, layer in enumerate(dn.layers):
                losses = denoise_loss(layer.logits, layer.boxes, dn.labels, dn.boxes, cfg)
                terms.update({f"layer{i}.{k}": v for k, v in losses.items()})
        if out.proposals is not None:
            goal = self.centre_targets(batch, masks)
            terms.update(proposal_losses(out.proposals, goal, cfg.proposal_weight))
        targets = {"batch": batch, "output": out, "gt": gt, "matches": matches,
                   "gt_inside": masks, "teacher": teacher}  # fmt: skip
        for name, value in self.strategy.losses(out.state, targets).items():
            terms[f"strategy.{name}"] = value
        terms["loss"] = torch.stack([v for v in terms.values()]).sum()
        return terms

    @torch.no_grad()
    def predict(
        self, out: DetectorOutput, batch: Mapping[str, Any], max_boxes: int = 300
    ) -> list[list[dict[str, Any]]]:
        """The best `max_boxes` boxes of each sample as nuScenes submission dicts (global frame)."""
        results = []
        for i in range(out.logits.shape[0]):
            scores, labels, boxes = top_boxes(
                out.logits[i], out.boxes[i], max_boxes, self.cfg.nms_radius
            )
            results.append(
                submission_boxes(scores, labels, boxes, batch["ego_pose"][i],
                                 batch["sample_token"][i])
            )  # fmt: skip
        return results

    def load_state_dict(
        self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
    ) -> Any:
        """As `nn.Module.load_state_dict`, but a checkpoint of another architecture raises
        `UserError` naming the first differences, before any weight is copied."""
        if strict:
            own = self.state_dict()
            missing = [k for k in own if k not in state_dict]
            unexpected = [k for k in state_dict if k not in own]
            shapes = [
                f"{k}: checkpoint {list(state_dict[k].shape)}, model {list(v.shape)}"
                for k, v in own.items()
                if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
            ]
            if missing or unexpected or shapes:
                parts = []
                if shapes:
                    parts.append(f"{len(shapes)} shape mismatches (first: {shapes[0]})")
                if missing:
                    parts.append(f"{len(missing)} missing keys (first: {missing[0]})")
                if unexpected:
                    parts.append(f"{len(unexpected)} unexpected keys (first: {unexpected[0]})")
                raise UserError(
                    "checkpoint does not fit this detector's architecture: "
                    + "; ".join(parts)
                    + "; was it trained with another [model] preset or settings?",
                    key="checkpoint",
                )
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


# Fields every forward pass reads, and what each must look like.
_REQUIRED = ("images", "intrinsics", "extrinsics", "ego_pose", "timestamp", "scene", "frame",
             "sample_token")  # fmt: skip


def check_batch(batch: Mapping[str, Any], views: int, image_size: tuple[int, int]) -> None:
    """Raise `UserError` if a batch does not fit a detector for `views` cameras of `image_size`."""
    missing = [k for k in _REQUIRED if k not in batch]
    if missing:
        raise UserError(
            f"the batch has no {missing[0]!r}; expected fields {', '.join(_REQUIRED)}, "
            f"got {', '.join(sorted(batch)) or 'none'}",
            key=missing[0],
        )
    images = batch["images"]
    h, w = image_size
    if not isinstance(images, Tensor) or images.dim() != 5 or images.shape[2] != 3:
        got = list(images.shape) if isinstance(images, Tensor) else type(images).__name__
        raise UserError(f"expected a tensor [B, {views}, 3, {h}, {w}], got {got}", key="images")
    b = images.shape[0]
    if images.shape[1] != views:
        raise UserError(
            f"expected {views} camera views, got {images.shape[1]} (shape {list(images.shape)})",
            key="images",
        )
    if tuple(images.shape[-2:]) != (h, w):
        raise UserError(
            f"expected images of {h}x{w} pixels (the model's image_size), got "
            f"{images.shape[-2]}x{images.shape[-1]}",
            key="images",
        )
    shapes = {
        "intrinsics": (b, views, 3, 3),
        "extrinsics": (b, views, 4, 4),
        "ego_pose": (b, 4, 4),
        "timestamp": (b,),
        "frame": (b,),
    }
    for key, shape in shapes.items():
        value = batch[key]
        found = tuple(value.shape) if isinstance(value, Tensor) else None
        if found != shape:
            raise UserError(
                f"expected a tensor of shape {list(shape)}, got "
                f"{list(found) if found is not None else type(value).__name__}",
                key=key,
            )
    for key in ("scene", "sample_token"):
        if len(batch[key]) != b:
            raise UserError(
                f"expected {b} entries (one per sample), got {len(batch[key])}", key=key
            )
    for key in ("boxes", "labels"):
        if key in batch and len(batch[key]) != b:
            raise UserError(f"expected {b} per-sample tensors, got {len(batch[key])}", key=key)


__all__ = ["Denoising", "Detector", "DetectorOutput", "check_batch"]
