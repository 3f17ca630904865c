"""The conformance-kit mutation tests' common parts: a correct strategy to break, and the
checks a strategy fails."""

from __future__ import annotations

from torch import nn

from sparsekit.errors import describe_error
from sparsekit.sparsity import ComposedStrategy, GumbelTopKRouter, Scores, StoreBuffer, StreamPolicy
from sparsekit.sparsity.plan import SparseConfig, plan_schedule
from sparsekit.testing import CHECKS


class LinearScorer(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.proj = nn.Linear(dim, 1)

    def forward(self, stream, ctx, state):
        return Scores(score=self.proj(stream.x).squeeze(-1))


class Stored(ComposedStrategy):
    """A correct strategy: learned scores, Gumbel top-k, both streams stored and reactivated."""

    config_class = SparseConfig
    kinds = ("backbone", "decoder")
    reactivate = True

    def make_scorer(self, kind, dim):
        return LinearScorer(dim)

    def make_router(self, kind):
        return GumbelTopKRouter()

    def make_buffer(self, kind):
        return StoreBuffer()

    def __init__(self, config, spec):
        super().__init__(config, spec)
        for kind in self.kinds:
            self.policies[kind] = StreamPolicy(
                scorer=self.make_scorer(kind, spec.dim(kind)),
                router=self.make_router(kind),
                buffer=self.make_buffer(kind),
                schedule=plan_schedule(config, spec, kind, reactivate=self.reactivate),
            )


def failures(cls, tkr=0.5):
    """`{check: message}` of every check the strategy fails at `tkr`."""
    out = {}
    for check, fn in CHECKS.items():
        try:
            fn(cls, tkr)
        except Exception as err:
            out[check] = describe_error(err)
    return out
