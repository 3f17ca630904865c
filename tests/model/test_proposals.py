"""Image-lifted queries: centre-head targets, their exact lifting back to 3D, and the detector."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import rig
import torch

from sparsekit.model.boxes import normalize_points
from sparsekit.model.config import DecoderConfig, DetectorConfig
from sparsekit.model.deformable import Cameras
from sparsekit.model.detector import Detector
from sparsekit.model.proposals import (
    FOCAL_PRIOR_LOGIT,
    REFERENCE_FOCAL,
    ProposalHead,
    Proposals,
    camera_channels,
    lift_proposals,
    peak_scores,
    proposal_losses,
    proposal_targets,
)
from sparsekit.sparsity import SiteContext, SparsityState

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def forward_camera(views: int = 1) -> Cameras:
    """64x128 px cameras looking along ego +x, focal 64 px: token grid 4x8 at stride 16."""
    return rig.forward_camera(views, h=64, w=128, focal=64.0)


def box(x: float, y: float, z: float = 0.0, size: float = 2.0) -> list[float]:
    return [x, y, z, size, size, size, 0.0, 0.0, 0.0]


K = 3  # classes in these tests


def targets_of(boxes: torch.Tensor, cams: Cameras, labels: list[int] | None = None):
    labels_t = torch.tensor(labels if labels is not None else [0] * len(boxes))
    return proposal_targets([boxes], [labels_t], cams, (4, 8), 16, K)


def perfect(targets, grid: tuple[int, int], stride: int) -> Proposals:
    """The predictions a perfect head would make for these targets."""
    logits = torch.where(targets.heat >= 1.0, 10.0, -10.0)
    return Proposals(logits, targets.log_depth, targets.offset, grid, stride)


def test_the_centre_cell_of_a_box_on_the_optical_axis() -> None:
    cams = forward_camera()  # 64x128 px, cells of 16 px: grid 4x8
    t = targets_of(torch.tensor([box(10.0, 0.0)]), cams, [2])
    # The centre projects to pixel (63.5, 31.5): cell column 64 / 16 = 4, row 32 / 16 = 2.
    assert t.centre[0, 0].nonzero().flatten().tolist() == [2 * 8 + 4]
    assert t.heat[0, 0, 2 * 8 + 4].tolist() == [0.0, 0.0, 1.0]  # class 2 only
    assert math.isclose(float(t.log_depth[0, 0, 20]), math.log(10.0), rel_tol=1e-6)
    # (63.5 + 0.5) / 16 = 4.0: the left edge of cell 4, half a cell from its centre.
    assert torch.allclose(t.offset[0, 0, 20], torch.tensor([-0.5, -0.5]), atol=1e-6)
    assert 0.0 < float(t.heat[0, 0, 19, 2]) < 1.0  # the Gaussian spreads to the neighbour
    assert float(t.heat[..., :2].max()) == 0.0


def test_boxes_behind_or_outside_the_camera_give_no_centre() -> None:
    cams = forward_camera()
    boxes = torch.tensor([box(-10.0, 0.0), box(5.0, 30.0)])  # behind; far outside the image
    t = targets_of(boxes, cams)
    assert not t.centre.any()
    assert float(t.heat.max()) == 0.0


def test_the_nearer_of_two_boxes_in_one_cell_owns_depth_and_offset() -> None:
    cams = forward_camera()
    boxes = torch.tensor([box(30.0, 0.0), box(10.0, 0.0)])
    t = targets_of(boxes, cams, [0, 1])
    assert int(t.centre.sum()) == 1
    assert math.isclose(float(t.log_depth[t.centre]), math.log(10.0), rel_tol=1e-6)
    # Only the owner's class peaks there; the box it hides keeps its Gaussian's value.
    assert t.heat[0, 0, 20, 1] == 1.0 and 0.0 < float(t.heat[0, 0, 20, 0]) < 1.0


def test_lifting_perfect_predictions_recovers_every_visible_centre() -> None:
    torch.manual_seed(0)
    cams = forward_camera(views=2)
    # The second camera looks along ego +y (left).
    ext = cams.extrinsics.clone()
    ext[0, 1, :3, :3] = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    cams = Cameras(cams.intrinsics, ext, cams.image_size)
    centres = [[12.0, 1.5, 0.4], [25.0, -4.0, -0.7], [0.8, 18.0, 1.1], [-3.0, 9.0, 0.0]]
    boxes = torch.tensor([box(*c, size=1.0) for c in centres])
    t = proposal_targets([boxes], [torch.tensor([0, 1, 2, 0])], cams, (4, 8), 16, K)
    assert int(t.centre.sum()) == 4
    points, scores, _ = lift_proposals(perfect(t, (4, 8), 16), cams, 4, PC_RANGE)
    err = torch.cdist(points[0], boxes[:, :3]).min(0).values
    assert float(err.max()) < 1e-4
    assert bool((scores > 0.99).all())


def test_lifted_points_are_clamped_into_the_detection_range() -> None:
    cams = forward_camera()
    t = targets_of(torch.tensor([box(10.0, 0.0)]), cams)
    t.log_depth[t.centre] = math.log(500.0)  # far outside the range
    points, _, _ = lift_proposals(perfect(t, (4, 8), 16), cams, 1, PC_RANGE)
    assert math.isclose(float(points[0, 0, 0]), 51.2, rel_tol=1e-6)


def test_losses_are_zero_for_perfect_depth_and_offset_and_train_the_head() -> None:
    cams = forward_camera()
    t = targets_of(torch.tensor([box(10.0, 0.0), box(20.0, 3.0)]), cams)
    exact = proposal_losses(perfect(t, (4, 8), 16), t, weight=1.0)
    assert float(exact["proposal.depth"]) == 0.0
    assert float(exact["proposal.offset"]) < 1e-6
    head = ProposalHead(8, 16, K)
    features = torch.randn(1, 8, 4, 8)
    props = head(features, views=1, stride=16)
    assert props.logits.shape == (1, 1, 32, K) and props.offset.shape == (1, 1, 32, 2)
    assert float(props.offset.detach().abs().max()) <= 0.5
    losses = proposal_losses(props, t, weight=2.0)
    sum(losses.values()).backward()
    assert head.conv.weight.grad is not None and float(head.conv.weight.grad.abs().sum()) > 0


def test_focal_depth_scales_the_predicted_depth_with_each_views_focal_length() -> None:
    # Two views of one sample, same features: the reference lens (70 degrees across 128 px)
    # and one twice as long. Without focal_depth both read the same depth.
    torch.manual_seed(0)
    f_ref = 128 * REFERENCE_FOCAL
    k = torch.tensor([[[f_ref, 0.0, 63.5], [0.0, f_ref, 31.5], [0.0, 0.0, 1.0]]]).repeat(2, 1, 1)
    k[1, 0, 0] = k[1, 1, 1] = 2 * f_ref
    cams = Cameras(k[None], forward_camera(2).extrinsics, (64, 128))
    features = torch.randn(1, 8, 4, 8).repeat(2, 1, 1, 1)
    plain = ProposalHead(8, 16, K)
    scaled = ProposalHead(8, 16, K, focal_depth=True)
    scaled.load_state_dict(plain.state_dict())
    raw = plain(features, views=2, stride=16).log_depth
    assert torch.equal(raw[0, 0], raw[0, 1])
    out = scaled(features, views=2, stride=16, cams=cams).log_depth
    assert torch.allclose(out[0, 0], raw[0, 0], atol=1e-6)  # the reference lens: unchanged
    assert torch.allclose(out[0, 1] - raw[0, 1], torch.full((32,), math.log(2.0)), atol=1e-6)
    with pytest.raises(ValueError, match="the centre head needs the views' calibration"):
        scaled(features, views=2, stride=16)


def test_camera_channels_give_each_cells_ray_and_the_views_focal_scale() -> None:
    cams = forward_camera()  # 64x128 px, focal 64, principal point (63.5, 31.5)
    ch = camera_channels(cams, (4, 8), 16)
    assert ch.shape == (1, 3, 4, 8)
    # Cell (row 0, col 0) is centred on pixel (7.5, 7.5).
    assert math.isclose(float(ch[0, 0, 0, 0]), (7.5 - 63.5) / 64, rel_tol=1e-6)
    assert math.isclose(float(ch[0, 1, 0, 0]), (7.5 - 31.5) / 64, rel_tol=1e-6)
    assert math.isclose(float(ch[0, 1, 3, 5]), (55.5 - 31.5) / 64, rel_tol=1e-6)
    assert torch.allclose(ch[0, 2], torch.full((4, 8), math.log(64 / (128 * REFERENCE_FOCAL))))
    # The head reads them: a crop that moves the principal point changes its prediction.
    torch.manual_seed(0)
    head = ProposalHead(8, 16, K, ray_channels=True)
    assert head.conv.in_channels == 8 + 3
    features = torch.randn(1, 8, 4, 8)
    shifted_k = cams.intrinsics.clone()
    shifted_k[..., 1, 2] += 8.0
    shifted = Cameras(shifted_k, cams.extrinsics, cams.image_size)
    a = head(features, views=1, stride=16, cams=cams).log_depth
    b = head(features, views=1, stride=16, cams=shifted).log_depth
    assert not torch.allclose(a, b)


def test_peaks_are_local_maxima_of_the_best_class() -> None:
    logits = torch.full((1, 1, 32, K), -10.0)
    logits[0, 0, 9, 1] = 2.0  # a peak ...
    logits[0, 0, 10, 0] = 1.0  # ... and its weaker neighbour, suppressed
    logits[0, 0, 30, 2] = 0.5  # a separate peak
    props = Proposals(logits, torch.zeros(1, 1, 32), torch.zeros(1, 1, 32, 2), (4, 8), 16)
    scores = peak_scores(props)
    assert (scores[0, 0] > 0.01).nonzero().flatten().tolist() == [9, 30]
    assert float(scores[0, 0, 10]) == 0.0
    assert math.isclose(float(scores[0, 0, 9]), 1 / (1 + math.exp(-2.0)), rel_tol=1e-6)


def test_image_queries_outside_the_initialised_queries_are_rejected() -> None:
    with pytest.raises(ValueError, match="image_queries: 9 is outside"):
        DecoderConfig(num_init_queries=8, image_queries=9).validate()


def test_the_detector_puts_lifted_points_into_its_first_queries() -> None:
    cfg = DetectorConfig.preset("tiny")
    assert cfg.decoder.image_queries == 100
    cfg.decoder.image_queries = 20  # the test's one view has 32 cells
    det = Detector(cfg).eval()
    cams = forward_camera()
    logits = torch.randn(1, 1, 32, det.num_classes)
    props = Proposals(
        logits, torch.full((1, 1, 32), math.log(10.0)), torch.zeros(1, 1, 32, 2), (4, 8), 16
    )
    features = torch.randn(1, cfg.vit.dim, 4, 8)
    queries, _ = det.initial_queries(det.memory.read(_batch(cfg)))
    lifted = det.image_queries(queries, props, cams, features)
    n = cfg.decoder.image_queries
    expected, _, flat = lift_proposals(props, cams, n, cfg.pc_range)
    assert torch.equal(lifted.fields["ref"][:, :n], expected)
    # Content: the point's embedding plus the projected feature of the peak's token.
    token = features.flatten(2)[0, :, flat[0, 0]]
    first = det.query_init(normalize_points(expected[:, :1], cfg.pc_range).clamp(0, 1))
    first = first + det.proposal_embed(token)
    assert torch.allclose(lifted.x[0, 0], first[0, 0], atol=1e-6)
    assert torch.equal(lifted.fields["ref"][:, n:], queries.fields["ref"][:, n:])
    assert lifted.x.shape == queries.x.shape


def _batch(cfg: DetectorConfig) -> dict:
    return {
        "scene": ["s"],
        "frame": torch.tensor([0]),
        "ego_pose": torch.eye(4, dtype=torch.float64)[None],
        "timestamp": torch.zeros(1, dtype=torch.float64),
    }


def test_the_image_prior_carries_the_peak_logits_relative_to_the_focal_start() -> None:
    cfg = DetectorConfig.preset("tiny")
    cfg.decoder.image_queries = 20
    cfg.decoder.image_prior = True
    det = Detector(cfg).eval()
    logits = torch.randn(1, 1, 32, det.num_classes)
    props = Proposals(
        logits, torch.full((1, 1, 32), math.log(10.0)), torch.zeros(1, 1, 32, 2), (4, 8), 16
    )
    queries, _ = det.initial_queries(det.memory.read(_batch(cfg)))
    lifted = det.image_queries(queries, props, forward_camera(), torch.randn(1, cfg.vit.dim, 4, 8))
    _, _, flat = lift_proposals(props, forward_camera(), 20, cfg.pc_range)
    prior = lifted.fields["score_prior"]
    assert torch.allclose(prior[0, :20], logits[0, 0, flat[0]] - FOCAL_PRIOR_LOGIT)
    assert float(prior[0, 20:].abs().max()) == 0.0  # anchored and propagated queries: none


def test_the_decoder_adds_the_score_prior_to_every_layers_logits() -> None:
    torch.manual_seed(0)
    cfg = DetectorConfig.preset("tiny")
    det = Detector(cfg).eval()
    batch = _batch(cfg)
    queries, keys = det.initial_queries(det.memory.read(batch))
    cams = Cameras(
        torch.tensor([[[200.0, 0, 176], [0, 200.0, 64], [0, 0, 1]]]).expand(1, 6, 3, 3),
        forward_camera().extrinsics.expand(1, 6, 4, 4),
        cfg.image_size,
    )
    levels = det.fpn(torch.randn(6, cfg.vit.dim, 8, 22))
    prior = torch.randn(1, queries.count, det.num_classes)
    with_prior = replace(queries, fields={**queries.fields, "score_prior": prior})
    state = SparsityState()

    def site(i: int, stream):
        return SiteContext(kind="decoder", layer=i, spec=det.spec, training=False, step=0,
                           generator=None, batch=batch, queries=stream, memory=None)  # fmt: skip

    plain, _, _ = det.decoder(queries, keys, levels, cams, det.strategy, state, site)
    primed, _, _ = det.decoder(with_prior, keys, levels, cams, det.strategy, state, site)
    for a, b in zip(plain, primed, strict=True):
        assert torch.allclose(b.logits, a.logits + prior, atol=1e-5)
        assert torch.equal(a.boxes, b.boxes)
