"""SToRe3D in the shared detector: forward, losses, backward and predict, both variants."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from sparsekit_plugins.store3d import SToRe3DConfig, SToRe3DStrategy

from sparsekit.model.config import DetectorConfig
from sparsekit.model.detector import Detector


def small_config() -> DetectorConfig:
    """The tiny preset on two cameras at 64 x 192 with 60 queries: a fast real detector."""
    cfg = DetectorConfig.preset("tiny")
    decoder = replace(cfg.decoder, num_init_queries=40, num_propagated=20, image_queries=20)
    return replace(cfg, views=2, image_size=(64, 192), decoder=decoder)


def batch_for(cfg: DetectorConfig, seed: int = 0) -> dict:
    """One sample: two cameras (front, back), five boxes with futures, the ego driving +x."""
    g = torch.Generator().manual_seed(seed)
    v = cfg.views
    h, w = cfg.image_size
    intr = torch.tensor([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]).expand(1, v, 3, 3)
    extr = torch.zeros(1, v, 4, 4)
    for i in range(v):
        c, s = math.cos(2 * math.pi * i / v), math.sin(2 * math.pi * i / v)
        rot = torch.tensor([[-s, c, 0.0], [0, 0, -1.0], [c, s, 0]])
        extr[0, i, :3, :3] = rot
        extr[0, i, :3, 3] = -rot @ torch.tensor([1.0, 0, 1.5])
        extr[0, i, 3, 3] = 1
    xy = torch.tensor([[12.0, 0.0], [20.0, 5.0], [-10.0, -2.0], [8.0, 10.0], [30.0, -20.0]])
    boxes = torch.zeros(5, 9)
    boxes[:, :2], boxes[:, 2] = xy, 0.8
    boxes[:, 3:6] = torch.tensor([4.5, 1.9, 1.6])
    t = torch.arange(11) * 0.5
    future = torch.stack([xy[:, :1].expand(5, 11), xy[:, 1:].expand(5, 11), torch.zeros(5, 11)], -1)
    ego = torch.stack([6.0 * t, torch.zeros(11), torch.zeros(11)], -1)[None]
    return {
        "images": torch.rand(1, v, 3, h, w, generator=g),
        "intrinsics": intr.clone(),
        "extrinsics": extr,
        "ego_pose": torch.eye(4, dtype=torch.float64)[None],
        "prev_ego_pose": torch.eye(4, dtype=torch.float64)[None],
        "timestamp": torch.tensor([0.5], dtype=torch.float64),
        "prev_timestamp": torch.tensor([0.0], dtype=torch.float64),
        "scene": ["scene-0"],
        "frame": torch.tensor([0]),
        "sample_token": ["sample-0"],
        "boxes": [boxes],
        "labels": [torch.tensor([0, 0, 0, 5, 0])],
        "future": [future],
        "ego_future": ego,
    }


@pytest.mark.parametrize("variant", ["det", "plan"])
def test_tiny_detector_trains_and_predicts_with_store3d(variant):
    cfg = small_config()
    torch.manual_seed(0)
    spec = Detector(cfg).spec
    config = SToRe3DConfig(tkr=0.3, variant=variant, warmup="flat")
    config.validate()
    detector = Detector(cfg, SToRe3DStrategy(config, spec)).train()
    batch = batch_for(cfg)
    out = detector(batch, step=0, generator=torch.Generator().manual_seed(0))
    assert out.state.mean_fraction("backbone") < 1.0 and out.state.mean_fraction("decoder") < 1.0
    losses = detector.losses(out, batch)
    assert torch.isfinite(losses["strategy.relevance"]) and losses["strategy.relevance"] > 0
    losses["loss"].backward()
    heads = detector.strategy.policies["decoder"].scorer.heads
    assert all(p.grad is not None for p in heads.parameters())
    detector.eval()
    with torch.no_grad():
        out = detector(batch)
        boxes = detector.predict(out, batch, max_boxes=20)
    assert len(boxes) == 1 and len(boxes[0]) == 20
    assert out.queries.count == spec.num_queries


def test_token_scorers_learn_the_decoders_attention_and_nothing_else_does():
    """`lambda_tok` weighs the KL from the decoder's attention to the token relevance, whose
    gradient reaches the token scorers only (the stop-gradient); at 0 the decoder hands no
    attention over and there is no such loss."""
    cfg = small_config()
    torch.manual_seed(0)
    spec = Detector(cfg).spec
    batch = batch_for(cfg)
    config = SToRe3DConfig(tkr=0.3, warmup="flat", lambda_tok=2.0)
    detector = Detector(cfg, SToRe3DStrategy(config, spec)).train()
    assert detector.strategy.wants_attention
    out = detector(batch, step=0, generator=torch.Generator().manual_seed(0))
    losses = detector.losses(out, batch)
    token = detector.strategy.token_loss(out.state)
    assert token is not None and float(token) > 0
    assert torch.allclose(losses["strategy.token_relevance"], 2.0 * token)
    scorer = detector.strategy.policies["backbone"].scorer.relevance
    others = [p for n, p in detector.named_parameters() if "strategy." not in n]
    grads = torch.autograd.grad(token, [*scorer.parameters(), *others], allow_unused=True)
    mine, rest = grads[: len(list(scorer.parameters()))], grads[len(list(scorer.parameters())) :]
    assert any(g is not None and float(g.abs().sum()) > 0 for g in mine)
    assert all(g is None or float(g.abs().sum()) == 0 for g in rest)

    off = Detector(cfg, SToRe3DStrategy(replace(config, lambda_tok=0.0), spec)).train()
    assert not off.strategy.wants_attention
    out = off(batch, step=0, generator=torch.Generator().manual_seed(0))
    assert "strategy.token_relevance" not in off.losses(out, batch)
    assert off.strategy.token_loss(out.state) is None
