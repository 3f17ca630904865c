"""`sparsekit bench`: what it measures, on a minuscule detector, and how it reports it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from sparsekit.bench import measure as measure_module
from sparsekit.bench.measure import HookClock
from sparsekit.commands.bench import print_table
from sparsekit.sparsity import DetectorSpec, SiteContext, SparsityState, Stream
from sparsekit.sparsity.strategy import Strategy, StrategyConfig

MICRO = Path(__file__).resolve().parent / "grid" / "micro.toml"


def test_bench_json_rows_in_the_order_given(cli, random_recipe: Path, monkeypatch) -> None:
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)  # a terminal
    code, out, err = cli(
        "bench", str(MICRO), str(random_recipe), "--json", "--repeats", "2", "--warmup", "0"
    )
    assert code == 0
    dense, rand = (json.loads(line) for line in out.splitlines())
    # On a terminal, progress goes to stderr, counting every timed forward: 2 recipes x 2
    # repeats (the bar redraws at most every 0.1 s, so the count it last showed depends on the
    # machine).
    assert "bench: " in err and "/4 [" in err
    assert (dense["strategy"], rand["strategy"]) == ("dense", "random")
    assert (dense["name"], rand["name"]) == ("micro", "micro-random")
    for row in (dense, rand):
        lat = row["latency_ms"]
        assert set(lat) == {"backbone", "decoder", "total", "strategy"}
        assert 0.0 <= lat["strategy"] < lat["total"]
        assert lat["backbone"] + lat["decoder"] <= lat["total"]
        assert row["repeats"] == 2 and row["device"] == "cpu"
    assert dense["mkr"] == 1.0 and dense["query_keep"] == 1.0
    # One site before the second of two blocks at keep 0.5: half the tokens in one of two.
    assert rand["mkr"] == pytest.approx(0.75, abs=0.02)
    assert rand["gflops"]["backbone"] < dense["gflops"]["backbone"]
    assert dense["buffer_bytes"] == 0 and rand["buffer_bytes"] > 0


def test_a_recipe_of_another_detector_is_warned_about_not_refused(
    cli, random_recipe: Path, tmp_path: Path
) -> None:
    from sparsekit.commands.bench import detector_differences
    from sparsekit.recipe import load_recipe

    other = tmp_path / "wide.toml"
    other.write_text(f'base = "{MICRO.as_posix()}"\n\n[model]\nfpn_dim = 64\n')
    recipes = [load_recipe(p) for p in (MICRO, random_recipe, other)]
    assert detector_differences(recipes) == [
        f"{other}: [model] differs from the first recipe's (model.fpn_dim); its speed-up "
        "compares two detectors, not two strategies on one"
    ]
    code, out, err = cli("bench", str(MICRO), str(other), "--repeats", "1", "--warmup", "0")
    assert code == 0 and "1 interleaved repeat, medians" in out
    assert f"warning: {other}: [model] differs from the first recipe's" in err


class _Nested(Strategy):
    """`enter` calls `finish`: the clock must count the outer call only."""

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        return self.finish(stream, ctx, state)


def test_hook_clock_counts_each_outermost_hook_once(monkeypatch) -> None:
    ticks = iter(range(100))
    monkeypatch.setattr(measure_module.time, "perf_counter", lambda: float(next(ticks)))
    spec = DetectorSpec(1, 4, (0,), 2, (2, 2), 1, 1, 4, 4)
    strategy = _Nested(StrategyConfig(), spec)
    clock = HookClock(strategy)
    stream = Stream.dense(torch.zeros(1, 4, 4))
    ctx = SiteContext("backbone", 0, spec)
    out = strategy.enter(stream, ctx, SparsityState())
    assert out is stream
    assert clock.seconds == 1.0  # one start and one stop tick; the nested finish adds none
    strategy.exit(stream, ctx, SparsityState())
    assert clock.seconds == 2.0


def test_table_reports_speed_ups_flop_ratio_and_hook_share(capsys) -> None:
    def row(name: str, total: float, gflops: float, hooks: float) -> dict:
        return {
            "name": name, "strategy": name, "tkr": 1.0, "mkr": 1.0, "query_keep": 1.0,
            "latency_ms": {"backbone": total / 2, "decoder": total / 4, "total": total,
                           "strategy": hooks},
            "gflops": {"backbone": gflops / 2, "decoder": gflops / 4, "total": gflops},
            "buffer_bytes": 0, "peak_mem_bytes": 10**6, "repeats": 3, "threads": 2,
            "device": "cpu",
        }  # fmt: skip

    print_table([row("dense", 1000.0, 100.0, 1.0), row("fast", 500.0, 40.0, 30.0)])
    lines = capsys.readouterr().out.splitlines()
    fast = lines[2].split()
    # speed-up 2.00x, FLOP speed-up 2.50x, wall/FLOP 0.80, hooks 30 ms of dense's 1000 ms.
    assert fast[8:13] == ["2.00x", "40.0", "2.50x", "0.80", "3.0%"]
    assert "wall/FLOP" in lines[0] and "hooks %" in lines[0]
