"""Ego-frame boxes into camera images: corners, pinhole projection, near-plane clipping.

Plain matrix projection in numpy, with THE batch format's conventions: boxes
`[x, y, z, l, w, h, yaw, ...]` in the ego frame (z at the centre, l along the heading),
extrinsics camera-from-ego, intrinsics with pixel centres at integer coordinates.
"""

from __future__ import annotations

import numpy as np

# Corners of a unit box in its own frame: front face (x = +1/2) first, then the back face,
# each counter-clockwise seen from outside, bottom then top.
_UNIT_CORNERS = 0.5 * np.array(
    [
        [1, 1, -1], [1, -1, -1], [1, -1, 1], [1, 1, 1],
        [-1, 1, -1], [-1, -1, -1], [-1, -1, 1], [-1, 1, 1],
    ],
    dtype=np.float64,
)  # fmt: skip

# The twelve edges as corner pairs: the front face, the back face, the four sides.
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)  # fmt: skip

# The front face's diagonals: drawn as a cross, they show which way a box heads.
FRONT_CROSS: tuple[tuple[int, int], ...] = ((0, 2), (1, 3))

# Points closer to the camera than this (metres) are clipped: behind it nothing projects.
NEAR = 0.1


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """The eight corners `[M, 8, 3]` (ego frame) of boxes `[M, >=7]`; order as `BOX_EDGES`."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, boxes.shape[-1])
    size = boxes[:, None, 3:6]
    yaw = boxes[:, 6]
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((len(boxes), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1] = c, -s
    rot[:, 1, 0], rot[:, 1, 1] = s, c
    rot[:, 2, 2] = 1.0
    local = _UNIT_CORNERS[None] * size  # [M, 8, 3]
    return np.einsum("mij,mkj->mki", rot, local) + boxes[:, None, :3]


def box_footprints(boxes: np.ndarray) -> np.ndarray:
    """The bottom face `[M, 4, 2]` (x, y in the ego frame) of boxes `[M, >=7]`, front first."""
    return box_corners(boxes)[:, [0, 1, 5, 4], :2]


def to_camera(points: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Ego-frame points `[..., 3]` in camera coordinates (camera-from-ego `[4, 4]`)."""
    e = np.asarray(extrinsics, dtype=np.float64)
    return points @ e[:3, :3].T + e[:3, 3]


def project_camera(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pixel coordinates `[..., 2]` (u, v) of camera-frame points `[..., 3]` with z > 0."""
    k = np.asarray(intrinsics, dtype=np.float64)
    uvw = points @ k.T
    return uvw[..., :2] / uvw[..., 2:3]


def project_points(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points `[..., 3]` to pixels `[..., 2]` and their depth `[...]` (<= 0: behind)."""
    cam = to_camera(np.asarray(points, dtype=np.float64), extrinsics)
    depth = cam[..., 2]
    safe = cam.copy()
    safe[..., 2] = np.where(depth > NEAR, depth, np.nan)
    return project_camera(safe, intrinsics), depth


def box_segments(
    box: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    edges: tuple[tuple[int, int], ...] = BOX_EDGES,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The visible parts of one box's edges (corner pairs, `BOX_EDGES` by default) as pixel
    segments `(p, q)`, each `[2]` (u, v).

    Edges crossing the near plane are cut there, so that a box beside the camera still
    draws its front part; edges wholly behind the camera are left out.
    """
    cam = to_camera(box_corners(np.asarray(box)[None])[0], extrinsics)  # [8, 3]
    segments = []
    for i, j in edges:
        a, b = cam[i], cam[j]
        if a[2] < NEAR and b[2] < NEAR:
            continue
        if a[2] < NEAR or b[2] < NEAR:
            t = (NEAR - a[2]) / (b[2] - a[2])
            cut = a + t * (b - a)
            a, b = (cut, b) if a[2] < NEAR else (a, cut)
        segments.append((project_camera(a, intrinsics), project_camera(b, intrinsics)))
    return segments


__all__ = [
    "BOX_EDGES",
    "FRONT_CROSS",
    "NEAR",
    "box_corners",
    "box_footprints",
    "box_segments",
    "project_points",
    "to_camera",
]
