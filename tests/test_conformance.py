"""Every registered strategy passes the conformance kit: a new plugin is tested the day it lands."""

import pytest
import torch

from sparsekit import registry
from sparsekit.testing import CHECKS, RATIOS
from sparsekit.testing.conformance import SPEC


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


def test_a_router_of_ones_own_needs_only_route():
    # The README's Router contract is `route`; the kit's count check allows such a router one
    # item of rounding a row instead of asking it for a tolerance.
    from sparsekit.sparsity import ComposedStrategy, DropBuffer, Routing, StreamPolicy
    from sparsekit.sparsity.plan import SparseConfig, plan_schedule

    class FirstItems:
        def route(self, scores, keep, stream, ctx):
            order = torch.arange(stream.count).expand(scores.shape[0], -1)
            return Routing(keep=order[:, :keep], rest=order[:, keep:])

    class First(ComposedStrategy):
        config_class = SparseConfig

        def __init__(self, config, spec):
            super().__init__(config, spec)
            self.policies["backbone"] = StreamPolicy(
                scorer=None,
                router=FirstItems(),
                buffer=DropBuffer(),
                schedule=plan_schedule(config, spec, "backbone", reactivate=False),
            )

    strategy = First(SparseConfig(name="first", tkr=0.5), SPEC)
    assert strategy.count_tolerance("backbone") == 1
    CHECKS["keep_counts"](First, 0.5)
