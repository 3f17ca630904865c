"""Token overlays on a hand-made image, and a hand-placed box in a hand-made camera."""

from __future__ import annotations

import numpy as np
import pytest

from sparsekit.viz.draw import CATEGORY_COLORS, TINT_ALPHA, draw_box, tint_tokens
from sparsekit.viz.project import box_corners, box_segments, project_points
from sparsekit.viz.stages import DROPPED, KEPT, MERGED, REACTIVATED, STORED

# A camera at the ego origin looking along +x: camera x = -ego y, y = -ego z, z = ego x.
EXTRINSICS = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
INTRINSICS = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
# A 2 m cube 10 m ahead: its near face (x = 9) and far face (x = 11) in pixels, by hand.
CUBE = np.array([10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0])
NEAR_FACE = [(50 - 100 / 9, 40 - 100 / 9), (50 + 100 / 9, 40 + 100 / 9)]
FAR_FACE = [(50 - 100 / 11, 40 - 100 / 11), (50 + 100 / 11, 40 + 100 / 11)]


def test_tinting_colours_each_patch_by_its_tokens_category():
    image = np.full((4, 6, 3), 100, dtype=np.uint8)  # a 2 x 3 grid of 2 x 2 patches
    cats = np.array([KEPT, STORED, REACTIVATED, DROPPED, MERGED, KEPT])
    out = tint_tokens(image, cats, (2, 3))
    for token, cat in enumerate(cats):
        r, c = divmod(token, 3)
        a = TINT_ALPHA[int(cat)]
        expected = np.round((1 - a) * 100 + a * np.array(CATEGORY_COLORS[int(cat)]))
        patch = out[2 * r : 2 * r + 2, 2 * c : 2 * c + 2].reshape(-1, 3)
        np.testing.assert_array_equal(patch, np.broadcast_to(expected, patch.shape))


def test_tinting_an_upscaled_image_keeps_patches_aligned():
    image = np.zeros((8, 12, 3), dtype=np.uint8)  # the same grid at twice the size
    out = tint_tokens(image, np.array([DROPPED, KEPT, KEPT, KEPT, KEPT, STORED]), (2, 3))
    assert (out[:4, :4] == out[0, 0]).all() and (out[4:, 8:] == out[7, 11]).all()
    assert not (out[:4, 4:8] == out[0, 0]).all()


def test_an_image_that_does_not_divide_into_the_grid_is_refused():
    with pytest.raises(ValueError, match="token grid"):
        tint_tokens(np.zeros((5, 6, 3), dtype=np.uint8), np.zeros(6, dtype=int), (2, 3))


def test_a_box_ahead_projects_to_the_pixels_computed_by_hand():
    uv, depth = project_points(box_corners(CUBE[None])[0], INTRINSICS, EXTRINSICS)
    corners = {(round(u, 6), round(v, 6)) for u, v in uv}
    faces = [NEAR_FACE, FAR_FACE]
    expected = {(round(u, 6), round(v, 6)) for (u0, v0), (u1, v1) in faces
                for u in (u0, u1) for v in (v0, v1)}  # fmt: skip
    assert corners == expected
    assert sorted(depth.round(6)) == [9.0] * 4 + [11.0] * 4


def test_the_drawn_box_lights_its_corners_and_nothing_far_from_its_edges():
    out = draw_box(np.zeros((80, 100, 3), dtype=np.uint8), CUBE, INTRINSICS, EXTRINSICS,
                   (255, 255, 255))  # fmt: skip
    lit = out.max(-1) > 0
    for (u0, v0), (u1, v1) in (NEAR_FACE, FAR_FACE):
        for u, v in ((u0, v0), (u0, v1), (u1, v0), (u1, v1)):
            assert lit[round(v), round(u)]
    # Outside the near face's square (which contains the whole drawing) nothing is lit.
    (a, b), (c, d) = NEAR_FACE
    rows, cols = np.nonzero(lit)
    assert cols.min() >= a - 1.5 and cols.max() <= c + 1.5
    assert rows.min() >= b - 1.5 and rows.max() <= d + 1.5


def test_a_box_behind_the_camera_draws_nothing():
    behind = CUBE.copy()
    behind[0] = -10.0
    out = draw_box(np.zeros((80, 100, 3), dtype=np.uint8), behind, INTRINSICS, EXTRINSICS,
                   (255, 255, 255))  # fmt: skip
    assert not out.any()


def test_edges_crossing_the_camera_plane_are_cut_in_front_of_it():
    around = CUBE.copy()
    around[0] = 0.0  # the camera sits inside the box: only its front half can show
    segments = box_segments(around, INTRINSICS, EXTRINSICS)
    assert segments and all(np.isfinite(p).all() and np.isfinite(q).all() for p, q in segments)
