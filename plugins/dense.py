"""The dense baseline: every token and every query is processed at every site."""

from __future__ import annotations

from sparsekit.sparsity import Strategy


class DenseStrategy(Strategy):
    """No sparsity: the dense detector (StreamPETR) that every strategy is compared against."""
