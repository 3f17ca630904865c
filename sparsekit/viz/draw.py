"""Drawing on camera images with OpenCV: token patches tinted by category, projected boxes.

Images are RGB uint8 `[H, W, 3]`; colours are RGB. Every function returns a new image.
"""

from __future__ import annotations

import cv2
import numpy as np

from sparsekit.viz.project import BOX_EDGES, FRONT_CROSS, box_segments
from sparsekit.viz.stages import DROPPED, KEPT, MERGED, REACTIVATED, STORED

# One colour per category, far apart in hue so that they read on any camera image.
CATEGORY_COLORS: dict[int, tuple[int, int, int]] = {
    KEPT: (40, 200, 90),  # green
    STORED: (255, 150, 0),  # orange
    REACTIVATED: (40, 120, 255),  # blue
    DROPPED: (40, 40, 40),  # near black: the patch fades out
    MERGED: (190, 60, 200),  # purple
}
GT_COLOR = (255, 255, 255)
RELEVANT_COLOR = (255, 40, 40)
PRED_COLOR = (0, 150, 170)  # teal: apart from the categories and from red

# How strongly a category's colour covers its patch (dropped patches fade almost out).
TINT_ALPHA: dict[int, float] = {KEPT: 0.25, STORED: 0.55, REACTIVATED: 0.55, DROPPED: 0.75,
                               MERGED: 0.55}  # fmt: skip


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A float image `[3, H, W]` in [0, 1] (the batch's layout) as RGB uint8 `[H, W, 3]`."""
    hwc = np.clip(np.asarray(image, dtype=np.float32).transpose(1, 2, 0), 0.0, 1.0)
    return np.ascontiguousarray((hwc * 255.0 + 0.5).astype(np.uint8))


def tint_tokens(image: np.ndarray, cats: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """The image with each token's patch blended towards its category's colour.

    Args:
        image: RGB uint8 `[H, W, 3]`, H and W multiples of the grid (patches are H/rows by
            W/cols pixels, so an upscaled image keeps its patches aligned).
        cats: category of every token in raster order `[rows * cols]`.
        grid: token grid (rows, cols).
    """
    rows, cols = grid
    h, w = image.shape[:2]
    if h % rows or w % cols:
        raise ValueError(f"image {h}x{w} does not divide into the {rows}x{cols} token grid")
    per_pixel = np.asarray(cats).reshape(rows, cols)
    per_pixel = per_pixel.repeat(h // rows, 0).repeat(w // cols, 1)  # [H, W]
    colors = np.zeros((max(CATEGORY_COLORS) + 1, 3), dtype=np.float32)
    alphas = np.zeros(max(CATEGORY_COLORS) + 1, dtype=np.float32)
    for cat, color in CATEGORY_COLORS.items():
        colors[cat], alphas[cat] = color, TINT_ALPHA[cat]
    a = alphas[per_pixel][..., None]
    out = (1.0 - a) * image.astype(np.float32) + a * colors[per_pixel]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def draw_patch_borders(image: np.ndarray, cats: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Thin dark lines where neighbouring tokens differ in category (so patches read as cells)."""
    rows, cols = grid
    h, w = image.shape[:2]
    ph, pw = h // rows, w // cols
    c = np.asarray(cats).reshape(rows, cols)
    out = image.copy()
    for r, col in zip(*np.nonzero(c[:, 1:] != c[:, :-1]), strict=True):
        x = (col + 1) * pw
        out[r * ph : (r + 1) * ph, x - 1 : x + 1] //= 3
    for r, col in zip(*np.nonzero(c[1:] != c[:-1]), strict=True):
        y = (r + 1) * ph
        out[y - 1 : y + 1, col * pw : (col + 1) * pw] //= 3
    return out


def draw_box(
    image: np.ndarray,
    box: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    color: tuple[int, int, int],
    thickness: int = 1,
) -> np.ndarray:
    """The image with one ego-frame box `[>=7]` drawn as its projected wireframe.

    The front face gets a cross, so that the heading reads as in nuScenes renderings.
    """
    out = image.copy()
    segments = box_segments(box, intrinsics, extrinsics, BOX_EDGES + FRONT_CROSS)
    for p, q in segments:
        # Far outside the image OpenCV's integer coordinates would overflow; clip first.
        ok, a, b = cv2.clipLine((0, 0, out.shape[1], out.shape[0]), _pixel(p), _pixel(q))
        if ok:
            cv2.line(out, a, b, color, thickness, cv2.LINE_AA)
    return out


def _pixel(p: np.ndarray) -> tuple[int, int]:
    limit = 1 << 20
    return int(np.clip(round(float(p[0])), -limit, limit)), int(
        np.clip(round(float(p[1])), -limit, limit)
    )


__all__ = [
    "CATEGORY_COLORS",
    "GT_COLOR",
    "PRED_COLOR",
    "RELEVANT_COLOR",
    "draw_box",
    "draw_patch_borders",
    "tint_tokens",
    "to_uint8",
]
