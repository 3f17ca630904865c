"""SToRe3D with `rank_tokens = "joint"`: the tokens of all a frame's views ranked together."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import pytest
import torch
from detector_rig import batch_for, small_config
from sparsekit_plugins.store3d import SToRe3DConfig, SToRe3DStrategy
from sparsekit_plugins.store3d.scorers import EgoTerm, TokenScorer
from sparsekit_plugins.store3d.targets import TokenPrediction, token_relevance_loss
from test_plugin_store3d_heads import SPEC, _token_setup

from sparsekit.model.detector import Detector
from sparsekit.sparsity import SparsityState
from sparsekit.sparsity.schedules import keep_count
from sparsekit.sparsity.stream import join_views
from sparsekit.testing import CHECKS, RATIOS
from sparsekit.viz.record import RecordingStrategy


@dataclass
class PerImageConfig(SToRe3DConfig):
    rank_tokens: Literal["per_image", "joint"] = "per_image"


class PerImageStore3D(SToRe3DStrategy):
    """SToRe3D ranking each image's tokens alone, for the conformance kit (the registered
    store3d, which the kit checks with every plugin, ranks them jointly)."""

    config_class = PerImageConfig


def test_store3d_ranks_a_frames_views_jointly_by_default():
    assert SToRe3DConfig().rank_tokens == "joint"


@pytest.mark.parametrize("tkr", RATIOS)
@pytest.mark.parametrize("check", sorted(CHECKS))
def test_per_image_store3d_conforms(check, tkr):
    CHECKS[check](PerImageStore3D, tkr)


@pytest.mark.parametrize("thinned", [False, True])
def test_joint_token_relevance_is_the_per_image_relevance_of_the_same_tokens(thinned):
    """Token relevance is one softmax over a sample's tokens of all views either way, so a
    joint stream of the same tokens gets the same scores, side by side (the prior included:
    each token takes its own view's projection)."""
    torch.manual_seed(0)
    scorer = TokenScorer([1], 8, 6, hidden=12, attn_dim=5, sigma=1.5, top=4, ego=EgoTerm(0))
    stream, ctx = _token_setup(thinned)
    per_image = scorer(stream, ctx, SparsityState()).score  # [B * V, N]
    joint = join_views(stream, SPEC.views)
    got = scorer(joint, ctx, SparsityState()).score  # [B, V * N]
    want = per_image.reshape(got.shape)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)
    if not thinned:  # all the tokens: one distribution over each sample's
        assert torch.allclose(got.exp().sum(1), torch.ones(2), atol=1e-6)


def test_token_relevance_loss_reads_joint_positions_as_the_samples_layout():
    """The same tokens, predicted alike, as image rows and as one joint row: the same KL."""
    g = torch.Generator().manual_seed(0)
    target = torch.rand(1, 12, generator=g)
    target = target / target.sum()
    log_r = torch.log_softmax(torch.randn(2, 3, generator=g).flatten(), 0)
    images = TokenPrediction(log_r.view(2, 3), torch.tensor([[0, 4, 5], [1, 2, 3]]))
    joint = TokenPrediction(log_r.view(1, 6), torch.tensor([[0, 4, 5, 7, 8, 9]]))
    want = token_relevance_loss([images], target, views=2, tokens=6)
    got = token_relevance_loss([joint], target, views=2, tokens=6)
    assert want is not None and got is not None
    assert math.isclose(float(got), float(want), rel_tol=1e-6)


def test_joint_store3d_trains_predicts_and_views_keep_different_counts():
    cfg = small_config()
    torch.manual_seed(0)
    spec = Detector(cfg).spec
    config = SToRe3DConfig(tkr=0.3, warmup="flat", rank_tokens="joint", lambda_tok=1.0)
    config.validate()
    detector = Detector(cfg, SToRe3DStrategy(config, spec)).train()
    batch = batch_for(cfg)
    out = detector(batch, step=0, generator=torch.Generator().manual_seed(0))
    losses = detector.losses(out, batch)
    assert torch.isfinite(losses["strategy.token_relevance"])
    losses["loss"].backward()
    relevance = detector.strategy.policies["backbone"].scorer.relevance
    assert all(p.grad is not None for p in relevance.parameters())

    detector.eval()
    recorder = RecordingStrategy(detector.strategy)
    detector.strategy = recorder
    with torch.no_grad(), recorder.capture() as record:
        out = detector(batch)
    tokens = spec.grid[0] * spec.grid[1]
    first = min(spec.global_layers)  # the first site thins before the first global block
    site = record.of_kind("backbone")[first]
    assert site.total == tokens and site.index.shape[0] == cfg.views  # one row per image
    per_view = (site.index >= 0).sum(1)
    ratio = detector.strategy.planned_ratios("backbone")[first]
    assert int(per_view.sum()) == keep_count(ratio, cfg.views * tokens)
    assert len(set(per_view.tolist())) > 1
    categories = record.categories("backbone")
    assert categories.shape == (spec.backbone_layers, cfg.views, tokens)


def test_rank_tokens_is_checked():
    with pytest.raises(
        ValueError, match="rank_tokens: 'all' is unknown; use one of per_image, joint"
    ):
        SToRe3DConfig(rank_tokens="all").validate()  # type: ignore[arg-type]


def test_per_image_ranking_keeps_the_stream_per_image():
    cfg = small_config()
    torch.manual_seed(0)
    spec = Detector(cfg).spec
    config = SToRe3DConfig(tkr=0.3, rank_tokens="per_image")
    detector = Detector(cfg, SToRe3DStrategy(config, spec)).eval()
    with torch.no_grad():
        out = detector(batch_for(cfg))
    first = min(spec.global_layers)
    ratio = detector.strategy.planned_ratios("backbone")[first]
    assert out.state.indices[f"backbone.{first}"].shape == (cfg.views, keep_count(ratio, 48))
