"""Grid test builders: grid files over the micro recipe, and run records made by hand."""

from __future__ import annotations

from pathlib import Path
from typing import Any

MICRO = Path(__file__).resolve().parent / "micro.toml"

HEADER = f"""\
name = "t"
recipe = "{MICRO}"
seeds = [0]

[pretrain]
recipe = "{MICRO}"

[bench]
recipe = "{MICRO}"
repeats = 1
warmup = 0
"""

ROWS = """
[[rows]]
name = "dense"
strategy = { name = "dense" }

[[rows]]
name = "random-0.5"
strategy = { name = "random", tkr = 0.5 }
"""


def write_grid(folder: Path, text: str, name: str = "grid.toml") -> Path:
    """A grid file in `folder`."""
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def micro_grid(folder: Path, cache: Path, steps: int = 1) -> Path:
    """The micro grid (dense and random at 0.5, one seed) fine-tuning `steps` steps, its scenes
    cached in `cache`."""
    # A TOML literal string holding a `--set` override whose value is a TOML string.
    override = f"'data.cache_dir=\"{cache}\"'"
    text = HEADER.replace("seeds = [0]", f"seeds = [0]\nset = [{override}]")
    text += f"\n[finetune]\nsteps = {steps}\ncheckpoint_every = 1\n" + ROWS
    return write_grid(folder, text)


def record(
    row: str,
    seed: int,
    *,
    strategy: dict[str, Any] | None = None,
    row_index: int = 0,
    reference: bool = False,
    nds: float = 0.4,
    map_: float = 0.3,
    latency: float = 500.0,
    speedup: float = 1.0,
    token_recall: float | None = 1.0,
    sha: str = "abc",
    finished_at: str = "2026-01-01T00:00:00+00:00",
    note: str = "",
) -> dict[str, Any]:
    """A results.jsonl record as the runner writes it, with chosen numbers."""
    strategy = strategy or {"name": "dense", "tkr": 1.0}
    return {
        "run": f"{row}-s{seed}",
        "row": row,
        "row_index": row_index,
        "seed": seed,
        "grid": "t",
        "reference": reference,
        "note": note,
        "strategy": strategy,
        "overrides": [],
        "metrics": {
            "NDS": nds,
            "mAP": map_,
            "NDS_RA": nds / 2,
            "mAP_RA": map_ / 2,
            "NDS_RM": nds / 4,
            "mAP_RM": map_ / 4,
            "mkr": strategy.get("tkr", 1.0),
            "token_recall": token_recall,
            "query_keep": 1.0,
        },
        "bench": {
            "latency_ms": {"backbone": latency / 2, "decoder": latency / 4, "total": latency},
            "dense_latency_ms": {"backbone": 0.0, "decoder": 0.0, "total": latency * speedup},
            "speedup": speedup,
            "gflops": {"backbone": 1.0, "decoder": 0.5, "total": 1.5},
            "dense_gflops": {"backbone": 2.0, "decoder": 0.5, "total": 2.5},
            "mkr": strategy.get("tkr", 1.0),
            "query_keep": 1.0,
            "buffer_bytes": 0,
            "peak_mem_bytes": 1,
            "repeats": 1,
            "threads": 2,
            "device": "cpu",
        },
        "seconds": {"train": 1.0, "eval": 1.0, "bench": 1.0, "total": 3.0},
        "config_sha": sha,
        "finished_at": finished_at,
    }
