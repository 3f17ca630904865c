"""Mutation tests of the conformance kit, second round: strategies that a plugin author might
write by mistake and that break the detector (batch 1, dtypes, losses, in-place exits), each
with the check that names what is wrong, and mistakes the kit already caught, pinned."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from conformance_mutants_base import LinearScorer, Stored, failures

from sparsekit import registry
from sparsekit.sparsity import (
    GumbelTopKRouter,
    Scores,
)
from sparsekit.testing import CHECKS


class AuxScorer(LinearScorer):
    """A scorer with an auxiliary loss of its own (`Scores.losses`), as DynamicViT's has."""

    def forward(self, stream, ctx, state):
        score = self.proj(stream.x).squeeze(-1)
        return Scores(score=score, losses={"aux": score.sigmoid().mean()})


class WithAux(Stored):
    def make_scorer(self, kind, dim):
        return AuxScorer(dim)


def test_a_correct_strategy_with_scorer_losses_passes_every_check():
    assert failures(WithAux) == {}


# ---- missed by the old kit -------------------------------------------------------------


def test_a_scorer_that_squeezes_away_the_batch_fails_at_batch_one():
    # `squeeze()` also drops the single query row of a batch of one: inference on one sample
    # (the common deployment case) crashes, while batches of 2 and 3 run.
    class Squeezing(LinearScorer):
        def forward(self, stream, ctx, state):
            return Scores(score=self.proj(stream.x).squeeze())

    class Squeezed(Stored):
        def make_scorer(self, kind, dim):
            return Squeezing(dim)

    found = failures(Squeezed)
    assert list(found) == ["batch_rows_independent"]
    assert "batch 1" in found["batch_rows_independent"]
    assert "squeeze(-1)" in found["batch_rows_independent"]


def test_finish_that_returns_float64_features_fails_restores_dense_layout():
    # Equal values compare equal across dtypes: the old kit let a float64 stream through.
    class Double(Stored):
        def finish(self, stream, ctx, state):
            out = super().finish(stream, ctx, state)
            return out.with_x(out.x.double())

    message = failures(Double)["restores_dense_layout"]
    assert "x is torch.float64" in message and "went in as torch.float32" in message


def test_finish_that_returns_an_int32_index_fails_restores_dense_layout():
    class Int32(Stored):
        def finish(self, stream, ctx, state):
            out = super().finish(stream, ctx, state)
            return replace(out, index=out.index.int())

    message = failures(Int32)["restores_dense_layout"]
    assert "index is torch.int32" in message and "torch.int64" in message


def test_a_loss_that_is_not_a_scalar_is_named():
    class PerSample(Stored):
        def losses(self, state, targets):
            return {**super().losses(state, targets), "ratio": torch.ones(3)}

    message = failures(PerSample)["no_nan"]
    assert "loss ratio is a tensor of shape (3,)" in message and "scalar" in message


def test_losses_that_drop_the_scorers_losses_fail_no_nan():
    # Overriding `losses` without `super()` silently switches the scorers' losses off.
    class OwnOnly(WithAux):
        def losses(self, state, targets):
            return {"mine": torch.zeros(())}

    message = failures(OwnOnly)["no_nan"]
    assert "leaves out aux" in message and "super().losses" in message


def test_an_exit_that_changes_the_block_output_in_place_is_named():
    class Bumps(Stored):
        def exit(self, stream, ctx, state):
            if ctx.kind == "backbone":
                stream.x[:, :1] += 1.0
            return super().exit(stream, ctx, state)

    message = failures(Bumps)["restores_dense_layout"]
    assert "exit at backbone.0 changed the x" in message and "in place" in message


# ---- caught before, pinned -------------------------------------------------------------


class Reversed(Stored):
    """Restores every item, labelled in order, but with the features in reverse order."""

    def finish(self, stream, ctx, state):
        out = super().finish(stream, ctx, state)
        return out.with_x(out.x.flip(1))


class Unsorted(Stored):
    """Restores every item but leaves the stream unsorted (index and features permuted)."""

    def finish(self, stream, ctx, state):
        out = super().finish(stream, ctx, state)
        return out.gather(torch.arange(out.count - 1, -1, -1).expand(out.x.shape[0], -1))


class NoFields(Stored):
    """Drops "pos" and "ref" from the complete stream."""

    def finish(self, stream, ctx, state):
        out = super().finish(stream, ctx, state)
        return replace(out, fields={k: v for k, v in out.fields.items() if k not in ("pos", "ref")})


class MoreAtInference(Stored):
    """Keeps three items more at inference than in training."""

    def make_router(self, kind):
        class Router(GumbelTopKRouter):
            def route(self, scores, keep, stream, ctx):
                more = keep if ctx.training else min(keep + 3, scores.shape[1])
                return super().route(scores, more, stream, ctx)

        return Router()


class Undeclared(Stored):
    """Also sets the last 4 tokens aside at backbone.5, a site its schedule leaves dense."""

    def enter(self, stream, ctx, state):
        out = super().enter(stream, ctx, state)
        if ctx.name == "backbone.5":
            order = torch.arange(out.count).expand(out.x.shape[0], -1)
            state.stash["extra"] = out.gather(order[:, -4:])
            out = out.gather(order[:, :-4])
            state.record(ctx, out)
        return out

    def finish(self, stream, ctx, state):
        if ctx.kind == "backbone":
            stream = stream.concat(state.stash.pop("extra"))
        return super().finish(stream, ctx, state)


class Growing(Stored):
    """Appends to a list on itself at every site."""

    def __init__(self, config, spec):
        super().__init__(config, spec)
        self.seen = []

    def enter(self, stream, ctx, state):
        self.seen.append(ctx.name)
        return super().enter(stream, ctx, state)


class SomeNaN(Stored):
    """Scores every fifth item NaN."""

    def make_scorer(self, kind, dim):
        class Scorer(LinearScorer):
            def forward(self, stream, ctx, state):
                score = self.proj(stream.x).squeeze(-1)
                return Scores(score=torch.where(stream.index % 5 == 0, torch.nan, score))

        return Scorer(dim)


@pytest.mark.parametrize(
    ("cls", "check", "says"),
    [
        (Reversed, "restores_dense_layout", "features changed through identity blocks"),
        (Unsorted, "restores_dense_layout", "out of order"),
        (NoFields, "restores_dense_layout", "field 'pos' changed"),
        (MoreAtInference, "keep_counts", "(inference)"),
        (Undeclared, "keep_counts", "backbone.5 processed 92 of 96 items (inference)"),
        (Growing, "seeded_determinism", "sets seen on itself"),
        (SomeNaN, "no_nan", "scores of policies.backbone.scorer hold NaN"),
    ],
    ids=[
        "reversed",
        "unsorted",
        "no-fields",
        "more-at-inference",
        "undeclared-site",
        "growing",
        "some-nan",
    ],
)
def test_mistakes_the_kit_already_caught(cls, check, says):
    assert says in failures(cls)[check]


@pytest.mark.parametrize("check", ["restores_dense_layout", "batch_rows_independent", "no_nan"])
@pytest.mark.parametrize("name", ["random", "dynamicvit", "toc3d", "store3d", "dense"])
def test_built_in_strategies_pass_the_extended_checks(name, check):
    CHECKS[check](registry.get(name), 0.2)
