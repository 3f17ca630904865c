import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from sparsekit_plugins.toc3d import RELEVANCE, ToC3DConfig, ToC3DStrategy, windowed_sites
from sparsekit_plugins.toc3d.targets import (
    box_corners,
    box_patch_mask,
    ground_truth_boxes,
    mean_gaussian_focal,
)

from sparsekit.bench.inputs import bench_batch
from sparsekit.model.boxes import encode_boxes
from sparsekit.model.config import DetectorConfig
from sparsekit.model.detector import Detector
from sparsekit.model.losses import Targets
from sparsekit.model.memory import QueryMemory
from sparsekit.sparsity import SiteContext, SparsityState
from sparsekit.sparsity.plan import StreamPlan
from sparsekit.testing.conformance import SPEC, synthetic_streams

VIT_B = dataclasses.replace(SPEC, backbone_layers=12, global_layers=(1, 3, 5, 7, 9, 11))


def build(spec=SPEC, **keys) -> ToC3DStrategy:
    config = ToC3DConfig(**keys)
    config.validate()
    torch.manual_seed(0)
    return ToC3DStrategy(config, spec)


@pytest.mark.parametrize(
    ("tkr", "ratios"),
    [(0.5, (0.7, 0.5, 0.5)), (0.3, (0.5, 0.4, 0.3)), (0.1, (1 / 6, 2 / 15, 0.1))],
)
def test_auto_schedule_follows_tkr(tkr, ratios):
    assert ToC3DConfig(tkr=tkr).stage_ratios() == pytest.approx(ratios)


def test_named_schedule_must_agree_with_tkr():
    assert ToC3DConfig(tkr=0.3, schedule="faster").stage_ratios() == (0.5, 0.4, 0.3)
    with pytest.raises(ValueError, match="^tkr:.*'fast'"):
        ToC3DConfig(tkr=0.3, schedule="fast").validate()


def test_every_block_of_a_stage_routes_at_the_stage_ratio():
    # Stages at 1/4, 2/4, 3/4 of the depth, 3, 6, 9; 3 and 9 are global on this layout, and
    # ToC3D scores at windowed blocks only: 4 and 10.
    ratios = build(VIT_B, tkr=0.5).planned_ratios("backbone")
    assert ratios == {4: 0.7, 5: 0.7, 6: 0.5, 7: 0.5, 8: 0.5, 9: 0.5, 10: 0.5, 11: 0.5}


def test_grid_is_restored_after_every_block():
    fractions = build(VIT_B, tkr=0.3).planned_fractions("backbone")
    assert fractions == pytest.approx([1.0] * 4 + [0.5] * 2 + [0.4] * 4 + [0.3] * 2)


def test_stages_start_at_windowed_blocks():
    assert windowed_sites([3, 6, 9], VIT_B) == [4, 6, 10]
    vit_l = dataclasses.replace(SPEC, backbone_layers=24, global_layers=tuple(range(2, 24, 3)))
    assert build(vit_l, tkr=0.5).policies["backbone"].scorer.starts == [6, 12, 18]
    # Two sites moved onto one block would lose a stage: alternating blocks keep the sites.
    assert windowed_sites([1, 3, 4], SPEC) == [1, 3, 4]
    assert windowed_sites([1, 2], SPEC) == [2, 4]
    explicit = build(VIT_B, tkr=0.5, tokens=StreamPlan(layers=[3, 6, 9]))
    assert explicit.policies["backbone"].scorer.starts == [3, 6, 9]


@pytest.mark.parametrize(
    ("keys", "field"),
    [
        ({"queries": StreamPlan(enabled=True)}, "queries.enabled"),
        ({"schedule": "fast", "tokens": StreamPlan(ratios=[0.6, 0.5, 0.5])}, "schedule"),
        ({"history": 0}, "history"),
        ({"relevance_weight": -1.0}, "relevance_weight"),
    ],
)
def test_config_rejects_bad_values_naming_the_key(keys, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        ToC3DConfig(tkr=0.5, **keys).validate()


def test_one_ratio_per_stage_is_required():
    with pytest.raises(ValueError, match="^tokens.ratios:"):
        build(tkr=0.5, tokens=StreamPlan(ratios=[0.7, 0.5]))


def two_sample_memory(history_for: list[bool], dim: int = SPEC.decoder_dim):
    """A real memory read at the second frame; samples marked False start a new scene there."""
    gen = torch.Generator().manual_seed(0)
    memory = QueryMemory(dim=dim, top_k=80, frames=1)
    frame0 = {"ego_pose": torch.eye(4, dtype=torch.float64).repeat(2, 1, 1),
              "timestamp": torch.zeros(2, dtype=torch.float64), "scene": ["a", "b"],
              "frame": torch.tensor([0, 0])}  # fmt: skip
    memory.read(frame0)
    memory.push(torch.randn(2, 90, dim, generator=gen), 20 * torch.randn(2, 90, 3, generator=gen),
                torch.randn(2, 90, 2, generator=gen), torch.randn(2, 90, 10, generator=gen),
                frame0)  # fmt: skip
    frame1 = dict(frame0, timestamp=torch.full((2,), 0.5, dtype=torch.float64),
                  frame=torch.tensor([1 if h else 0 for h in history_for]))  # fmt: skip
    return memory.read(frame1)


@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize("history_for", [[True, True], [False, False], [True, False]])
def test_history_branch_is_used_exactly_for_samples_with_memory(history_for, training):
    strategy = build(tkr=0.5).train(training)
    scorer = strategy.policies["backbone"].scorer
    tokens, _ = synthetic_streams(SPEC, 2, 0)  # rows: sample 0 views 0-1, sample 1 views 0-1
    memory = two_sample_memory(history_for)
    ctx = SiteContext(kind="backbone", layer=1, spec=SPEC, training=training, memory=memory)
    got = scorer(tokens, ctx, SparsityState()).score
    guided = scorer.guided[0](tokens.x, memory)[..., 0]
    first = scorer.first_frame[0](tokens.x)[..., 0]
    for row in range(4):
        want = guided[row] if history_for[row // SPEC.views] else first[row]
        assert torch.allclose(got[row], want, atol=1e-6), f"row {row}"


def test_folded_history_scores_equal_toc3d_step_by_step_with_their_gradients():
    """Projection, affinity to the history queries and aggregation, computed as ToC3D does."""
    torch.manual_seed(0)
    scorer = build(tkr=0.5).policies["backbone"].scorer.guided[0]
    for p in scorer.parameters():  # off their zero / identity initialisation
        p.data.add_(0.1 * torch.randn_like(p))
    memory = two_sample_memory([True, True])
    tokens = synthetic_streams(SPEC, 2, 0)[0].x.detach().requires_grad_(True)

    queries = scorer.queries(memory.newest(scorer.num_queries))
    queries = F.pad(queries, (0, 0, 0, scorer.num_queries - queries.shape[1]))
    projected = scorer.proj(tokens).reshape(2, -1, SPEC.decoder_dim)  # [B, V * N, D]
    affinity = torch.einsum("bnd,bqd->bnq", projected, queries) / SPEC.decoder_dim**0.5
    want = F.log_softmax(scorer.aggregate(affinity), -1).view(tokens.shape[0], -1, 2)
    got = scorer(tokens, memory)
    assert torch.allclose(got, want, atol=1e-5)
    weights = torch.randn_like(want)
    grads_want = torch.autograd.grad((want * weights).sum(), [tokens, *scorer.parameters()])
    grads_got = torch.autograd.grad((got * weights).sum(), [tokens, *scorer.parameters()])
    for a, b in zip(grads_got, grads_want, strict=True):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)


def test_without_memory_the_first_frame_predictor_scores():
    strategy = build(tkr=0.5).eval()
    scorer = strategy.policies["backbone"].scorer
    tokens, _ = synthetic_streams(SPEC, 1, 0)
    ctx = SiteContext(kind="backbone", layer=1, spec=SPEC)
    got = scorer(tokens, ctx, SparsityState()).score
    assert torch.equal(got, scorer.first_frame[0].keep_log_prob(tokens.x))


def test_each_stage_is_scored_and_split_once():
    strategy = build(tkr=0.5).eval()
    tokens, _ = synthetic_streams(SPEC, 1, 0)
    assert strategy.policies["backbone"].scorer.starts == [1, 3, 4]
    state = SparsityState()

    def enter(layer, stream):
        ctx = SiteContext(kind="backbone", layer=layer, spec=SPEC)
        out = strategy.enter(stream, ctx, state)
        strategy.exit(out, ctx, state)
        return out

    first = enter(1, tokens)
    # Features change from block to block, but the stage's tokens and positions do not.
    again = enter(2, tokens.with_x(torch.randn(tokens.x.shape)))
    assert torch.equal(again.index, first.index)
    assert again.fields["pos"] is first.fields["pos"]
    fresh = enter(3, tokens.with_x(torch.randn(tokens.x.shape)))
    assert fresh.fields["pos"] is not first.fields["pos"]
    assert not torch.equal(fresh.index, first.index)


def test_every_window_keeps_the_same_count_and_gets_one_representative():
    strategy = build(tkr=0.5).eval()
    tokens, _ = synthetic_streams(SPEC, 1, 0)  # 8 x 12 grid, windows of 4 x 4: six of 16
    stream = strategy.enter(
        tokens, SiteContext(kind="backbone", layer=1, spec=SPEC), SparsityState()
    )
    kept = stream.index[stream.index < tokens.total].view(2, -1)
    windows = (tokens.fields["pos"][0, :, 0] // 4) * 3 + tokens.fields["pos"][0, :, 1] // 4
    for row in range(2):
        assert torch.bincount(windows[kept[row]], minlength=6).tolist() == [11] * 6
    assert stream.count == 6 * 11 + 6


def test_box_corners_follow_size_and_yaw():
    corners = box_corners(torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 6.0, math.pi / 2]]))[0]
    assert torch.allclose(corners.amin(0), torch.tensor([0.0, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(corners.amax(0), torch.tensor([2.0, 4.0, 6.0]), atol=1e-6)


def forward_camera() -> tuple[torch.Tensor, torch.Tensor]:
    """One camera at the ego origin looking along +x: f = 100 px, principal point (32, 32)."""
    intrinsics = torch.tensor([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]]).view(1, 1, 3, 3)
    extrinsics = torch.eye(4).view(1, 1, 4, 4).clone()
    extrinsics[0, 0, :3, :3] = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    return intrinsics, extrinsics


def test_patch_mask_marks_the_patches_a_projected_box_covers():
    intrinsics, extrinsics = forward_camera()
    # A 2 m cube 10 m ahead spans pixels 32 +- 100/9: patches 1-2 of a 4 x 4 grid of 16 px.
    centre = torch.tensor([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    mask = box_patch_mask([centre], intrinsics, extrinsics, (64, 64), (4, 4)).view(4, 4)
    want = torch.zeros(4, 4)
    want[1:3, 1:3] = 1
    assert torch.equal(mask, want)


def test_patch_mask_clips_to_the_image_and_keeps_its_last_column():
    intrinsics, extrinsics = forward_camera()
    # 3 m to the right: pixels 50.2 .. 76.4, clipped at 64, so only (all of) column 3.
    right = torch.tensor([[10.0, -3.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    mask = box_patch_mask([right], intrinsics, extrinsics, (64, 64), (4, 4)).view(4, 4)
    want = torch.zeros(4, 4)
    want[1:3, 3] = 1
    assert torch.equal(mask, want)


def test_patch_mask_ignores_boxes_behind_the_camera():
    intrinsics, extrinsics = forward_camera()
    behind = torch.tensor([[-10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    mask = box_patch_mask([behind], intrinsics, extrinsics, (64, 64), (4, 4))
    assert mask.sum() == 0


def test_mean_gaussian_focal_averages_over_all_tokens():
    logits, target = torch.tensor([0.0, 2.0, -1.0]), torch.tensor([1.0, 0.0, 0.0])
    p = torch.sigmoid(logits).tolist()
    terms = [-math.log(p[0]) * (1 - p[0]) ** 2, -math.log(1 - p[1]) * p[1] ** 2,
             -math.log(1 - p[2]) * p[2] ** 2]  # fmt: skip
    assert math.isclose(mean_gaussian_focal(logits, target).item(), sum(terms) / 3, rel_tol=1e-6)


def test_ground_truth_comes_from_the_detector_targets():
    boxes = torch.tensor([[10.0, 1.0, 0.5, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0]])
    targets = {"gt": [Targets(labels=torch.tensor([0]), boxes=encode_boxes(boxes))]}
    assert torch.allclose(ground_truth_boxes(targets)[0], boxes, atol=1e-6)
    assert ground_truth_boxes({"batch": {}}) is None


def test_relevance_loss_supervises_every_stage_with_weight_five():
    strategy = build(tkr=0.5).train()
    tokens, _ = synthetic_streams(SPEC, 1, 0)
    intrinsics, extrinsics = forward_camera()
    batch = {"intrinsics": intrinsics.expand(1, 2, 3, 3),
             "extrinsics": extrinsics.expand(1, 2, 4, 4), "image_size": torch.tensor([128, 192]),
             "boxes": [torch.tensor([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0]])]}  # fmt: skip
    state, stream = SparsityState(), tokens
    for layer in range(SPEC.backbone_layers):
        ctx = SiteContext(kind="backbone", layer=layer, spec=SPEC, training=True, batch=batch)
        stream = strategy.exit(strategy.enter(stream, ctx, state), ctx, state)
    logits = list(state.stash[RELEVANCE])
    assert len(logits) == 3
    mask = box_patch_mask(batch["boxes"], batch["intrinsics"], batch["extrinsics"], (128, 192),
                          SPEC.grid)  # fmt: skip
    assert 0 < mask.sum() < mask.numel()
    want = 5 * sum(mean_gaussian_focal(x, mask) for x in logits) / 3
    got = strategy.losses(state, {"batch": batch})["relevance"]
    assert torch.allclose(got, want)


def tiny_detector(strategy_keys: dict) -> Detector:
    cfg = DetectorConfig.preset("tiny")
    vit = dataclasses.replace(cfg.vit, depth=4, global_layers=(1, 3))
    cfg = dataclasses.replace(
        cfg, image_size=(64, 96), fpn_dim=64, vit=vit,
        decoder=dataclasses.replace(cfg.decoder, dim=64, ffn_dim=128, num_init_queries=40,
                                    num_propagated=64, image_queries=20),
    )  # fmt: skip
    torch.manual_seed(0)
    detector = Detector(cfg)
    config = ToC3DConfig(**strategy_keys)
    config.validate()
    detector.strategy = ToC3DStrategy(config, detector.spec)
    return detector


def test_detector_trains_with_toc3d_and_reads_history_from_the_second_frame():
    detector = tiny_detector({"tkr": 0.5}).train()
    scorer = detector.strategy.policies["backbone"].scorer
    for frame in range(2):
        batch = bench_batch(detector.cfg, frame)
        batch["boxes"] = [torch.tensor([[12.0, 1.0, 0.8, 4.5, 1.9, 1.6, 0.2, 2.0, 0.0]])]
        batch["labels"] = [torch.tensor([0])]
        detector.zero_grad()
        out = detector(batch, step=0, generator=torch.Generator().manual_seed(0))
        losses = detector.losses(out, batch)
        assert {"strategy.relevance", "loss"} <= set(losses)
        losses["loss"].backward()
        guided = scorer.guided[0].aggregate.weight.grad
        first = scorer.first_frame[0].head[-2].weight.grad
        # Both branches run in training; each sample's gradient flows through its own branch.
        uses_history = frame > 0
        assert bool(guided.abs().sum() > 0) == uses_history
        assert bool(first.abs().sum() > 0) != uses_history
        assert out.state.fractions["backbone.1"] < 1.0


def test_history_queries_are_normalised_by_the_detectors_range():
    spec = dataclasses.replace(SPEC, pc_range=(-30.0, -20.0, -3.0, 30.0, 20.0, 2.0))
    scorer = build(spec, tkr=0.5).policies["backbone"].scorer
    assert all(g.queries.pc_range == spec.pc_range for g in scorer.guided)


@pytest.mark.parametrize("training", [False, True])
def test_carrying_the_unmerge_through_a_stage_equals_unmerging_after_every_block(training):
    from sparsekit_plugins.toc3d import StagePolicy

    cfg = DetectorConfig.preset("tiny")
    vit = dataclasses.replace(cfg.vit, depth=6, global_layers=(2, 5))
    cfg = dataclasses.replace(cfg, image_size=(64, 192), vit=vit)
    torch.manual_seed(0)
    detector = Detector(cfg).train(training)
    config = ToC3DConfig(tkr=0.5)
    config.validate()
    detector.strategy = ToC3DStrategy(config, detector.spec)
    images = torch.rand(6, 3, 64, 192, generator=torch.Generator().manual_seed(1))

    def features(carry: bool) -> tuple[torch.Tensor, int]:
        policy = detector.strategy.policies["backbone"]
        splits = []
        original = StagePolicy.exit_at

        def exit_at(self, stream, ctx, state):
            out = (
                original(self, stream, ctx, state)
                if carry
                else (self.buffer.after_block(stream, state, ctx.kind))
            )
            splits.append(out.count < out.total)
            return out

        policy.exit_at = exit_at.__get__(policy)
        try:
            state = SparsityState()

            def context(i: int) -> SiteContext:
                return SiteContext(kind="backbone", layer=i, spec=detector.spec,
                                   training=training, step=10**6, generator=None, batch={},
                                   queries=None, memory=None)  # fmt: skip

            out = detector.backbone(images, detector.strategy, state, context)
        finally:
            del policy.exit_at
        return out, sum(splits)

    carried, thinned_exits = features(carry=True)
    per_block, _ = features(carry=False)
    assert thinned_exits > 0  # the stream really stayed thinned between blocks
    assert torch.allclose(carried, per_block, atol=1e-5, rtol=1e-4)
