"""Benchmarks: latency at batch 1, FLOPs, keep ratios and buffer memory, recipes side by side."""
