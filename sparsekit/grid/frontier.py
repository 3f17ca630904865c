"""frontier.png: latency-accuracy curves, one line per strategy across its keep ratios.

Every run is timed in a bench call of its own, beside dense in the same process: its
speed-up against that dense cancels what the machine's load did to the call, its raw latency
does not. The latency axis is therefore dense's latency averaged over all the calls, divided by
each run's speed-up (the figure the tables give); dense sits at that average.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from sparsekit.atomic import atomic_save_figure
from sparsekit.grid.report import RowSummary, ablation_switches, summarize


def curves(rows: list[RowSummary]) -> dict[str, list[RowSummary]]:
    """Rows grouped into lines: by strategy and its switches (so the variants of an ablation
    are separate points, not one line), each line ordered by speed-up; dense rows apart."""
    switches = ablation_switches(rows)
    out: dict[str, list[RowSummary]] = {}
    for r in rows:
        if r.strategy == "dense" or r.mean("speedup") is None:
            continue
        keys = switches.get(r.strategy, [])
        label = r.strategy + "".join(f" {k}={r.switches.get(k)}" for k in keys)
        out.setdefault(label, []).append(r)
    for line in out.values():
        line.sort(key=lambda r: -(r.mean("speedup") or 0.0))
    return out


def dense_latency(rows: list[RowSummary]) -> float | None:
    """Dense's latency (ms) averaged over every bench call of the grid (each times dense)."""
    values = [v for r in rows for v in r.values.get("dense_latency_ms", [])]
    return statistics.fmean(values) if values else None


def latencies(row: RowSummary, reference: float) -> list[float]:
    """A row's latency per seed on the common axis: `reference` over its speed-up."""
    return [reference / s for s in row.values.get("speedup", []) if s > 0]


def write_frontier(records: list[dict[str, Any]], path: Path) -> Path | None:
    """Plot NDS and mAP against batch-1 latency (error bars: std over seeds); dense is a star.
    Returns the path, or None when no run has speed figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summarize(records)
    reference = dense_latency(rows)
    if reference is None:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric in zip(axes, ("NDS", "mAP"), strict=True):
        for label, whole in curves(rows).items():
            line = [r for r in whole if r.mean(metric) is not None]  # hand-edited records
            if not line:
                continue
            xs = [latencies(r, reference) for r in line]
            ax.errorbar(
                [statistics.fmean(x) for x in xs],
                [r.mean(metric) for r in line],
                xerr=[_std(x) for x in xs],
                yerr=[_std(r.values.get(metric, [])) for r in line],
                marker="o",
                capsize=3,
                label=label,
            )
            for r, x in zip(line, xs, strict=True):
                ax.annotate(
                    f"{r.tkr:g}",
                    (statistics.fmean(x), r.mean(metric)),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=7,
                )
        for r in rows:
            if r.strategy == "dense" and r.mean(metric) is not None:
                ax.errorbar(
                    [reference],
                    [r.mean(metric)],
                    yerr=[_std(r.values.get(metric, []))],
                    marker="*",
                    markersize=12,
                    color="black",
                    linestyle="none",
                    label=f"{r.row} (dense)",
                )
        ax.set_xlabel(f"batch-1 latency (ms): dense's {reference:.0f} / speed-up")
        ax.set_ylabel(metric)
        ax.grid(True, alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=8)
    fig.suptitle("Latency-accuracy frontier on the benchmark preset (labels: TKR)")
    fig.tight_layout()
    try:
        atomic_save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)
    return path


def _std(values: list[float]) -> float:
    return statistics.stdev(values) if len(values) > 1 else 0.0
