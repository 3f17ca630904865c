"""Tools for testing strategies: the conformance kit every registered strategy must pass."""

from sparsekit.testing.conformance import CHECKS, RATIOS, CheckResult, run_checks

__all__ = ["CHECKS", "RATIOS", "CheckResult", "run_checks"]
