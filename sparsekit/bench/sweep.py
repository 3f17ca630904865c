"""The supplement's profiling analysis: thin one axis (tokens or queries) and watch latency."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, cast

from sparsekit import registry
from sparsekit.atomic import atomic_save_figure
from sparsekit.recipe import Recipe
from sparsekit.sparsity.plan import SparseConfig

LEVELS = (1.0, 0.5, 0.1)


def sweep_recipes(recipe: Recipe, axis: str) -> list[Recipe]:
    """The recipe at 100%, 50% and 10% of one axis: random items dropped before the first
    block (tokens) or the first decoder layer (queries); the other axis stays dense."""
    cls = registry.get("random")
    out = []
    for level in LEVELS:
        # random's config: the shared SparseConfig keys and its own `buffer`.
        settings: dict[str, Any] = {"name": "random", "tkr": level, "buffer": "drop"}
        config = cast(SparseConfig, cls.config_class(**settings))
        thin, dense = (
            (config.tokens, config.queries) if axis == "tokens" else (config.queries, config.tokens)
        )
        thin.layers, thin.ratios = [0], [level]
        dense.enabled = False
        out.append(
            dataclasses.replace(
                recipe, strategy=config, name=f"{recipe.name}-{axis}-{int(level * 100)}%"
            )
        )
    return out


def sensitivity_rows(rows: list[dict], axis: str) -> list[str]:
    """Delta t / delta items for backbone and decoder: the relative latency saved per relative
    item removed, from 100% to 10%. The items removed are those the rows' layers processed
    (`mkr` or `query_keep`; the level where a row has no such figure), not the levels: a level
    keeps `floor(level * items)`, at least one (10% of 48 tokens keeps 4, 8.3%)."""
    lines = []
    full, low = rows[0]["latency_ms"], rows[-1]["latency_ms"]
    key = "mkr" if axis == "tokens" else "query_keep"
    removed = rows[0].get(key, LEVELS[0]) - rows[-1].get(key, LEVELS[-1])
    for part in ("backbone", "decoder", "total"):
        if removed <= 0:
            lines.append(
                f"sensitivity of {part} latency to {axis}: undefined (the "
                f"{int(100 * LEVELS[-1])}% level keeps every item of this detector)"
            )
            continue
        sens = (full[part] - low[part]) / full[part] / removed if full[part] else 0.0
        lines.append(f"sensitivity of {part} latency to {axis}: {100 * sens:.0f}%")
    return lines


def write_sweep_plot(rows: list[dict], axis: str, path: Path) -> None:
    """Backbone and decoder latency against the kept fraction of one axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kept = [100 * level for level in LEVELS]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for part in ("backbone", "decoder", "total"):
        ax.plot(kept, [r["latency_ms"][part] for r in rows], marker="o", label=part)
    ax.set_xlabel(f"{axis} kept (%)")
    ax.set_ylabel("latency (ms, median)")
    ax.set_title(f"latency sensitivity to {axis}")
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    try:
        atomic_save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)
