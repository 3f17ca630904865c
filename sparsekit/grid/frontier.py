"""frontier.png: latency-accuracy curves, one line per strategy across its keep ratios."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sparsekit.grid.report import RowSummary, ablation_switches, summarize
from sparsekit.recipe.schema import atomic_save_figure


def curves(rows: list[RowSummary]) -> dict[str, list[RowSummary]]:
    """Rows grouped into lines: by strategy and its switches (so the variants of an ablation
    are separate points, not one line), each line ordered by latency; dense rows apart."""
    switches = ablation_switches(rows)
    out: dict[str, list[RowSummary]] = {}
    for r in rows:
        if r.strategy == "dense" or r.mean("latency_ms") is None:
            continue
        keys = switches.get(r.strategy, [])
        label = r.strategy + "".join(f" {k}={r.switches.get(k)}" for k in keys)
        out.setdefault(label, []).append(r)
    for line in out.values():
        line.sort(key=lambda r: r.mean("latency_ms") or 0.0)
    return out


def write_frontier(records: list[dict[str, Any]], path: Path) -> Path | None:
    """Plot NDS and mAP against batch-1 latency (error bars: std over seeds); dense is a star.
    Returns the path, or None when no run has speed figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summarize(records)
    if not any(r.mean("latency_ms") is not None for r in rows):
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric in zip(axes, ("NDS", "mAP"), strict=True):
        for label, whole in curves(rows).items():
            line = [r for r in whole if r.mean(metric) is not None]  # hand-edited records
            if not line:
                continue
            ax.errorbar(
                [r.mean("latency_ms") for r in line],
                [r.mean(metric) for r in line],
                xerr=[_std(r.values["latency_ms"]) for r in line],
                yerr=[_std(r.values.get(metric, [])) for r in line],
                marker="o",
                capsize=3,
                label=label,
            )
            for r in line:
                ax.annotate(
                    f"{r.tkr:g}",
                    (r.mean("latency_ms"), r.mean(metric)),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=7,
                )
        for r in rows:
            if r.strategy == "dense" and None not in (r.mean("latency_ms"), r.mean(metric)):
                ax.errorbar(
                    [r.mean("latency_ms")],
                    [r.mean(metric)],
                    yerr=[_std(r.values.get(metric, []))],
                    marker="*",
                    markersize=12,
                    color="black",
                    linestyle="none",
                    label=f"{r.row} (dense)",
                )
        ax.set_xlabel("batch-1 latency on the benchmark preset (ms)")
        ax.set_ylabel(metric)
        ax.grid(True, alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=8)
    fig.suptitle("Latency-accuracy frontier (labels: TKR)")
    fig.tight_layout()
    try:
        atomic_save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)
    return path


def _std(values: list[float]) -> float:
    import statistics

    return statistics.stdev(values) if len(values) > 1 else 0.0
