"""SToRe3D's schedules, reactivation, ablation switches and recipe keys."""

from __future__ import annotations

import pytest
import torch
from sparsekit_plugins.store3d import LKR_TABLES, SToRe3DConfig, SToRe3DStrategy
from sparsekit_plugins.store3d.config import TABLE_MKR

from sparsekit.errors import UserError
from sparsekit.recipe.validate import build
from sparsekit.sparsity import DetectorSpec
from sparsekit.sparsity.schedules import keep_count, quadratic_lkr
from sparsekit.testing.conformance import run_pass, synthetic_streams

# A ViT-B-shaped detector at toy widths: 12 blocks, global at 1-based 2, 4, ..., 12.
VITB = DetectorSpec(
    backbone_layers=12,
    backbone_dim=16,
    global_layers=(1, 3, 5, 7, 9, 11),
    window=3,
    grid=(4, 6),
    views=2,
    decoder_layers=6,
    decoder_dim=16,
    num_queries=50,
)
VITL = DetectorSpec(**{**VITB.__dict__, "backbone_layers": 24,
                       "global_layers": tuple(range(2, 24, 3))})  # fmt: skip


def strategy(spec: DetectorSpec = VITB, **keys) -> SToRe3DStrategy:
    config = SToRe3DConfig(**keys)
    config.validate()
    torch.manual_seed(0)
    return SToRe3DStrategy(config, spec)


@pytest.mark.parametrize("tkr", [0.5, 0.3, 0.1])
def test_default_schedule_is_the_quadratic_lkr_at_the_default_sites(tkr):
    s = strategy(tkr=tkr)
    # Tokens: before the global blocks but the first and last ones (0-based 3, 5, 7, 9).
    assert s.planned_ratios("backbone") == {
        i: pytest.approx(tkr + (1 - tkr) * (1 - (i + 1) / 12) ** 2) for i in (3, 5, 7, 9)
    }
    # Queries: before every decoder layer but the first and the last.
    assert s.planned_ratios("decoder") == {
        i: pytest.approx(quadratic_lkr(tkr, i + 1, 6)) for i in (1, 2, 3, 4)
    }


@pytest.mark.parametrize(
    ("table", "spec", "tkr", "want"),
    [
        ("vit-b", VITB, 0.5, {5: 0.63, 7: 0.53, 9: 0.50}),
        ("vit-b", VITB, 0.3, {5: 0.48, 7: 0.32, 9: 0.30}),
        ("vit-b", VITB, 0.1, {5: 0.33, 7: 0.16, 9: 0.10}),
        ("vit-l", VITL, 0.5, {8: 0.63, 14: 0.53, 20: 0.50}),
        ("vit-l", VITL, 0.3, {8: 0.48, 14: 0.34, 20: 0.30}),
        ("vit-l", VITL, 0.1, {8: 0.33, 14: 0.16, 20: 0.10}),
    ],
)
def test_lkr_table_reproduces_the_supplement_exactly(table, spec, tkr, want):
    s = strategy(spec, tkr=tkr, lkr_table=table)
    assert s.planned_ratios("backbone") == want
    # LKR of the last layer is 1.00: the stored tokens are back for it.
    fractions = s.planned_fractions("backbone")
    assert fractions[-1] == 1.0
    assert fractions[max(want)] == want[max(want)]


@pytest.mark.parametrize(("table", "spec"), [("vit-b", VITB), ("vit-l", VITL)])
def test_each_table_half_gives_its_printed_mean_keep_ratio(table, spec):
    for tkr, mkr in TABLE_MKR[table].items():
        s = strategy(spec, tkr=tkr, lkr_table=table)
        fractions = s.planned_fractions("backbone")
        assert sum(fractions) / len(fractions) == pytest.approx(mkr, abs=0.025)


def test_explicit_toml_expresses_the_supplement_table():
    table = {"name": "store3d", "tkr": 0.5, "tokens": {"layers": [5, 7, 9],
                                                       "ratios": [0.63, 0.53, 0.50]}}  # fmt: skip
    config = build(SToRe3DConfig, table, file="store3d-1_2.toml", prefix="strategy")
    s = SToRe3DStrategy(config, VITB)
    assert s.planned_ratios("backbone") == strategy(tkr=0.5, lkr_table="vit-b").planned_ratios(
        "backbone"
    )
    assert LKR_TABLES["vit-b"][0] == (5, 7, 9)


# Tokens per image, and per sample: from the first site on, a sample's two views are one row
# ranked together (`rank_tokens = "joint"`).
IMAGE, SAMPLE = 4 * 6, 2 * 4 * 6


def _counts(s, **kw):
    return run_pass(s, identity=True, spec=VITB, **{"training": False, **kw}).counts


def test_stored_items_return_before_the_last_layer_of_both_streams():
    counts = _counts(strategy(tkr=0.3))
    tokens, queries = SAMPLE, 50
    assert counts["backbone.10"] < tokens and counts["backbone.11"] == tokens
    assert counts["decoder.4"] < queries and counts["decoder.5"] == queries
    assert counts["backbone.9"] == keep_count(quadratic_lkr(0.3, 10, 12), tokens)


def test_remove_never_reactivates_but_still_restores_the_dense_layout():
    s = strategy(tkr=0.3, buffer="remove")
    result = run_pass(s, training=False, identity=True, spec=VITB)
    assert result.counts["backbone.11"] == result.counts["backbone.9"] < SAMPLE
    assert result.counts["decoder.5"] == result.counts["decoder.4"] < 50
    tokens, queries = synthetic_streams(VITB, 2, 0)
    assert torch.equal(result.outputs["backbone"].x, tokens.x)
    assert torch.equal(result.outputs["decoder"].x, queries.x)


def test_prune_images_leaves_the_queries_whole():
    counts = _counts(strategy(tkr=0.3, prune="images"))
    assert all(counts[f"decoder.{i}"] == 50 for i in range(6))
    assert counts["backbone.9"] < SAMPLE


def test_prune_objects_leaves_the_tokens_whole():
    counts = _counts(strategy(tkr=0.3, prune="objects"))
    assert all(counts[f"backbone.{i}"] == IMAGE for i in range(12))
    assert counts["decoder.4"] < 50


def test_the_supplement_table_leaves_tokens_whole_when_they_are_switched_off():
    """`tokens.enabled = false` beside `lkr_table`: before, the table's plan said enabled and
    the tokens were thinned all the same."""
    from sparsekit.sparsity import StreamPlan

    s = strategy(tkr=0.3, lkr_table="vit-b", tokens=StreamPlan(enabled=False))
    assert not s.config.prunes("backbone") and "backbone" not in s.policies
    counts = _counts(s)
    assert all(counts[f"backbone.{i}"] == IMAGE for i in range(12))
    assert counts["decoder.4"] < 50


def test_a_supplement_table_is_for_the_backbone_depth_it_was_printed_for():
    with pytest.raises(ValueError, match="lkr_table: 'vit-l' is the supplement's schedule of "
                       "the 24-block vit-l .* backbone has 12 blocks"):  # fmt: skip
        strategy(tkr=0.3, lkr_table="vit-l")
    assert strategy(VITL, tkr=0.3, lkr_table="vit-l").config.lkr_table == "vit-l"


def test_linear_warmup_starts_dense_and_flat_starts_at_the_target():
    linear = _counts(strategy(tkr=0.3, warmup="linear", warmup_steps=100), training=True, step=0)
    flat = _counts(strategy(tkr=0.3, warmup="flat"), training=True, step=0)
    # Every item: each image's before the first site (block 3), each sample's from it on.
    whole = {f"backbone.{i}": IMAGE if i < 3 else SAMPLE for i in range(12)}
    assert linear == {**whole, **{f"decoder.{i}": 50 for i in range(6)}}
    assert flat["backbone.9"] == keep_count(quadratic_lkr(0.3, 10, 12), SAMPLE)
    assert flat["decoder.4"] == keep_count(quadratic_lkr(0.3, 5, 6), 50)


def test_linear_warmup_is_halfway_at_half_the_steps():
    counts = _counts(strategy(tkr=0.3, warmup_steps=100), training=True, step=50)
    target = quadratic_lkr(0.3, 10, 12)
    assert counts["backbone.9"] == keep_count(1 - (1 - target) * 0.5, SAMPLE)


def test_store_buffers_hold_exactly_the_unkept_items():
    s = strategy(tkr=0.3)
    result = run_pass(s, training=False, identity=True, spec=VITB, batch=1)
    # The sample's tokens (one joint row), before reactivation; then its queries.
    tokens_stored = SAMPLE - result.counts["backbone.10"]
    queries_stored = 50 - result.counts["decoder.4"]
    assert tokens_stored == SAMPLE - keep_count(quadratic_lkr(0.3, 10, 12), SAMPLE)
    assert queries_stored == 50 - keep_count(quadratic_lkr(0.3, 5, 6), 50)
    want = max(tokens_stored, queries_stored) * 16 * 4  # fp32
    assert result.state.peak_buffer_bytes == want


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"variant": "both"}, "variant: 'both' is unknown; use one of det, plan"),
        ({"buffer": "drop"}, "buffer: 'drop' is unknown; use one of store, remove"),
        ({"prune": "tokens"}, "prune: 'tokens' is unknown"),
        ({"rel_loss_on": "some"}, "rel_loss_on: 'some' is unknown"),
        ({"warmup": "linear", "warmup_steps": 0}, "warmup_steps: 0 with warmup = 'linear'"),
        ({"lambda_rel": -1.0}, "lambda_rel: -1.0 is negative"),
        ({"tau": 0.0}, "tau: 0.0 is outside [0.001, 1000]"),
        ({"tau": 1e-320}, "tau: 1e-320 is outside [0.001, 1000]"),
        ({"top_queries": -3}, "top_queries: -3 is negative"),
        ({"lkr_table": "vit-b", "tkr": 0.4}, "tkr: 0.4 is not in the supplement's vit-b table"),
        ({"lkr_table": "vit-b", "tkr": 0.5, "tokens": {"layers": [3]}}, "lkr_table: 'vit-b' sets"),
    ],
)
def test_bad_keys_say_what_is_wrong_and_what_is_valid(keys, message):
    tokens = keys.pop("tokens", None)
    config = SToRe3DConfig(**keys)
    if tokens is not None:
        config.tokens.layers = tokens["layers"]
    with pytest.raises(ValueError) as err:
        config.validate()
    assert str(err.value).startswith(message)


def test_a_recipe_error_names_the_strategy_key():
    with pytest.raises(UserError) as err:
        build(SToRe3DConfig, {"lambda_rel": -1.0}, file="r.toml", prefix="strategy")
    assert "strategy.lambda_rel" in str(err.value)
