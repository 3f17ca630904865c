"""The recording strategy: same decisions as the strategy it wraps, a record per capture."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from viz_builders import SPEC, FirstFeature

from sparsekit.sparsity import (
    ComposedStrategy,
    ExplicitSchedule,
    KeepSchedule,
    SiteContext,
    SparsityState,
    StoreBuffer,
    StrategyConfig,
    Stream,
    StreamPolicy,
    TopKRouter,
)
from sparsekit.viz.record import RecordingStrategy
from sparsekit.viz.stages import KEPT, REACTIVATED, STORED


def store_half_at_layer_1() -> ComposedStrategy:
    """Queries: half kept before decoder layer 1, the stored half back before layer 2."""
    strategy = ComposedStrategy(StrategyConfig(), SPEC)
    schedule = KeepSchedule(ExplicitSchedule({1: 0.5}), reactivate_at=2)
    strategy.policies["decoder"] = StreamPolicy(
        FirstFeature(), TopKRouter(), StoreBuffer(), schedule
    )
    return strategy


def run_decoder(strategy, state: SparsityState) -> tuple[list[Stream], Stream]:
    """Three decoder sites; each layer moves its queries' reference points 10 m forward."""
    x = torch.tensor([[[3.0], [0.0], [2.0], [1.0]]])
    ref = torch.arange(12, dtype=torch.float32).view(1, 4, 3)
    stream = Stream.dense(x, {"ref": ref})
    entered = []
    for layer in range(3):
        ctx = SiteContext(kind="decoder", layer=layer, spec=SPEC)
        stream = strategy.enter(stream, ctx, state)
        entered.append(stream)
        moved = stream.fields["ref"] + torch.tensor([10.0, 0.0, 0.0])
        stream = strategy.exit(replace(stream, fields={"ref": moved}), ctx, state)
    return entered, strategy.finish(stream, ctx, state)


def test_the_wrapper_changes_no_decision_of_the_strategy():
    inner = store_half_at_layer_1()
    plain, _ = run_decoder(inner, SparsityState())
    recorder = RecordingStrategy(inner)
    with recorder.capture():
        wrapped, _ = run_decoder(recorder, SparsityState())
    for a, b in zip(plain, wrapped, strict=True):
        assert torch.equal(a.index, b.index) and torch.equal(a.x, b.x)


def test_the_record_holds_each_sites_active_positions_and_their_categories():
    recorder = RecordingStrategy(store_half_at_layer_1())
    with recorder.capture() as record:
        run_decoder(recorder, SparsityState())
    assert [s.name for s in record.sites] == ["decoder.0", "decoder.1", "decoder.2"]
    np.testing.assert_array_equal(record.sites[1].index, [[0, 2]])
    k, s, r = KEPT, STORED, REACTIVATED
    np.testing.assert_array_equal(
        record.categories("decoder")[:, 0], [[k, k, k, k], [k, s, k, s], [k, r, k, r]]
    )
    assert record.stage_starts("decoder") == [0, 1, 2]


def test_stored_queries_keep_the_reference_point_they_were_set_aside_with():
    recorder = RecordingStrategy(store_half_at_layer_1())
    with recorder.capture() as record:
        run_decoder(recorder, SparsityState())
    start = np.arange(12, dtype=np.float32).reshape(4, 3)
    # Before layer 2: queries 0 and 2 went through layers 0 and 1, queries 1 and 3 layer 0 only.
    expected = start + np.array([[20.0], [10.0], [20.0], [10.0]]) * np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(record.sites[2].ref[0], expected)


def test_the_final_stream_is_recorded_complete_and_in_order():
    recorder = RecordingStrategy(store_half_at_layer_1())
    with recorder.capture() as record:
        _, final = run_decoder(recorder, SparsityState())
    np.testing.assert_array_equal(record.final["decoder"].index, [[0, 1, 2, 3]])
    assert torch.equal(record.final["decoder"].fields["ref"], final.fields["ref"])


def test_nothing_is_recorded_outside_a_capture():
    recorder = RecordingStrategy(store_half_at_layer_1())
    with recorder.capture() as record:
        run_decoder(recorder, SparsityState())
    run_decoder(recorder, SparsityState())
    assert len(record.sites) == 3
