"""The dense baseline: every token and every query is processed at every site."""

from __future__ import annotations

from sparsekit.sparsity import Strategy
from sparsekit.sparsity.plan import SparseConfig


class DenseStrategy(Strategy):
    """No sparsity: the dense detector (StreamPETR) that every strategy is compared against.

    It accepts the keys that every thinning strategy shares (`tkr`, `tokens`, `queries`,
    `warmup`, `warmup_steps`) and ignores them, so any strategy recipe runs dense by changing
    its `[strategy] name` line alone.
    """

    config_class = SparseConfig
