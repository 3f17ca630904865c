"""Tools for testing strategies: the conformance kit every registered strategy must pass."""

from sparsekit.testing.conformance import CHECKS, RATIOS, CheckResult, run_checks
from sparsekit.testing.synthetic import synthetic_taps

__all__ = ["CHECKS", "RATIOS", "CheckResult", "run_checks", "synthetic_taps"]
