"""SToRe3D in the shared detector: forward, losses, backward and predict, both variants."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from detector_rig import batch_for, small_config
from sparsekit_plugins.store3d import SToRe3DConfig, SToRe3DStrategy

from sparsekit.model.detector import Detector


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
