import dataclasses
import math

import pytest
import torch
from sparsekit_plugins.dynamicvit import DynamicViTConfig, DynamicViTStrategy, RatioLossScorer
from torch import nn

from sparsekit.bench.inputs import bench_batch
from sparsekit.model.config import DetectorConfig
from sparsekit.model.detector import Detector
from sparsekit.sparsity import KEY_POLICY, DetectorSpec, Scores, SiteContext, SparsityState, Stream
from sparsekit.sparsity.plan import StreamPlan
from sparsekit.testing.conformance import CHECKS, SPEC, run_pass, synthetic_streams

VIT_B = dataclasses.replace(SPEC, backbone_layers=12, global_layers=(1, 3, 5, 7, 9, 11))


def build(spec: DetectorSpec = SPEC, **keys) -> DynamicViTStrategy:
    config = DynamicViTConfig(**keys)
    config.validate()
    torch.manual_seed(0)
    return DynamicViTStrategy(config, spec)


def test_keep_rates_are_rho_powers_with_rho_from_tkr():
    ratios = build(VIT_B, tkr=0.3).planned_ratios("backbone")
    rho = 0.3 ** (1 / 3)
    assert list(ratios) == [3, 6, 9]
    assert [round(r, 12) for r in ratios.values()] == [round(rho**k, 12) for k in (1, 2, 3)]
    assert math.isclose(ratios[9], 0.3)


def test_recipe_rho_overrides_tkr():
    ratios = build(VIT_B, tkr=0.3, rho=0.7).planned_ratios("backbone")
    assert [round(r, 12) for r in ratios.values()] == [0.7, 0.49, 0.343]


def test_explicit_ratios_and_layers_replace_the_geometric_schedule():
    plan = StreamPlan(layers=[2, 4], ratios=[0.6, 0.4])
    assert build(VIT_B, tkr=0.4, tokens=plan).planned_ratios("backbone") == {2: 0.6, 4: 0.4}


def test_dropped_tokens_never_come_back():
    assert build(VIT_B, tkr=0.5).planned_fractions("backbone")[9:] == pytest.approx([0.5] * 3)


def test_queries_pass_through_untouched():
    result = run_pass(build(tkr=0.2), training=False, identity=False)
    assert all(result.counts[f"decoder.{i}"] == SPEC.num_queries for i in range(4))


@pytest.mark.parametrize(
    ("keys", "field"),
    [
        ({"queries": StreamPlan(enabled=True)}, "queries.enabled"),
        ({"rho": 1.5}, "rho"),
        ({"rho": 0.7, "tokens": StreamPlan(ratios=[0.7, 0.5, 0.3])}, "rho"),
        ({"tau": 0.0}, "tau"),
        ({"tau": 1e-320}, "tau"),
        ({"ratio_weight": -1.0}, "ratio_weight"),
        ({"train_mode": "drop"}, "train_mode"),
    ],
)
def test_config_rejects_bad_values_naming_the_key(keys, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        DynamicViTConfig(tkr=0.5, **keys).validate()


def test_sites_beyond_the_backbone_are_rejected():
    with pytest.raises(ValueError, match="tokens.layers"):
        build(tkr=0.5, tokens=StreamPlan(layers=[2, 9]))


class FixedScorer(nn.Module):
    """Keep log-probabilities given up front."""

    def __init__(self, keep_prob: list[list[float]]) -> None:
        super().__init__()
        self.log_p = torch.tensor(keep_prob).log()

    def forward(self, stream, ctx, state) -> Scores:
        return Scores(score=self.log_p)


def test_ratio_loss_matches_the_hand_computation():
    schedule = DynamicViTConfig(tkr=0.512).keep_schedule(VIT_B)  # rho = 0.8
    scorer = RatioLossScorer(
        FixedScorer([[0.9, 0.6, 0.3, 0.2], [1.0, 1.0, 1.0, 1.0]]), schedule, 2.0
    )
    # Two of eight tokens were dropped at an earlier site: they count as kept with p = 0.
    stream = Stream(x=torch.zeros(2, 4, 1), index=torch.arange(4).expand(2, 4), total=8)
    ctx = SiteContext(kind="backbone", layer=6, spec=VIT_B, training=True)
    loss = scorer(stream, ctx, SparsityState()).losses["ratio"]
    target = 0.8**2
    expected = 2.0 / 3 * ((2.0 / 8 - target) ** 2 + (4.0 / 8 - target) ** 2) / 2
    assert math.isclose(loss.item(), expected, rel_tol=1e-6)


def test_ratio_loss_is_a_training_loss_only():
    schedule = DynamicViTConfig(tkr=0.5).keep_schedule(VIT_B)
    scorer = RatioLossScorer(FixedScorer([[0.9, 0.1]]), schedule, 2.0)
    stream = Stream.dense(torch.zeros(1, 2, 1))
    ctx = SiteContext(kind="backbone", layer=3, spec=VIT_B, training=False)
    assert scorer(stream, ctx, SparsityState()).losses == {}


def test_training_pass_reports_the_ratio_loss():
    result = run_pass(build(tkr=0.5), training=True, identity=False)
    assert set(result.losses) == {"ratio"} and result.losses["ratio"] > 0


def test_inference_keeps_the_highest_keep_probabilities():
    strategy = build(tkr=0.5).eval()
    tokens, _ = synthetic_streams(SPEC, 1, 0)
    ctx = SiteContext(kind="backbone", layer=1, spec=SPEC)
    state = SparsityState()
    kept = strategy.enter(tokens, ctx, state)
    score = strategy.policies["backbone"].scorer.scorer.predictors["1"].keep_log_prob(tokens.x)
    want = torch.topk(score, kept.count, dim=1).indices.sort(1).values
    assert torch.equal(kept.index, want)
    assert kept.count == math.floor(0.5 ** (1 / 3) * tokens.total)


def test_training_mask_is_hard_forward_and_differentiable():
    strategy = build(tkr=0.5, train_mode="remove").train()
    tokens, _ = synthetic_streams(SPEC, 2, 0)
    state = SparsityState()
    ctx = SiteContext(kind="backbone", layer=1, spec=SPEC, training=True,
                      generator=torch.Generator().manual_seed(0))  # fmt: skip
    kept = strategy.enter(tokens, ctx, state)
    mask = state.masks["backbone"][0]
    assert set(mask.detach().unique().tolist()) == {0.0, 1.0}
    assert torch.equal(kept.x.detach(), tokens.gather(kept.index).x)
    kept.x.sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in strategy.parameters())


def test_dense_layout_holds_dropped_tokens_as_they_were_when_dropped():
    strategy = build(tkr=0.2).eval()
    tokens, _ = synthetic_streams(SPEC, 1, 0)
    rows, total = tokens.index.shape
    state = SparsityState()
    stream = tokens
    alive = torch.ones(rows, total, dtype=torch.bool)
    dropped_at = torch.full((rows, total), float(SPEC.backbone_layers))
    for layer in range(SPEC.backbone_layers):
        ctx = SiteContext(kind="backbone", layer=layer, spec=SPEC)
        stream = strategy.enter(stream, ctx, state)
        now = torch.zeros_like(alive).scatter(1, stream.index, True)
        dropped_at[alive & ~now] = layer
        alive = now
        stream = strategy.exit(stream.with_x(stream.x + 1.0), ctx, state)  # each block adds 1
    out = strategy.finish(stream, ctx, state)
    assert torch.equal(out.index, tokens.index)
    assert torch.allclose(out.x - tokens.x, dropped_at.unsqueeze(-1).expand_as(out.x), atol=1e-5)


@pytest.mark.parametrize("mode", ["mask", "remove"])
def test_detector_trains_with_dynamicvit(mode):
    cfg = DetectorConfig.preset("tiny")
    vit = dataclasses.replace(cfg.vit, depth=4, global_layers=(1, 3))
    decoder = dataclasses.replace(cfg.decoder, dim=64, ffn_dim=128, num_init_queries=40,
                                  num_propagated=20, image_queries=20)  # fmt: skip
    cfg = dataclasses.replace(cfg, image_size=(64, 96), fpn_dim=64, vit=vit, decoder=decoder)
    torch.manual_seed(0)
    detector = Detector(cfg)
    detector.strategy = build(detector.spec, tkr=0.3, train_mode=mode)
    batch = bench_batch(cfg, 0)
    batch["boxes"] = [torch.tensor([[12.0, 1.0, 0.8, 4.5, 1.9, 1.6, 0.2, 2.0, 0.0]])]
    batch["labels"] = [torch.tensor([0])]
    out = detector.train()(batch, step=0, generator=torch.Generator().manual_seed(0))
    losses = detector.losses(out, batch)
    losses["loss"].backward()
    predictor = detector.strategy.policies["backbone"].scorer.scorer.predictors["1"]
    assert losses["strategy.ratio"] > 0
    assert predictor.head[-2].weight.grad.abs().sum() > 0
    if mode == "remove":
        assert out.state.fractions["backbone.3"] == pytest.approx(0.3, abs=1 / 24)
    else:  # every token stays; the fraction is the policy's (its sampled keeps), and shrinks
        fractions = [out.state.fractions[f"backbone.{i}"] for i in (1, 2, 3)]
        assert 0 < fractions[2] <= fractions[1] <= fractions[0] < 1


def masked_training_pass(tkr: float, blocks_add: float = 0.0):
    """Every backbone site of SPEC in mask-mode training; each block adds `blocks_add`."""
    strategy = build(tkr=tkr, train_mode="mask").train()
    tokens, _ = synthetic_streams(SPEC, 2, 0)
    state, gen = SparsityState(), torch.Generator().manual_seed(0)
    stream, policies = tokens, []
    for layer in range(SPEC.backbone_layers):
        ctx = SiteContext(kind="backbone", layer=layer, spec=SPEC, training=True, generator=gen)
        stream = strategy.enter(stream, ctx, state)
        policies.append(stream.fields.get(KEY_POLICY))
        stream = strategy.exit(stream.with_x(stream.x + blocks_add), ctx, state)
    return strategy, tokens, state, policies, strategy.finish(stream, ctx, state)


def test_mask_mode_keeps_every_token_under_a_hard_cumulative_policy():
    strategy, tokens, state, policies, out = masked_training_pass(tkr=0.3)
    sites = sorted(strategy.planned_ratios("backbone"))
    assert all(policies[i] is None for i in range(sites[0]))
    kept = [policies[i].detach() for i in sites]
    assert all(set(p.unique().tolist()) <= {0.0, 1.0} for p in kept)
    assert all(torch.all(b <= a) for a, b in zip(kept, kept[1:], strict=False))  # dropped stays
    assert kept[-1].sum() < kept[0].sum()
    assert out.count == tokens.total and KEY_POLICY not in out.fields


def test_mask_mode_ratio_loss_is_the_hard_policy_mean_against_rho():
    strategy, _, state, policies, _ = masked_training_pass(tkr=0.3)
    ratios = strategy.planned_ratios("backbone")
    expected = sum(
        torch.mean((policies[layer].detach().mean(1) - target) ** 2)
        for layer, target in ratios.items()
    )
    assert math.isclose(
        state.losses["ratio"].item(), 2.0 / len(ratios) * expected.item(), rel_tol=1e-6
    )


def test_mask_mode_dense_layout_takes_each_token_from_the_site_that_dropped_it():
    strategy, tokens, _, policies, out = masked_training_pass(tkr=0.3, blocks_add=1.0)
    sites = sorted(strategy.planned_ratios("backbone"))
    blocks = float(SPEC.backbone_layers)
    dropped_at = torch.full(tokens.index.shape, blocks)
    alive = torch.ones(tokens.index.shape, dtype=torch.bool)
    for layer in sites:
        now = policies[layer].detach().bool()
        dropped_at[alive & ~now] = layer
        alive = now
    assert torch.allclose(out.x.detach() - tokens.x, dropped_at.unsqueeze(-1).expand_as(out.x))


def test_mask_mode_policy_gets_gradients_through_the_dense_layout():
    strategy, tokens, state, policies, out = masked_training_pass(tkr=0.3, blocks_add=1.0)
    out.x.square().sum().backward()
    predictor = strategy.policies["backbone"].scorer.scorer.predictors["1"]
    assert predictor.head[-2].weight.grad.abs().sum() > 0


@dataclasses.dataclass
class MaskedConfig(DynamicViTConfig):
    train_mode: str = "mask"


class MaskedDynamicViT(DynamicViTStrategy):
    config_class = MaskedConfig


@pytest.mark.parametrize("check", sorted(CHECKS))
@pytest.mark.parametrize("tkr", [0.5, 0.2])
def test_mask_mode_passes_the_conformance_kit(check, tkr):
    CHECKS[check](MaskedDynamicViT, tkr)
