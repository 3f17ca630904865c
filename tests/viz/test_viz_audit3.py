"""Audit 3 of the pictures: pixel geometry checked against its definitions, the strategies'
categories against what their streams held, predictions against the score threshold, and what
an output folder holds before and after.

A token (r, c) of a 16-pixel patch grid covers pixels [16r, 16r + 16) x [16c, 16c + 16) of the
image the detector saw; upscaled s times, [16sr, 16s(r + 1)) x [16sc, 16s(c + 1)). A pixel
centre u of that image lands at s * u + (s - 1) / 2 once upscaled (OpenCV's half-pixel grid).
"""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from viz_builders import micro_run as build_micro_run

from sparsekit.viz import capture, figures
from sparsekit.viz.bev import BevPanel, BevScene, bev_figure
from sparsekit.viz.cameras import camera_page, camera_view
from sparsekit.viz.capture import open_run, record_sample
from sparsekit.viz.draw import CATEGORY_COLORS, TINT_ALPHA
from sparsekit.viz.stages import DROPPED, KEPT, MERGED, REACTIVATED, STORED

# A camera at the ego origin looking along +x: camera x = -ego y, y = -ego z, z = ego x.
EXTRINSICS = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
# The store3d micro run's pages (`viz_builders`: tokens thinned before block 1, back before 3).
PAGES = ["tokens_stage1_backbone.0.png", "tokens_stage2_backbone.1.png",
         "tokens_stage3_backbone.3.png"]  # fmt: skip


@pytest.fixture(scope="module")
def micro_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store3d run folder as `sparsekit train` leaves it, one validation frame."""
    return build_micro_run(tmp_path_factory.mktemp("audit3"), "viz-audit3", frames=1)


def strategy_run(root: Path, strategy: str) -> Path:
    """`root/run`: the micro run's recipe under another strategy, fresh weights (seed 0)."""
    return build_micro_run(root, f"viz-{strategy}", frames=1, strategy=strategy)


# --- token cells, pixel by pixel --------------------------------------------------------------


def expected_view(raw: np.ndarray, cats: np.ndarray, cols: int, patch: int) -> np.ndarray:
    """The definition: each pixel blended towards the colour of the token whose patch holds it
    (`(1 - a) * raw + a * colour`, rounded), then darkened to a third on the two pixel lines
    either side of a patch edge between tokens of different categories."""
    h, w = raw.shape[:2]
    v, u = np.mgrid[0:h, 0:w]
    token = (v // patch) * cols + u // patch
    cat = cats[token]
    alpha = np.vectorize(TINT_ALPHA.get)(cat)[..., None]
    color = np.array([CATEGORY_COLORS[int(c)] for c in cats])[token]
    out = np.floor((1 - alpha) * raw + alpha * color + 0.5).clip(0, 255).astype(np.int64)
    grid = cats.reshape(-1, cols)
    r, c = v // patch, u // patch
    # A vertical edge at u = patch * (c + 1) darkens columns u - 1 and u of the row's cells.
    right = (u % patch == patch - 1) & (c + 1 < grid.shape[1])
    left = (u % patch == 0) & (c > 0)
    differs_right = np.zeros_like(right)
    differs_right[right] = grid[r[right], c[right]] != grid[r[right], c[right] + 1]
    differs_left = np.zeros_like(left)
    differs_left[left] = grid[r[left], c[left]] != grid[r[left], c[left] - 1]
    below = (v % patch == patch - 1) & (r + 1 < grid.shape[0])
    above = (v % patch == 0) & (r > 0)
    differs_below = np.zeros_like(below)
    differs_below[below] = grid[r[below], c[below]] != grid[r[below] + 1, c[below]]
    differs_above = np.zeros_like(above)
    differs_above[above] = grid[r[above], c[above]] != grid[r[above] - 1, c[above]]
    times = (differs_right | differs_left).astype(int) + (differs_below | differs_above)
    return out // 3 ** times[..., None]


@pytest.mark.parametrize("scale", [1, 2])
def test_each_token_tints_exactly_its_16_pixel_patch(scale):
    # A 2 x 3 grid of 16-pixel patches over an image whose every pixel differs from its
    # neighbours, so that a patch drawn a pixel off shows.
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    cats = np.array([KEPT, STORED, STORED, DROPPED, REACTIVATED, MERGED])
    view = camera_view(image, cats, (2, 3), np.eye(3), EXTRINSICS, np.zeros((0, 9)),
                       np.zeros(0, dtype=bool), scale=scale)  # fmt: skip
    raw = cv2.resize(image, (48 * scale, 32 * scale), interpolation=cv2.INTER_LINEAR)
    # Within 1 of the definition (float32 blending rounds a half either way); a patch or an edge
    # line a pixel off would differ by far more on this image.
    expected = expected_view(raw, cats, 3, 16 * scale)
    assert np.abs(view.astype(np.int64) - expected).max() <= 1


def test_an_upscaled_view_draws_a_box_at_the_upscaled_pixel_centres():
    # A flat box 100 m ahead, 20 m wide, its top and bottom edges on the camera's axis: in the
    # 48 x 32 image they run along pixel row 10 from column 10 to 30; upscaled three times, along
    # row 3 * 10 + 1 = 31 from column 31 to 91 (not row 30, from 30 to 90).
    intrinsics = np.array([[100.0, 0.0, 20.0], [0.0, 100.0, 10.0], [0.0, 0.0, 1.0]])
    box = np.array([[100.0, 0.0, 0.0, 1e-3, 20.0, 1e-3, 0.0, 0.0, 0.0]])
    image = np.zeros((32, 48, 3), dtype=np.uint8)
    view = camera_view(image, np.full(6, DROPPED), (2, 3), intrinsics, EXTRINSICS, box,
                       np.zeros(1, dtype=bool), scale=3)  # fmt: skip
    # The white ground-truth line's core on dark patches (anti-aliasing greys the rows beside).
    v, u = np.nonzero(view.min(axis=-1) > 240)
    assert set(v) == {31}
    assert (u.min(), u.max()) == (31, 91)


def test_a_page_title_wider_than_small_views_stays_inside_the_page():
    # --scale 1 on 64 x 192 views: a page 584 pixels wide, under a title of about 1,000 at the
    # header's font; cut, it would lose the stage and its shares, which come last.
    title = ("viz-audit3 (store3d, tkr 0.5) - sample 0: synthetic-val-0000 frame 0 - tokens, "
             "stage 2/3 (blocks 1-2): kept 62% stored 38%")  # fmt: skip
    views = [np.full((64, 192, 3), 255, dtype=np.uint8) for _ in range(6)]
    page = camera_page(views, [[1, 0, 2], [4, 3, 5]], title, [KEPT, STORED])
    ink = page[:26].min(axis=-1) < 128  # the title's band, above the legend's swatches
    assert page.shape[1] == 584 and ink.any()
    assert not ink[:, -3:].any()  # nothing runs off the right edge
    assert ink[:, -150:].any()  # and the title reaches near it: the stage's shares are there


# --- the strategies' categories against their streams ---------------------------------------


@pytest.mark.parametrize(
    ("strategy", "absent"),
    [("dynamicvit", DROPPED), ("toc3d", MERGED)],
    ids=["dynamicvit", "toc3d"],
)
def test_tokens_a_block_did_not_process_are_dropped_or_merged(tmp_path, strategy, absent):
    # DynamicViT removes tokens for good; ToC3D folds them into representatives (positions past
    # the dense layout) and restores them after the stage: neither stores one for later.
    recipe, checkpoint = open_run(strategy_run(tmp_path, strategy))
    record = record_sample(recipe, checkpoint, 0, progress=False).record
    sites = record.of_kind("backbone")
    cats = record.categories("backbone")
    thinned = False
    for s, site in enumerate(sites):
        held = np.zeros((site.index.shape[0], site.total), dtype=bool)
        for row, index in enumerate(site.index):
            held[row, index[index < site.total]] = True
            if strategy == "toc3d" and not held[row].all():
                assert (index >= site.total).any()  # the row carries representatives
        thinned |= not held.all()
        np.testing.assert_array_equal(cats[s], np.where(held, KEPT, absent), err_msg=site.name)
    assert thinned


def test_store3d_categories_are_what_each_block_processed(micro_run, monkeypatch):
    # Read off the blocks themselves (the grid positions of the tokens each one attends over),
    # not off the strategy: kept where processed and never left out before, reactivated where
    # processed after being left out, stored where left out and processed later, dropped where
    # never processed again.
    processed = []
    build = capture.build_detector

    def build_watched(recipe):
        model = build(recipe)
        for block in model.backbone.blocks:
            block.register_forward_pre_hook(lambda _, args: processed.append(args[1]))
        return model

    monkeypatch.setattr(capture, "build_detector", build_watched)
    recipe, checkpoint = open_run(micro_run)
    sample = record_sample(recipe, checkpoint, 0, progress=False)  # the split's first frame
    rows, cols = sample.spec.grid
    held = np.zeros((len(processed), sample.spec.views, rows * cols), dtype=bool)
    for s, geometry in enumerate(processed):
        cells = geometry.pos.numpy()
        if geometry.view is None:  # one row per image
            for v, image in enumerate(cells):
                held[s, v, image[:, 0] * cols + image[:, 1]] = True
        else:  # store3d ranks the views jointly: one row, each token's image in `view`
            held[s, geometry.view.numpy()[0], cells[0, :, 0] * cols + cells[0, :, 1]] = True
    expected = np.empty(held.shape, dtype=np.int64)
    for s in range(len(held)):
        left_out = (~held[:s]).any(axis=0)
        later = held[s + 1 :].any(axis=0)
        expected[s] = np.where(
            held[s], np.where(left_out, REACTIVATED, KEPT), np.where(later, STORED, DROPPED)
        )
    np.testing.assert_array_equal(sample.record.categories("backbone"), expected)
    # This run stores tokens before block 1 and brings every one of them back at block 3.
    assert (expected[1] == STORED).any()
    np.testing.assert_array_equal(expected[3] == REACTIVATED, expected[1] == STORED)


# --- the BEV: box corners and the predictions drawn -----------------------------------------


def test_a_bev_box_turns_counter_clockwise_by_its_yaw_with_its_length_along_the_heading():
    yaw, (x, y), (length, width) = math.pi / 6, (10.0, 5.0), (4.0, 2.0)
    box = np.array([[x, y, 0.0, length, width, 1.5, yaw, 0.0, 0.0]])
    scene = BevScene(gt=box, relevant=np.zeros(1, dtype=bool), pred=np.zeros((0, 9)),
                     extent=50.0, ego_size=(4.0, 2.0))  # fmt: skip
    panel = BevPanel(title="q", ref=np.zeros((1, 3)), cats=np.array([KEPT]))
    ax = bev_figure([panel], scene, "t").axes[0]

    def corner(a: float, b: float) -> tuple[float, float]:
        # (a, b) along and across the heading, rotated counter-clockwise by the yaw; drawn as
        # the plot's (ego y, ego x).
        cx = x + a * math.cos(yaw) - b * math.sin(yaw)
        cy = y + a * math.sin(yaw) + b * math.cos(yaw)
        return round(cy, 9), round(cx, 9)

    drawn = {tuple(p) for p in ax.patches[0].get_xy()[:4].round(9)}
    assert drawn == {corner(a, b) for a in (2.0, -2.0) for b in (1.0, -1.0)}
    front = {tuple(p) for p in ax.lines[0].get_xydata().round(9)}
    assert front == {corner(2.0, 1.0), corner(2.0, -1.0)}


def test_bev_queries_stand_at_their_reference_points_and_predictions_apart_from_the_truth():
    # Query 0 (kept) 20 m ahead and 10 m left, query 1 (stored) 5 m behind and 30 m right: at
    # the plot's (ego y, ego x). Ground truth solid black, predictions dashed in another colour.
    panel = BevPanel(title="q", ref=np.array([[20.0, 10.0, 0.0], [-5.0, -30.0, 0.0]]),
                     cats=np.array([KEPT, STORED]))  # fmt: skip
    box = np.array([[30.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])
    pred = np.array([[30.0, 3.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])
    scene = BevScene(gt=box, relevant=np.zeros(1, dtype=bool), pred=pred, extent=50.0,
                     ego_size=(4.0, 2.0))  # fmt: skip
    ax = bev_figure([panel], scene, "t").axes[0]
    points = {tuple(o) for c in ax.collections for o in c.get_offsets().tolist()}
    assert points == {(10.0, 20.0), (-30.0, -5.0)}
    gt, pred = ax.patches[0], ax.patches[1]  # truth first, then predictions, then the ego
    np.testing.assert_allclose(gt.get_xy()[:4].mean(axis=0), [0.0, 30.0])
    np.testing.assert_allclose(pred.get_xy()[:4].mean(axis=0), [3.0, 30.0])
    assert gt.get_linestyle() == "-" and pred.get_linestyle() == "--"
    assert tuple(gt.get_edgecolor()[:3]) == (0.0, 0.0, 0.0)
    assert tuple(pred.get_edgecolor()[:3]) != (0.0, 0.0, 0.0)


def test_only_predictions_at_or_above_the_score_are_drawn_decoded(micro_run, monkeypatch, tmp_path):
    recipe, checkpoint = open_run(micro_run)
    sample = record_sample(recipe, checkpoint, 0, progress=False)
    q, k = sample.output.logits.shape[1:]
    logits = torch.full((1, q, k), -20.0)
    logits[0, 0, 2] = math.log(0.8 / 0.2)  # score 0.8: drawn at --score 0.3
    logits[0, 1, 0] = math.log(0.25 / 0.75)  # score 0.25: not drawn
    boxes = torch.zeros(1, q, 10)
    yaw = 2.5
    # The regression layout: centre, log sizes, sin and cos of the yaw, velocity.
    boxes[0, 0] = torch.tensor([12.0, -6.0, 0.5, math.log(4.5), math.log(1.9), math.log(1.6),
                                math.sin(yaw), math.cos(yaw), 1.0, 0.0])  # fmt: skip
    boxes[0, 1] = torch.tensor([-20.0, 9.0, 0.5, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    sample = replace(sample, output=SimpleNamespace(logits=logits, boxes=boxes))
    seen = {}
    monkeypatch.setattr(figures, "write_bev", lambda *a: seen.update(scene=a[2], title=a[3]))
    gt = np.zeros((0, 9))
    figures.write_query_bev(sample, tmp_path / "bev.png", gt, np.zeros(0, dtype=bool), "h", 0.3)
    np.testing.assert_allclose(
        seen["scene"].pred, [[12.0, -6.0, 0.5, 4.5, 1.9, 1.6, yaw, 1.0, 0.0]], rtol=1e-5
    )
    assert re.search(r"\b1 predictions? with score >= 0\.3,", seen["title"])


# --- the output folder --------------------------------------------------------------------


def test_the_same_command_twice_writes_the_same_bytes(cli, micro_run, tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    for out in (first, second):
        code, _, err = cli("viz", str(micro_run), "--sample", "0", "--out", str(out))
        assert code == 0, err
    names = sorted(p.name for p in first.iterdir())
    assert names == sorted([*PAGES, "bev.png"])
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


@pytest.mark.parametrize("taken", ["bev.png", "tokens_stage2_backbone.1.png"])
def test_a_folder_where_a_picture_goes_is_refused_before_any_picture(cli, micro_run, tmp_path,
                                                                     taken):  # fmt: skip
    (tmp_path / taken).mkdir()
    code, out, err = cli("viz", str(micro_run), "--sample", "0", "--out", str(tmp_path))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert f"{tmp_path / taken}: is a folder where viz writes a picture" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [taken]  # nothing written


def test_an_earlier_vizs_pages_of_other_stages_are_removed(cli, micro_run, tmp_path):
    # A DynamicViT run's pages (sites 0-3) from an earlier viz into the same folder: left, its
    # stage 3 and 4 would stand beside this run's three pages as if they were this sample's.
    for name in ("tokens_stage3_backbone.2.png", "tokens_stage4_backbone.3.png"):
        (tmp_path / name).write_bytes(b"an earlier page")
    others = ["notes.png", "tokens_stage1_backbone.0.png.bak", "my_tokens_stage1_backbone.0.png"]
    for name in others:
        (tmp_path / name).write_bytes(b"not a page of viz")
    code, out, _ = cli("viz", str(micro_run), "--sample", "0", "--out", str(tmp_path))
    assert code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*PAGES, "bev.png", *others])
    assert f"removed {tmp_path / 'tokens_stage4_backbone.3.png'}" in out
