"""One stage of the backbone as a page of camera images: tinted tokens, projected boxes, legend.

Views are arranged as nuScenes shows them: the cameras facing forward in the top row, left to
right, those facing backward below, as if turning round (back-left, back, back-right).
"""

from __future__ import annotations

import cv2
import numpy as np

from sparsekit.data.cameras import CAMERA_NAMES
from sparsekit.viz.draw import (
    CATEGORY_COLORS,
    GT_COLOR,
    RELEVANT_COLOR,
    draw_box,
    draw_patch_borders,
    tint_tokens,
)
from sparsekit.viz.stages import CATEGORY_NAMES

HEADER = 52  # pixels of title and legend above the views
GAP = 4  # pixels between views
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def camera_yaw(extrinsics: np.ndarray) -> float:
    """Heading (radians, ego frame, 0 = forward, + = left) of a camera's optical axis."""
    axis = np.asarray(extrinsics, dtype=np.float64)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return float(np.arctan2(axis[1], axis[0]))


def view_layout(extrinsics: np.ndarray) -> list[list[int]]:
    """Rows of view indices: forward-facing cameras left to right, then backward-facing ones
    from back-left round to back-right."""
    yaws = [camera_yaw(e) for e in extrinsics]
    front = [v for v, y in enumerate(yaws) if np.cos(y) >= 0]
    back = [v for v, y in enumerate(yaws) if np.cos(y) < 0]
    rows = [
        sorted(front, key=lambda v: -yaws[v]),
        sorted(back, key=lambda v: yaws[v] % (2 * np.pi)),
    ]
    return [r for r in rows if r]


def view_name(view: int, views: int) -> str:
    """The camera's channel name where the rig is the standard one, else `view <i>`."""
    return CAMERA_NAMES[view] if views == len(CAMERA_NAMES) else f"view {view}"


def camera_view(
    image: np.ndarray,
    cats: np.ndarray,
    grid: tuple[int, int],
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    gt: np.ndarray,
    relevant: np.ndarray,
    scale: int = 1,
    label: str = "",
) -> np.ndarray:
    """One camera image, upscaled by `scale`, with its tokens tinted and the GT boxes drawn.

    Args:
        image: RGB uint8 `[H, W, 3]` as the detector saw it.
        cats: category of each of its tokens `[rows * cols]`.
        grid: token grid (rows, cols).
        intrinsics: `[3, 3]` for `image`; extrinsics: camera-from-ego `[4, 4]`.
        gt: ground-truth boxes `[M, 9]`, ego frame; relevant: `[M]` planning relevance.
        scale: integer upscaling, so that lines and text are legible on small images.
        label: written in the top-left corner.
    """
    h, w = image.shape[:2]
    big = cv2.resize(image, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)
    out = draw_patch_borders(tint_tokens(big, cats, grid), cats, grid)
    # A pixel at u before upscaling is at scale * (u + 1/2) - 1/2 after.
    k = np.asarray(intrinsics, dtype=np.float64).copy()
    k[:2] *= scale
    k[:2, 2] += 0.5 * (scale - 1)
    relevant = np.asarray(relevant, dtype=bool)
    thickness = max(1, scale // 3)
    for box, rel in sorted(zip(np.asarray(gt).reshape(-1, 9), relevant, strict=True),
                           key=lambda br: bool(br[1])):  # fmt: skip
        color = RELEVANT_COLOR if rel else GT_COLOR
        out = draw_box(out, box, k, extrinsics, color, thickness + int(rel))
    if label:
        cv2.putText(out, label, (4, 14), _FONT, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, label, (4, 14), _FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def page_size(layout: list[list[int]], view_hw: tuple[int, int]) -> tuple[int, int]:
    """(height, width) in pixels of a page of views of `view_hw` in `layout`."""
    h, w = view_hw
    cols = max(len(r) for r in layout)
    return HEADER + len(layout) * h + (len(layout) - 1) * GAP, cols * w + (cols - 1) * GAP


def camera_page(
    views: list[np.ndarray], layout: list[list[int]], title: str, cats: list[int]
) -> np.ndarray:
    """Views (all one size) arranged in `layout` under a title line and the legend of the
    token categories `cats`."""
    h, w = views[0].shape[:2]
    height, width = page_size(layout, (h, w))
    page = np.full((height, width, 3), 255, dtype=np.uint8)
    for r, row in enumerate(layout):
        for c, v in enumerate(row):
            y, x = HEADER + r * (h + GAP), c * (w + GAP)
            page[y : y + h, x : x + w] = views[v]
    # Narrowed to the page where it is wider (small views, --scale 1): cut, it would lose the
    # stage and its shares, which come last.
    size = min(0.5, 0.5 * (width - 12) / max(1, cv2.getTextSize(title, _FONT, 0.5, 1)[0][0]))
    cv2.putText(page, title, (6, 18), _FONT, size, (0, 0, 0), 1, cv2.LINE_AA)
    _legend(page, 6, 40, cats)
    return page


def _legend(page: np.ndarray, x: int, y: int, cats: list[int]) -> None:
    """Swatches for the token categories `cats` and line samples for the boxes, from (x, y)."""
    for cat in cats:
        name = CATEGORY_NAMES[cat]
        cv2.rectangle(page, (x, y - 10), (x + 14, y + 2), CATEGORY_COLORS[cat], -1)
        cv2.rectangle(page, (x, y - 10), (x + 14, y + 2), (0, 0, 0), 1)
        cv2.putText(page, name, (x + 19, y), _FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        x += 24 + cv2.getTextSize(name, _FONT, 0.42, 1)[0][0] + 14
    for color, name in ((GT_COLOR, "ground truth"), (RELEVANT_COLOR, "relevant agent")):
        # Outlined, so that the white of ground truth shows on white paper.
        cv2.line(page, (x, y - 4), (x + 20, y - 4), (0, 0, 0), 4, cv2.LINE_AA)
        cv2.line(page, (x, y - 4), (x + 20, y - 4), color, 2, cv2.LINE_AA)
        cv2.putText(page, name, (x + 25, y), _FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + cv2.getTextSize(name, _FONT, 0.42, 1)[0][0] + 14


__all__ = ["camera_page", "camera_view", "camera_yaw", "page_size", "view_layout", "view_name"]
