"""`--shard I/N`: one job's share of a grid's runs, every N-th run starting at I, so that N
jobs side by side run each of the grid's runs once."""

from __future__ import annotations

import re

from sparsekit.errors import UserError
from sparsekit.grid.expand import Run

# `I/N` in ASCII digits only (`int` also takes "1_0", " 1" and other scripts' digits).
SHARD = re.compile(r"([0-9]+)/([0-9]+)")


def parse_shard(text: str) -> tuple[int, int]:
    """`I/N` as (I, N) with 0 <= I < N, both written in plain decimal digits."""
    match = SHARD.fullmatch(text)
    i, n = (int(match[1]), int(match[2])) if match else (-1, 0)
    if not 0 <= i < n:
        raise UserError(f"{text!r} is not I/N with 0 <= I < N; write e.g. 0/4", file="--shard")
    return i, n


def check_shard(runs: list[Run], shard: tuple[int, int] | None) -> None:
    """A shard holds at least one of the grid's runs (I below the number of runs)."""
    if shard is not None and shard[0] >= len(runs):
        i, n = shard
        raise UserError(
            f"{i}/{n} selects none of the grid's {len(runs)} runs; use I below {len(runs)} "
            f"(at most {len(runs)} shards)",
            file="--shard",
        )


def shard_runs(runs: list[Run], shard: tuple[int, int] | None) -> list[Run]:
    """Every N-th run starting at I (all runs without a shard)."""
    if shard is None:
        return runs
    i, n = shard
    return runs[i::n]
