"""Mutation tests of the conformance kit: strategies that each break one rule of the contract
the way a plugin author might by mistake, and the check that names what is wrong."""

from __future__ import annotations

import textwrap
import time
from dataclasses import replace

import pytest
import torch
from conformance_mutants_base import LinearScorer, Stored, failures
from torch import nn

from sparsekit.sparsity import (
    DropBuffer,
    GumbelTopKRouter,
    MergeBuffer,
    RandomRouter,
    Routing,
    Scores,
    StoreBuffer,
    WindowTopKRouter,
)
from sparsekit.sparsity.routers import top_k_split


class Dropped(Stored):
    """A correct strategy: as `Stored`, the rest dropped for good."""

    reactivate = False

    def make_buffer(self, kind):
        return DropBuffer()


class Merged(Stored):
    """A correct ToC3D-like strategy: per-window top-k of tokens, the rest merged, unmerged."""

    kinds = ("backbone",)
    reactivate = False

    def make_router(self, kind):
        return WindowTopKRouter()

    def make_buffer(self, kind):
        return MergeBuffer()


@pytest.mark.parametrize("cls", [Stored, Dropped, Merged])
def test_correct_store_drop_and_merge_strategies_pass_every_check(cls):
    assert failures(cls) == {}


# ---- the dense layout ------------------------------------------------------------------


class StaleStore(StoreBuffer):
    """Restores stored items with their features at the first split, not when they left."""

    def split(self, stream, routing, scores, state, key):
        state.stash.setdefault(key + ".first", stream)
        return super().split(stream, routing, scores, state, key)

    def restore(self, stream, state, key):
        first = state.stash.pop(key + ".first", None)
        for part in state.stash.pop(key, []):
            x = torch.gather(first.sorted().x, 1, part.index.unsqueeze(-1).expand_as(part.x))
            stream = stream.concat(part.with_x(x))
        return stream.sorted()


def test_reactivated_items_with_stale_features_fail_restores_dense_layout():
    class Stale(Stored):
        def make_buffer(self, kind):
            return StaleStore()

    message = failures(Stale)["restores_dense_layout"]
    assert "decoder item" in message and "stale features" in message


def test_finish_that_returns_the_input_stream_fails_even_without_parameters():
    class NormScorer(nn.Module):
        def forward(self, stream, ctx, state):
            return Scores(score=stream.x.detach().norm(dim=-1))

    class InputBack(Dropped):
        def make_scorer(self, kind, dim):
            return NormScorer()

        def enter(self, stream, ctx, state):
            state.stash.setdefault("input." + ctx.kind, stream)
            return super().enter(stream, ctx, state)

        def finish(self, stream, ctx, state):
            super().finish(stream, ctx, state)
            return state.stash.pop("input." + ctx.kind)

    message = failures(InputBack)["restores_dense_layout"]
    assert "0.00 blocks' residuals" in message and "stale features" in message


def test_an_item_lost_and_another_repeated_is_named_not_called_out_of_order():
    class TwiceRouter(GumbelTopKRouter):
        def route(self, scores, keep, stream, ctx):
            routing = super().route(scores, keep, stream, ctx)
            kept = routing.keep.clone()
            kept[:, 0] = kept[:, 1]
            return replace(routing, keep=kept)

    class Twice(Stored):
        def make_router(self, kind):
            return TwiceRouter()

    found = failures(Twice)
    assert "lost items" in found["restores_dense_layout"]
    assert "more than once" in found["restores_dense_layout"]
    assert "times" in found["keep_counts"]


def merge_with(residual):
    """A merge buffer whose unmerge hands merged items `residual(delta)` instead of `delta`."""

    class OffMerge(MergeBuffer):
        def after_block(self, stream, state, key):
            merged = state.stash.get(key)
            if merged is None:
                return stream
            k = merged.routing.keep.shape[1]
            delta = stream.x[:, k:] - merged.rep_in
            x = torch.cat([stream.x[:, :k], merged.rep_in + residual(delta)], 1)
            return super().after_block(stream.with_x(x), state, key)

    class OffMerged(Merged):
        def make_buffer(self, kind):
            return OffMerge()

    return OffMerged


@pytest.mark.parametrize(
    ("residual", "says"),
    [
        (lambda d: -d, "flips or repeats"),
        (lambda d: 2 * d, "flips or repeats"),
        (lambda d: 0.5 * d, "not a share of it"),
    ],
    ids=["flipped", "doubled", "halved"],
)
def test_an_unmerge_that_is_off_fails_restores_dense_layout(residual, says):
    message = failures(merge_with(residual))["restores_dense_layout"]
    assert "a representative of it" in message and says in message


def test_a_stream_whose_fields_stay_behind_fails_with_the_field_named():
    class SlicedFields(Dropped):
        def enter(self, stream, ctx, state):
            out = super().enter(stream, ctx, state)
            if out.count < stream.count:
                out = replace(out, fields={k: v[:, : out.count] for k, v in stream.fields.items()})
            return out

    message = failures(SlicedFields)["keep_counts"]
    assert "field 'pos'" in message and "Stream.gather" in message


def test_a_scorer_that_changes_its_input_in_place_is_named():
    class Centring(LinearScorer):
        def forward(self, stream, ctx, state):
            x = stream.x
            x -= x.mean(-1, keepdim=True)
            return Scores(score=self.proj(x).squeeze(-1))

    class InPlace(Stored):
        def make_scorer(self, kind, dim):
            return Centring(dim)

    message = failures(InPlace)["restores_dense_layout"]
    assert "enter at backbone." in message and "in place" in message


def test_a_strategy_that_routes_nothing_early_in_a_warm_up_must_not_crash():
    class StrictDrop(DropBuffer):
        def restore(self, stream, state, key):
            for stored in state.stash.pop(key):  # KeyError where nothing was routed
                stream = stream.concat(stored)
            return stream.sorted()

    class Strict(Dropped):
        def make_buffer(self, kind):
            return StrictDrop()

    message = failures(Strict)["restores_dense_layout"]
    assert "step 0 of a linear warm-up" in message and "KeyError" in message


# ---- keep counts and records -----------------------------------------------------------


def test_keeping_two_more_in_training_only_fails_keep_counts():
    class PlusTwo(GumbelTopKRouter):
        def route(self, scores, keep, stream, ctx):
            return super().route(scores, keep + 2 if ctx.training else keep, stream, ctx)

    class Greedy(Stored):
        def make_router(self, kind):
            return PlusTwo()

    assert "(training)" in failures(Greedy)["keep_counts"]


def test_an_enter_of_ones_own_without_state_record_fails_keep_counts():
    class Unrecorded(Stored):
        def enter(self, stream, ctx, state):
            return self.policy(ctx.kind).enter(stream, ctx, state)

    assert "state.record(ctx, stream)" in failures(Unrecorded)["keep_counts"]


def test_recording_the_stream_before_it_is_thinned_fails_keep_counts():
    class Early(Stored):
        def enter(self, stream, ctx, state):
            state.record(ctx, stream)
            return self.policy(ctx.kind).enter(stream, ctx, state)

    assert "after thinning" in failures(Early)["keep_counts"]


# ---- determinism and state -------------------------------------------------------------


def test_routing_from_the_global_generator_is_reproducible_and_passes():
    # The trainer seeds torch's global generator and checkpoints its state: dropout in a
    # scorer, or F.gumbel_softmax, draw from it and are no fault.
    class GlobalRandom(RandomRouter):
        def route(self, scores, keep, stream, ctx):
            kept, rest = top_k_split(torch.rand(scores.shape), keep)
            return Routing(keep=kept, rest=rest)

    class Global(Dropped):
        def make_scorer(self, kind, dim):
            return None

        def make_router(self, kind):
            return GlobalRandom()

    assert failures(Global) == {}


def test_routing_from_a_generator_seeded_by_the_clock_fails_seeded_determinism():
    class ClockRandom(RandomRouter):
        def route(self, scores, keep, stream, ctx):
            g = torch.Generator().manual_seed(time.perf_counter_ns())
            kept, rest = top_k_split(torch.rand(scores.shape, generator=g), keep)
            return Routing(keep=kept, rest=rest)

    class Unseeded(Dropped):
        def make_scorer(self, kind, dim):
            return None

        def make_router(self, kind):
            return ClockRandom()

    assert "ctx.generator" in failures(Unseeded)["seeded_determinism"]


def test_scores_that_remember_the_last_pass_fail_seeded_determinism():
    class Remembering(LinearScorer):
        def forward(self, stream, ctx, state):
            score = self.proj(stream.x).squeeze(-1)
            prev = getattr(self, "prev", None)
            self.prev = score.detach()
            fresh = prev is None or prev.shape != score.shape
            return Scores(score=score if fresh else score + prev)

    class Stateful(Stored):
        def make_scorer(self, kind, dim):
            return Remembering(dim)

    message = failures(Stateful)["seeded_determinism"]
    assert "scorer.prev" in message and "SparsityState" in message


def test_keeping_the_last_routing_on_the_module_fails_seeded_determinism():
    class Remembers(Stored):
        def enter(self, stream, ctx, state):
            out = super().enter(stream, ctx, state)
            self.last_index = out.index
            return out

    assert "last_index" in failures(Remembers)["seeded_determinism"]


# ---- gradients, batches, NaN -----------------------------------------------------------


def test_a_detached_query_scorer_beside_a_working_token_scorer_fails_gradients():
    class Detached(LinearScorer):
        def forward(self, stream, ctx, state):
            return Scores(score=super().forward(stream, ctx, state).score.detach())

    class HalfDetached(Stored):
        def make_scorer(self, kind, dim):
            return Detached(dim) if kind == "decoder" else LinearScorer(dim)

    assert "policies.decoder" in failures(HalfDetached)["gradients_reach_scorers"]


def test_a_scorer_centred_over_the_batch_fails_batch_rows_independent():
    class BatchCentred(nn.Module):
        def __init__(self, dim):
            super().__init__()
            self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 1))

        def forward(self, stream, ctx, state):
            return Scores(score=self.mlp(stream.x - stream.x.mean(dim=(0, 1))).squeeze(-1))

    class Leaky(Stored):
        def make_scorer(self, kind, dim):
            return BatchCentred(dim)

    assert "samples 1 and 2 changed" in failures(Leaky)["batch_rows_independent"]


def test_one_rows_routing_used_for_every_row_fails_batch_rows_independent():
    class FirstRow(GumbelTopKRouter):
        def route(self, scores, keep, stream, ctx):
            r = super().route(scores, keep, stream, ctx)
            b = scores.shape[0]
            mask = None if r.mask is None else r.mask[:1].expand(b, -1)
            return replace(
                r, keep=r.keep[:1].expand(b, -1), rest=r.rest[:1].expand(b, -1), mask=mask
            )

    class OneRow(Stored):
        def make_router(self, kind):
            return FirstRow()

    assert "samples 1 and 2 changed" in failures(OneRow)["batch_rows_independent"]


def test_nan_scores_at_inference_fail_no_nan_with_the_scorer_named():
    class LogScorer(LinearScorer):
        def forward(self, stream, ctx, state):
            s = self.proj(stream.x).squeeze(-1)
            return Scores(score=s if ctx.training else s.log())

    class NaNScores(Stored):
        def make_scorer(self, kind, dim):
            return LogScorer(dim)

    message = failures(NaNScores)["no_nan"]
    assert "scores of policies.backbone.scorer" in message and "training=False" in message


# ---- through the command line ----------------------------------------------------------

MUTANT_PLUGIN = '''
import time

import torch
from sparsekit.sparsity import ComposedStrategy, DropBuffer, RandomRouter, Routing, StreamPolicy
from sparsekit.sparsity.plan import SparseConfig, plan_schedule
from sparsekit.sparsity.routers import top_k_split


class ClockRandom(RandomRouter):
    def route(self, scores, keep, stream, ctx):
        g = torch.Generator().manual_seed(time.perf_counter_ns())
        kept, rest = top_k_split(torch.rand(scores.shape, generator=g), keep)
        return Routing(keep=kept, rest=rest)


class UnseededStrategy(ComposedStrategy):
    """Random tokens from a generator seeded by the clock."""

    config_class = SparseConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        self.policies["backbone"] = StreamPolicy(
            None, ClockRandom(), DropBuffer(), plan_schedule(config, spec, "backbone", False)
        )
'''


def test_check_plugin_fails_a_mutant_with_one_line_per_failing_check(tmp_path, cli_process):
    site = tmp_path / "site"
    (site / "unseeded_plugin").mkdir(parents=True)
    (site / "unseeded_plugin" / "__init__.py").write_text(textwrap.dedent(MUTANT_PLUGIN))
    info = site / "sparsekit_unseeded-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: sparsekit-unseeded\nVersion: 1.0\n"
    )
    (info / "entry_points.txt").write_text(
        "[sparsekit.strategies]\nunseeded = unseeded_plugin:UnseededStrategy\n"
    )
    checked = cli_process("check-plugin", "unseeded", pythonpath=[site])
    assert checked.returncode == 1 and "Traceback" not in checked.stderr
    failed = [line for line in checked.stdout.splitlines() if line.startswith("FAIL")]
    # Routing that differs run to run also lets a sample's result change with another's.
    assert [line.split(":")[0] for line in failed] == [
        f"FAIL {check} (tkr {tkr})"
        for tkr in (0.5, 0.2)
        for check in ("seeded_determinism", "batch_rows_independent")
    ]
    assert all("ctx.generator" in line for line in failed if "seeded_determinism" in line)
    assert "unseeded: 8 passed, 4 failed" in checked.stdout
