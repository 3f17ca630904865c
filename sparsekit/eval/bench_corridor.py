"""Benchmark of `corridor_distance`: `python -m sparsekit.eval.bench_corridor [--agents N]`.

Seeded agents with 11 future boxes each (5 s at 2 Hz), a tenth of the timesteps absent,
around an ego driving a gentle curve; prints agents per second of wall and of CPU time (best
of `--repeats`; CPU time is the figure to compare on a shared machine).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sparsekit.eval.corridor import corridor_distance
from sparsekit.eval.relevance import D_MIN, HORIZON_STEPS, relevant_within


def synthetic_futures(agents: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ego `(T, 5)` and agents `(N, T, 5)` futures as `[x, y, length, width, yaw]`."""
    rng = np.random.default_rng(seed)
    t = np.arange(HORIZON_STEPS) * 0.5
    ego = np.stack(
        [8.0 * t, 0.2 * t**2, np.full_like(t, 4.6), np.full_like(t, 1.9), 0.05 * t], axis=1
    )
    start = rng.uniform(-60, 60, (agents, 1, 2))
    velocity = rng.normal(0, 5, (agents, 1, 2))
    xy = start + velocity * t[None, :, None]
    size = np.broadcast_to(rng.uniform(0.5, 10, (agents, 1, 2)), (agents, HORIZON_STEPS, 2))
    yaw = np.arctan2(velocity[..., 1:], velocity[..., :1]) + 0 * t[None, :, None]
    futures = np.concatenate([xy, size, yaw], axis=2)
    futures[rng.random((agents, HORIZON_STEPS)) < 0.1] = np.nan
    return ego, futures


def main(argv: list[str] | None = None) -> None:
    """Time `corridor_distance` and print agents per second."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    ego, agents = synthetic_futures(args.agents)
    best = best_cpu = np.inf
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        distance = corridor_distance(ego, agents)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    relevant = float(np.mean(relevant_within(distance, D_MIN)))
    print(
        f"corridor_distance: {args.agents} agents x {HORIZON_STEPS} steps: {best:.3f} s wall = "
        f"{args.agents / best:,.0f} agents/s; {best_cpu:.3f} s CPU = "
        f"{args.agents / best_cpu:,.0f} agents/s ({100 * relevant:.1f}% within {D_MIN} m)"
    )


if __name__ == "__main__":
    main()
