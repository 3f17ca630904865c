"""Every registered strategy passes the conformance kit: a new plugin is tested the day it lands."""

import pytest

from sparsekit import registry
from sparsekit.testing import CHECKS, RATIOS


@pytest.mark.parametrize("tkr", RATIOS)
@pytest.mark.parametrize("check", sorted(CHECKS))
@pytest.mark.parametrize("name", registry.names())
def test_registered_strategy_conforms(name, check, tkr):
    CHECKS[check](registry.get(name), tkr)


def test_random_strategy_really_thins_both_streams():
    from sparsekit.testing.conformance import build_strategy, run_pass

    result = run_pass(build_strategy(registry.get("random"), 0.3), training=False, identity=False)
    assert min(result.counts[f"backbone.{i}"] for i in range(6)) < result.totals["backbone"]
    assert min(result.counts[f"decoder.{i}"] for i in range(4)) < result.totals["decoder"]


def test_kit_catches_a_strategy_that_loses_items():
    from sparsekit.sparsity import Strategy

    class Lossy(Strategy):
        def enter(self, stream, ctx, state):
            return stream.gather(stream.index[:, : stream.count - 1] * 0 + 0)

    with pytest.raises(AssertionError, match="items after finish"):
        CHECKS["restores_dense_layout"](Lossy, 0.5)
