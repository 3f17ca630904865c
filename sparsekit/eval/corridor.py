"""Future interaction corridors (SToRe3D, "Defining Object Relevance"): swept-box convex hulls.

The corridor of an object over a horizon is the convex hull of the union of its oriented BEV
boxes at the future timesteps; since a box is convex, that is the hull of all box corners.
That needs no polygon overlay, which matters: shapely's `unary_union` of near-degenerate boxes
(slivers narrower than the coordinates resolve, at global nuScenes coordinates) can lose parts
of the union or return an empty one, while the hull of the corners stays exact.
Geometry is left to shapely 2's vectorised functions: one geometry holding each agent's
corners, one convex hull each, one distance call for all of them. The corners are held in a
LineString rather than a MultiPoint only because shapely builds those fifty times faster; the
hull of a line's vertices is the hull of the points.
"""

from __future__ import annotations

import numpy as np
import shapely

from sparsekit.errors import UserError

# Signs of the half-length and half-width axes at the four corners, in order around the box.
_ALONG = np.array([1.0, 1.0, -1.0, -1.0])
_ACROSS = np.array([1.0, -1.0, -1.0, 1.0])


def box_corners(poses: np.ndarray) -> np.ndarray:
    """BEV corners `(..., 4, 2)` of boxes `(..., 5)` given as `[x, y, length, width, yaw]`.

    The length lies along the heading `yaw` (counter-clockwise from +x, as nuScenes' yaw);
    the corners run front-left, front-right, rear-right, rear-left.
    """
    x, y, length, width, yaw = np.moveaxis(poses, -1, 0)
    cos, sin = np.cos(yaw), np.sin(yaw)
    # Half-length axis (hl_x, hl_y) along the heading, half-width axis (-hw_y, hw_x) across.
    hl_x, hl_y = (0.5 * length * cos)[..., None], (0.5 * length * sin)[..., None]
    hw_x, hw_y = (0.5 * width * cos)[..., None], (0.5 * width * sin)[..., None]
    corner_x = x[..., None] + _ALONG * hl_x - _ACROSS * hw_y
    corner_y = y[..., None] + _ALONG * hl_y + _ACROSS * hw_x
    return np.stack([corner_x, corner_y], axis=-1)


def swept_hulls(poses: np.ndarray) -> np.ndarray:
    """Convex hulls `(N,)` of each object's boxes over time, from `poses` `(N, T, 5)`.

    Timesteps with any NaN are absent and ignored; an object with none gets `None`.
    """
    poses = np.asarray(poses, dtype=float)
    valid = np.isfinite(poses).all(axis=-1)  # (N, T)
    owner = np.repeat(np.nonzero(valid)[0], 4)  # the object of each corner, non-decreasing
    corners = box_corners(poses[valid]).reshape(-1, 2)
    out = np.full(len(poses), None, dtype=object)
    if len(corners):
        shapely.linestrings(corners, indices=owner, out=out)
    return shapely.convex_hull(out)


def corridor_distance(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """Closest BEV distance between each agent's corridor and the ego's; 0 where they intersect.

    Args:
        ego: `(T, 5)` ego boxes `[x, y, length, width, yaw]` (metres, radians) over time, the
            length along the heading `yaw` (counter-clockwise from +x).
        agents: `(N, T, 5)` agent boxes at the same timesteps, in the same BEV frame.
    Returns:
        `(N,)` distances in metres (0 also where one corridor lies inside the other); NaN for
        an agent with no valid timestep (and for all of them if the ego has none). Rows with
        NaN are absent timesteps.
    """
    ego = np.asarray(ego, dtype=float)
    agents = np.asarray(agents, dtype=float)
    if ego.ndim != 2 or ego.shape[1] != 5:
        raise UserError(
            f"ego has shape {ego.shape}; give (T, 5) rows [x, y, length, width, yaw]", key="ego"
        )
    if agents.ndim != 3 or agents.shape[1:] != ego.shape:
        raise UserError(
            f"agents have shape {agents.shape}; give (N, {ego.shape[0]}, 5), the ego's "
            f"{ego.shape[0]} timesteps",
            key="agents",
        )
    _check_boxes("ego", ego)
    _check_boxes("agents", agents)
    ego_hull = swept_hulls(ego[None])[0]
    hulls = swept_hulls(agents)
    if ego_hull is None:
        return np.full(len(agents), np.nan)
    return shapely.distance(hulls, ego_hull)


def _check_boxes(name: str, boxes: np.ndarray) -> None:
    """Reject what NaN (an absent timestep) does not cover: infinities and negative sizes."""
    bad = np.isinf(boxes).any(axis=-1) | (boxes[..., 2:4] < 0).any(axis=-1)
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        raise UserError(
            f"box {boxes[at].tolist()} is infinite or has a negative length or width; give "
            "finite [x, y, length, width, yaw] with sizes >= 0, or NaN for an absent timestep",
            key=f"{name}{list(at)}",
        )
