"""Planning-relevance labels of nuScenes-R (SToRe3D, "Defining Object Relevance").

An agent is relevant when the closest distance between its future corridor and the ego's is
at most `d_min` (eq. 2's `<=`; the prose's "below" differs only at equality), with corridors
swept over `H = 5 s`: the keyframes at tau = 0, 0.5, ..., 5 s (11 poses at 2 Hz, both ends
included). `d_min` is chosen as the paper does: the 10th percentile of the corridor distances
over a dataset (1.2 m on nuScenes), read off their CDF.

The paper also calls this a "buffered-intersection test": with an exact round buffer, a corridor
grown by `d_min` meets another exactly when their distance is at most `d_min`. We test the
distance itself, as eq. 2 writes it: shapely's `buffer` is a polygon inscribed in the rounded
corners, so a test against it would drop agents just inside the margin (by up to a few mm at
1.2 m, depending on the segments per quarter circle) off a corridor's corner.

The boxes are footprints, not centres: each agent's box is its annotated one, and the ego's
is `EGO_SIZE` centred at its pose (as planning metrics place the ego's box on its pose; on
nuScenes the pose is the middle of the rear axle, so the body reaches about 1.4 m further
forward than this box). Near the end of a scene the futures run out; the corridors are then
swept over the keyframes that remain, for the ego and the agents alike. Each corridor is swept
over the steps its own future gives (the paper is silent on missing steps): an agent's step is
not dropped because the ego's is absent there, nor the other way round, since the corridors
are compared as regions, not time step by time step.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sparsekit.atomic import atomic_save_figure
from sparsekit.errors import UserError
from sparsekit.eval.corridor import corridor_distance

HORIZON_S = 5.0
KEYFRAME_HZ = 2.0
HORIZON_STEPS = int(round(HORIZON_S * KEYFRAME_HZ)) + 1  # tau in [0, H], both ends: 11 poses
D_MIN = 1.2
MARGIN_PERCENTILE = 10.0


def corridor_poses(boxes: np.ndarray) -> np.ndarray:
    """`[x, y, length, width, yaw]` `(..., 5)` from sparsekit box rows `(..., 9)`
    `[x, y, z, l, w, h, yaw, vx, vy]`."""
    boxes = np.asarray(boxes, dtype=float)
    return boxes[..., [0, 1, 3, 4, 6]]


def relevance_labels(
    ego_future: np.ndarray, agents_future: np.ndarray, margin: float = D_MIN
) -> np.ndarray:
    """Whether each agent is planning-relevant: corridor distance <= `margin`.

    Args:
        ego_future: `(T, 5)` ego `[x, y, length, width, yaw]` at tau = 0, 0.5, ..., H
            (`HORIZON_STEPS` rows for the paper's H = 5 s), in one BEV frame.
        agents_future: `(N, T, 5)` agents at the same times; NaN rows where an agent is not
            observed (it left the scene); an agent never observed is not relevant.
        margin: `d_min` in metres, finite and >= 0.
    Returns:
        `(N,)` bool.
    """
    return relevant_within(corridor_distance(ego_future, agents_future), margin)


def relevant_within(distance: np.ndarray, margin: float = D_MIN) -> np.ndarray:
    """Corridor distances `(N,)` (NaN: never observed) to relevance: `distance <= margin`."""
    if not 0 <= margin < np.inf:
        raise UserError(f"margin {margin}; give a finite d_min >= 0 in metres", key="margin")
    return np.nan_to_num(distance, nan=np.inf) <= margin


def check_percentile(percentile: float, key: str = "percentile") -> None:
    """`percentile` is one numpy takes, in [0, 100] (NaN is not); else a `UserError` at `key`."""
    if not 0 <= percentile <= 100:
        raise UserError(
            f"{percentile} is not a percentile; use one in [0, 100], e.g. {MARGIN_PERCENTILE:g}",
            key=key,
        )


def choose_margin(distances: np.ndarray, percentile: float = MARGIN_PERCENTILE) -> float:
    """The margin `d_min`: the given percentile of corridor distances over a dataset (NaN
    ignored), so that about that share of agents is labelled relevant."""
    check_percentile(percentile)
    distances = np.asarray(distances, dtype=float)
    finite = distances[np.isfinite(distances)]
    if finite.size == 0:
        raise UserError("no finite corridor distance to choose a margin from", key="distances")
    return float(np.percentile(finite, percentile))


def plot_distance_cdf(
    distances: np.ndarray,
    path: str | Path,
    margin: float | None = None,
    percentile: float = MARGIN_PERCENTILE,
    title: str | None = None,
) -> Path:
    """Write the empirical CDF of corridor distances with the margin in use and the data's
    `percentile`-th percentile (the paper's way of choosing it) marked; returns the path.

    The CDF is a step function over the agents with a distance (NaN ones, which have no
    corridor, are left out, as `choose_margin` leaves them out); the legend gives the share
    of those agents within each line. `margin` defaults to `choose_margin(distances,
    percentile)`; `title` is drawn above the axes.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    distances = np.asarray(distances, dtype=float)
    finite = np.sort(distances[np.isfinite(distances)])
    proposed = choose_margin(finite, percentile) if finite.size else None
    margin = proposed if margin is None else margin
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    # F(d) = share of agents with distance <= d: a step up at each distance, held after it.
    xs = np.concatenate([[0.0], finite]) if finite.size else np.zeros(1)
    ys = np.arange(xs.size) / max(finite.size, 1)
    ax.step(xs, ys, where="post", lw=1.5, label=f"empirical CDF ({finite.size} agents)")

    def share(d: float) -> str:
        return f"{100 * float(np.mean(finite <= d)):.1f}%" if finite.size else "no agents"

    if margin is not None:
        ax.axvline(margin, color="C3", ls="--", label=f"d_min = {margin:.2f} m ({share(margin)})")
    if proposed is not None:
        ax.axvline(
            proposed,
            color="C2",
            ls=":",
            label=f"{percentile:g}th percentile = {proposed:.2f} m ({share(proposed)})",
        )
    ax.set_xlabel("closest corridor distance d_C (m)")
    ax.set_ylabel("fraction of agents with d_C <= d")
    ax.set_xlim(left=0)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    if title:
        ax.set_title(title, fontsize="medium")
    fig.tight_layout()
    path = Path(path)
    atomic_save_figure(fig, path, dpi=120)
    plt.close(fig)
    return path


def relevant_per_frame(labels: Sequence[np.ndarray]) -> dict[str, float]:
    """Mean and max number of relevant agents per frame, and the relevant share of agents."""
    counts = np.array([int(np.sum(x)) for x in labels])
    total = sum(len(x) for x in labels)
    return {
        "frames": len(counts),
        "mean": float(counts.mean()) if counts.size else 0.0,
        "max": int(counts.max()) if counts.size else 0,
        "share": float(counts.sum() / total) if total else 0.0,
    }


def sample_corridors(
    boxes: np.ndarray, future: np.ndarray, ego_future: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Corridor inputs of one sample from the batch format.

    Args:
        boxes: `[M, 9]` ego-frame boxes (their l and w size the agents' footprints).
        future: `[M, T, 3]` agents' `[x, y, yaw]` now and at the next keyframes; NaN if absent.
        ego_future: `[T, 3]` the ego's poses likewise, in the frame of row 0.
    Returns:
        ego `(T, 5)` and agents `(M, T, 5)` rows `[x, y, length, width, yaw]`, footprints:
        the ego's is `EGO_SIZE` centred at its pose. A row is all NaN wherever its pose has a
        NaN.
    """
    from sparsekit.data.agents import EGO_SIZE

    boxes = np.asarray(boxes, dtype=np.float64)
    future = np.asarray(future, dtype=np.float64)
    ego_future = np.asarray(ego_future, dtype=np.float64)
    m, t = future.shape[:2]
    size = np.broadcast_to(boxes[:, None, 3:5], (m, t, 2))
    agents = np.concatenate([future[..., :2], size, future[..., 2:3]], axis=-1)
    agents[np.isnan(future).any(axis=-1)] = np.nan
    ego_size = np.broadcast_to(np.asarray(EGO_SIZE, dtype=np.float64), (len(ego_future), 2))
    ego = np.concatenate([ego_future[:, :2], ego_size, ego_future[:, 2:3]], axis=-1)
    ego[np.isnan(ego_future).any(axis=-1)] = np.nan
    return ego, agents


def sample_corridor_distance(
    boxes: np.ndarray, future: np.ndarray, ego_future: np.ndarray
) -> np.ndarray:
    """`(M,)` corridor distance of each agent of one sample to the ego (NaN: never seen)."""
    if len(boxes) == 0:
        return np.zeros(0)
    return corridor_distance(*sample_corridors(boxes, future, ego_future))


def sample_relevance(
    boxes: np.ndarray, future: np.ndarray, ego_future: np.ndarray, margin: float = D_MIN
) -> np.ndarray:
    """`(M,)` planning relevance of each agent of one sample (nuScenes-R labels)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    return relevance_labels(*sample_corridors(boxes, future, ego_future), margin)
