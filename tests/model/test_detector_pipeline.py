"""The assembled detector: forward, losses, backward and predictions, dense and sparse."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data.cameras import nuscenes_rig
from sparsekit.model.config import DetectorConfig
from sparsekit.model.detector import Detector
from sparsekit.model.proposals import REFERENCE_FOCAL
from sparsekit.sparsity import (
    ComposedStrategy,
    ExplicitSchedule,
    KeepSchedule,
    SiteContext,
    SparsityState,
    StoreBuffer,
    Strategy,
    StrategyConfig,
    Stream,
    StreamPolicy,
    TopKRouter,
)

H, W, VIEWS = 64, 176, 6


def small_config(**decoder: object) -> DetectorConfig:
    """The tiny preset at 64x176 with fewer queries, so a test pass takes a fraction of a second."""
    cfg = DetectorConfig.preset("tiny")
    vit = replace(cfg.vit, depth=4, global_layers=(1, 3))
    dec = replace(cfg.decoder, dim=64, ffn_dim=128, num_init_queries=40, num_propagated=20,
                  image_queries=20, **decoder)  # fmt: skip
    return replace(cfg, image_size=(H, W), fpn_dim=64, vit=vit, decoder=dec)


def make_batch(b: int = 2, frame: int = 0, t: float = 0.0, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    rig = nuscenes_rig(H, W)
    boxes = [
        torch.tensor([[12.0, 1.0, 0.8, 4.5, 1.9, 1.6, 0.2, 2.0, 0.0],
                      [-8.0, -4.0, 0.9, 0.6, 0.6, 1.7, 1.0, 0.0, 0.0]]),
        torch.tensor([[20.0, -6.0, 1.5, 10.0, 2.9, 3.2, -0.4, 0.0, 0.0]]),
    ][:b]  # fmt: skip
    ego_pose = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
    ego_pose[:, 0, 3] = 100.0 + 5.0 * t
    return {
        "images": torch.rand(b, VIEWS, 3, H, W, generator=gen),
        "intrinsics": torch.tensor(rig.intrinsics, dtype=torch.float32).expand(b, -1, -1, -1),
        "extrinsics": torch.tensor(rig.cam_from_ego, dtype=torch.float32).expand(b, -1, -1, -1),
        "ego_pose": ego_pose,
        "timestamp": torch.full((b,), t, dtype=torch.float64),
        "scene": [f"scene-{i}" for i in range(b)],
        "frame": torch.full((b,), frame),
        "sample_token": [f"token-{frame}-{i}" for i in range(b)],
        "boxes": boxes,
        "labels": [torch.tensor([0, 5]), torch.tensor([2])][:b],
    }


def core_sparse_strategy(detector: Detector) -> ComposedStrategy:
    """Top-k store-reactivate on both streams, from the core parts only (scores all equal)."""
    spec = detector.spec
    strategy = ComposedStrategy(StrategyConfig(), spec)
    last_block = spec.backbone_layers - 1
    strategy.policies["backbone"] = StreamPolicy(
        None, TopKRouter(), StoreBuffer(),
        KeepSchedule(ExplicitSchedule({1: 0.7, 2: 0.5}), reactivate_at=last_block),
    )  # fmt: skip
    strategy.policies["decoder"] = StreamPolicy(
        None, TopKRouter(), StoreBuffer(),
        KeepSchedule(ExplicitSchedule({1: 0.5}), reactivate_at=spec.decoder_layers - 1),
    )  # fmt: skip
    return strategy


def assert_submission_boxes(preds: list[list[dict]], batch: dict, max_boxes: int) -> None:
    assert len(preds) == len(batch["sample_token"])
    for sample, token in zip(preds, batch["sample_token"], strict=True):
        assert 0 < len(sample) <= max_boxes
        scores = [box["detection_score"] for box in sample]
        assert scores == sorted(scores, reverse=True)
        for box in sample:
            assert box["sample_token"] == token
            assert len(box["translation"]) == 3 and len(box["size"]) == 3
            assert len(box["rotation"]) == 4 and len(box["velocity"]) == 2
            assert math.isclose(sum(q * q for q in box["rotation"]), 1.0, rel_tol=1e-6)
            assert all(s > 0 for s in box["size"])
            assert box["detection_name"] in DETECTION_CLASSES
            assert 0.0 <= box["detection_score"] <= 1.0
            assert isinstance(box["attribute_name"], str)
            assert all(math.isfinite(v) for v in box["translation"] + box["velocity"])


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_forward_losses_backward_and_predict_give_submission_boxes(sparse: bool) -> None:
    torch.manual_seed(0)
    detector = Detector(small_config())
    if sparse:
        detector.strategy = core_sparse_strategy(detector)
    detector.train()
    batch = make_batch()
    out = detector(batch, step=10, generator=torch.Generator().manual_seed(0))
    losses = detector.losses(out, batch)
    assert {"cls", "l1", "layer0.cls", "layer1.l1", "loss"} <= set(losses)
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()
    assert detector.backbone.blocks[0].attn.qkv.weight.grad is not None
    assert detector.anchors.grad is not None and bool(detector.anchors.grad.abs().sum() > 0)
    q = small_config().decoder.num_queries
    assert out.logits.shape == (2, q, len(DETECTION_CLASSES)) and out.boxes.shape == (2, q, 10)
    if sparse:
        assert [layer.index.shape[1] for layer in out.layers] == [q, q // 2, q]
        assert out.state.fractions["backbone.2"] == pytest.approx(0.5, abs=0.02)
    detector.eval()
    preds = detector.predict(out, batch, max_boxes=50)
    assert_submission_boxes(preds, batch, 50)


def test_focal_depth_reads_each_views_focal_length_from_the_batch() -> None:
    # The nuScenes-like rig's back camera has a 110-degree lens, the others 70: with
    # focal_depth the same weights predict the back view's depths shorter by their focal ratio.
    torch.manual_seed(0)
    plain = Detector(small_config(focal_depth=False, ray_channels=False)).eval()
    scaled = Detector(small_config(focal_depth=True, ray_channels=False)).eval()
    scaled.load_state_dict(plain.state_dict())
    batch = make_batch()
    with torch.no_grad():
        raw = plain(batch).proposals.log_depth
        out = scaled(batch).proposals.log_depth
    fx = batch["intrinsics"][..., 0, 0]
    expected = (fx / (W * REFERENCE_FOCAL)).log()  # [B, V]
    assert torch.allclose(out - raw, expected.unsqueeze(-1).expand_as(raw), atol=1e-5)
    back = nuscenes_rig(H, W).names.index("CAM_BACK")
    assert float(expected[0, back]) < float(expected[0, 0]) - 0.5


def site_contexts(detector: Detector) -> list[SiteContext]:
    """What every site of one eval-mode forward hands the strategy, in order."""
    seen: list[SiteContext] = []

    class Recorder(Strategy):
        def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
            seen.append(ctx)
            return super().enter(stream, ctx, state)

    detector.strategy = Recorder(StrategyConfig(), detector.spec)
    with torch.no_grad():
        detector.eval()(make_batch())
    return seen


def test_every_site_sees_the_queries_and_the_memory() -> None:
    torch.manual_seed(0)
    detector = Detector(small_config())
    seen = site_contexts(detector)
    names = [ctx.name for ctx in seen]
    assert names[:2] == ["backbone.0", "backbone.1"] and names[-1] == "decoder.2"
    dec = small_config().decoder
    q, lifted = dec.num_queries, dec.image_queries
    for ctx in seen:
        assert ctx.queries is not None and ctx.memory is not None and ctx.batch is not None
        assert ctx.memory.x.shape[0] == 2 and "intrinsics" in ctx.batch
        # The image-lifted queries are made from the backbone's output: its sites see the
        # other slots, at their dense positions.
        first = lifted if ctx.kind == "backbone" else 0
        assert ctx.queries.fields["ref"].shape == (2, q - first, 3)
        assert ctx.queries.total == q
        assert ctx.queries.index.tolist() == [list(range(first, q))] * 2
    assert seen[-1].queries.fields["context"].shape == (2, q, 64)
    anchors, _ = detector.initial_queries(seen[0].memory)
    assert torch.equal(seen[0].queries.x, anchors.x[:, lifted:].expand(2, -1, -1))


def test_without_image_lifted_queries_the_backbone_sees_every_query() -> None:
    cfg = small_config()
    cfg = replace(cfg, decoder=replace(cfg.decoder, image_queries=0, image_prior=False))
    seen = site_contexts(Detector(cfg))
    q = cfg.decoder.num_queries
    assert all(ctx.queries is not None and ctx.queries.count == q for ctx in seen)


def test_an_auxiliary_centre_head_trains_beside_anchored_queries_and_leaves_inference_alone():
    """SToRe3D's `lambda_aux L_aux` (StreamPETR's 2D auxiliary head) without image-lifted
    queries: the centre head's losses join training, every query keeps its anchor, and at
    inference the head does not run, so the outputs are the plain detector's."""
    cfg = small_config()
    plain = replace(cfg, decoder=replace(cfg.decoder, image_queries=0, image_prior=False))
    aux = replace(plain, decoder=replace(plain.decoder, aux_head=True))
    torch.manual_seed(0)
    with_aux = Detector(aux)
    without = Detector(plain)
    missing, unexpected = without.load_state_dict(with_aux.state_dict(), strict=False)
    assert missing == [] and unexpected and all(k.startswith("proposals.") for k in unexpected)
    batch = make_batch()
    torch.manual_seed(5)  # dropout
    out = with_aux.train()(batch, generator=torch.Generator().manual_seed(1))
    losses = with_aux.losses(out, batch)
    aux_terms = {"proposal.heat", "proposal.depth", "proposal.offset"}
    assert aux_terms <= set(losses)
    losses["loss"].backward()
    assert with_aux.proposals.out.weight.grad.abs().sum() > 0
    # No query is lifted from the head: the decoder's work is the plain detector's.
    torch.manual_seed(5)
    base = without.train()(batch, generator=torch.Generator().manual_seed(1))
    assert torch.equal(out.boxes, base.boxes) and torch.equal(out.logits, base.logits)
    assert set(without.losses(base, batch)) == set(losses) - aux_terms
    with torch.no_grad():
        a, b = with_aux.eval()(batch), without.eval()(batch)
    assert a.proposals is None and torch.equal(a.boxes, b.boxes) and torch.equal(a.logits, b.logits)


def test_the_next_frame_propagates_queries_and_a_new_scene_resets_them() -> None:
    torch.manual_seed(0)
    detector = Detector(small_config())
    detector.eval()
    with torch.no_grad():
        first = detector(make_batch(frame=0, t=0.0))
        assert not first.memory.valid.any()
        second = detector(make_batch(frame=1, t=0.5))
        assert second.memory.valid[:, :20].all() and not second.memory.valid[:, 20:].any()
        third = detector(make_batch(frame=2, t=1.0))
        assert third.memory.valid.all()
        again = detector(make_batch(frame=0, t=9.0))
        assert not again.memory.valid.any()
    detector.reset_memory()
    with torch.no_grad():
        assert not detector(make_batch(frame=3, t=1.5)).memory.valid.any()


def test_denoising_queries_add_their_losses_in_training_only() -> None:
    torch.manual_seed(0)
    detector = Detector(small_config(denoise=True, dn_groups=2))
    detector.train()
    batch = make_batch()
    out = detector(batch, generator=torch.Generator().manual_seed(1))
    losses = detector.losses(out, batch)
    assert {"layer0.dn_cls", "layer2.dn_l1"} <= set(losses)
    losses["loss"].backward()
    detector.eval()
    with torch.no_grad():
        assert detector(batch).denoising is None


def test_presets_follow_the_paper_and_the_tiny_budget() -> None:
    for name in ("vit-b", "vit-l"):
        cfg = DetectorConfig.preset(name)
        cfg.validate()
        assert (cfg.decoder.layers, cfg.decoder.dim) == (6, 256)
        assert (cfg.decoder.num_init_queries, cfg.decoder.num_propagated) == (644, 256)
        assert cfg.decoder.num_queries == 900 and cfg.image_size == (320, 800)
        assert cfg.decoder.denoise and cfg.decoder.dn_groups == 10
        assert cfg.decoder.image_queries == 0  # StreamPETR's queries, as the paper
        # StreamPETR's L1 weights: x and y doubled, velocity weighed fully.
        assert cfg.loss.code_weights == (2.0, 2.0) + (1.0,) * 8
    tiny = DetectorConfig.preset("tiny")
    assert tiny.loss.code_weights == (1.0,) * 8 + (0.2, 0.2)  # its checkpoint's (DETR3D's)
    assert (tiny.decoder.layers, tiny.decoder.dim, tiny.decoder.num_queries) == (3, 128, 300)
    assert not tiny.decoder.denoise
    assert (tiny.decoder.image_queries, tiny.decoder.image_prior) == (100, True)
    assert tiny.decoder.focal_depth and tiny.decoder.ray_channels
    with pytest.raises(ValueError, match="preset"):
        DetectorConfig.preset("vit-h")


def test_spec_is_filled_from_the_config() -> None:
    spec = Detector(small_config()).spec
    assert spec.grid == (H // 16, W // 16) and spec.views == VIEWS
    assert (spec.decoder_layers, spec.decoder_dim, spec.num_queries) == (3, 64, 60)
