"""The bird's-eye view: query reference points per stage, boxes, the ego, relevant agents.

matplotlib's Agg canvas, no pyplot (no global figure state). The ego frame is drawn with its
+x (forward) pointing up and +y (left) to the left, as a driver sees the road ahead: the plot's
coordinates are the ego's (y, x), with the horizontal axis reversed, so that every tick reads
the ego-frame coordinate in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from sparsekit.atomic import atomic_save_figure
from sparsekit.viz.draw import CATEGORY_COLORS, PRED_COLOR, RELEVANT_COLOR
from sparsekit.viz.project import box_footprints
from sparsekit.viz.stages import CATEGORY_NAMES, DROPPED, KEPT, MERGED, REACTIVATED, STORED

# Marker per query category: filled for the queries a layer processes, hollow for the rest.
_MARKERS = {KEPT: "o", REACTIVATED: "o", STORED: "o", DROPPED: "x", MERGED: "o"}
_FILLED = {KEPT: True, REACTIVATED: True, STORED: False, DROPPED: True, MERGED: False}


@dataclass
class BevPanel:
    """One stage of the decoder as a BEV panel.

    Attributes:
        title: e.g. "decoder.1 (stage 2/3): 166 of 300 queries".
        ref: every query's reference point `[Q, 3]` (ego frame; NaN where unknown).
        cats: every query's category `[Q]` at this stage.
    """

    title: str
    ref: np.ndarray
    cats: np.ndarray


@dataclass
class BevScene:
    """What every panel shows besides the queries (ego frame).

    Attributes:
        gt: ground-truth boxes `[M, 9]`.
        relevant: planning relevance of each ground-truth box `[M]`.
        pred: predicted boxes above the score threshold `[P, 9]`.
        extent: half-width of the view in metres (the detection range).
        ego_size: (length, width) of the ego car.
    """

    gt: np.ndarray
    relevant: np.ndarray
    pred: np.ndarray
    extent: float
    ego_size: tuple[float, float]


def _rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    return (color[0] / 255, color[1] / 255, color[2] / 255)


def _plot(xy: np.ndarray) -> np.ndarray:
    """Ego (x, y) `[..., 2]` to plot coordinates (y, x); the y axis runs right to left."""
    return np.stack([xy[..., 1], xy[..., 0]], -1)


def _draw_boxes(
    ax, boxes: np.ndarray, edge, face, width: float, style: str = "-", zorder: float = 2
) -> None:
    for corners in box_footprints(boxes) if len(boxes) else []:
        pts = _plot(corners)
        ax.add_patch(
            Polygon(pts, closed=True, facecolor=face, edgecolor=edge, lw=width, ls=style,
                    zorder=zorder)
        )  # fmt: skip
        # The front edge, heavier: the heading.
        ax.plot(pts[:2, 0], pts[:2, 1], color=edge, lw=2 * width, ls=style, zorder=zorder)


def _draw_panel(ax, panel: BevPanel, scene: BevScene) -> None:
    e = scene.extent
    ax.set_xlim(e, -e)  # +y (left) on the left
    ax.set_ylim(-e, e)
    ax.set_aspect("equal")
    ax.set_facecolor("#f4f4f4")
    ax.set_title(panel.title, fontsize=9)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("y (m), positive to the left", fontsize=7)
    ax.set_ylabel("x (m), positive forward", fontsize=7)
    relevant = np.asarray(scene.relevant, dtype=bool)
    gt = np.asarray(scene.gt).reshape(-1, 9)
    _draw_boxes(ax, gt[~relevant], "black", "none", 0.8)
    _draw_boxes(ax, gt[relevant], _rgb(RELEVANT_COLOR), (*_rgb(RELEVANT_COLOR), 0.35), 1.2)
    # Predictions above the query points: they are what the queries became.
    pred = np.asarray(scene.pred).reshape(-1, 9)
    _draw_boxes(ax, pred, _rgb(PRED_COLOR), "none", 1.3, "--", zorder=4)
    length, width = scene.ego_size
    ego = np.array([[0.0, 0.0, 0.0, length, width, 1.5, 0.0, 0.0, 0.0]])
    _draw_boxes(ax, ego, "black", (0.2, 0.2, 0.2, 0.9), 1.0)
    xy = _plot(panel.ref[:, :2])
    for cat in (DROPPED, MERGED, STORED, KEPT, REACTIVATED):
        pts = xy[(panel.cats == cat) & np.isfinite(xy).all(-1)]
        if not len(pts):
            continue
        color = _rgb(CATEGORY_COLORS[cat])
        # Filled markers take one colour; hollow ones an edge colour and no face.
        hollow = {"facecolors": "none", "edgecolors": [color]}
        style = {"c": [color]} if _FILLED[cat] else hollow
        ax.scatter(pts[:, 0], pts[:, 1], s=9, marker=_MARKERS[cat], linewidths=0.8, zorder=3,
                   **style)  # fmt: skip


def legend_handles(cats: list[int]) -> list:
    """Legend entries for the query categories `cats` and every other mark the BEV uses."""
    handles: list = []
    for cat in cats:
        name = CATEGORY_NAMES[cat]
        color = _rgb(CATEGORY_COLORS[cat])
        handles.append(
            Line2D([], [], ls="none", marker=_MARKERS[cat], color=color, markersize=5,
                   markerfacecolor=color if _FILLED[cat] else "none",
                   label=f"query {name}")
        )  # fmt: skip
    handles += [
        Patch(facecolor="none", edgecolor="black", label="ground truth"),
        Patch(
            facecolor=(*_rgb(RELEVANT_COLOR), 0.35),
            edgecolor=_rgb(RELEVANT_COLOR),
            label="relevant agent (GT)",
        ),
        Patch(facecolor="none", edgecolor=_rgb(PRED_COLOR), ls="--", label="prediction"),
        Patch(facecolor=(0.2, 0.2, 0.2, 0.9), edgecolor="black", label="ego"),
    ]
    return handles


def bev_figure(
    panels: list[BevPanel], scene: BevScene, title: str, panel_inches: float = 4.5, dpi: int = 100
) -> Figure:
    """The BEV figure, one panel per stage side by side, `1.25 * panel_inches` tall."""
    n = max(1, len(panels))
    fig = Figure(figsize=(n * panel_inches, 1.25 * panel_inches), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, panel in zip(axes, panels, strict=False):
        _draw_panel(ax, panel, scene)
    # Wrapped at the figure's edges: one panel is narrower than a run's name and sample.
    fig.suptitle(title, fontsize=10, wrap=True)
    present = sorted({int(c) for p in panels for c in np.unique(p.cats)})
    fig.legend(handles=legend_handles(present), loc="lower center", ncol=min(8, 4 * n), fontsize=7,
               frameon=False)  # fmt: skip
    fig.subplots_adjust(left=0.12 / n, right=1 - 0.02 / n, top=0.78, bottom=0.14, wspace=0.25)
    return fig


def write_bev(
    path: Path,
    panels: list[BevPanel],
    scene: BevScene,
    title: str,
    panel_inches: float = 4.5,
    dpi: int = 100,
) -> tuple[int, int]:
    """Write `bev_figure` to `path`; returns its (height, width) px.

    The size is fixed by `panel_inches` and `dpi` (no tight bounding box), so it is known
    before drawing: `(round(1.25 * panel_inches * dpi), round(len(panels) * panel_inches * dpi))`.
    """
    n = max(1, len(panels))
    atomic_save_figure(bev_figure(panels, scene, title, panel_inches, dpi), path, dpi=dpi)
    return round(1.25 * panel_inches * dpi), round(n * panel_inches * dpi)


__all__ = ["BevPanel", "BevScene", "bev_figure", "legend_handles", "write_bev"]
