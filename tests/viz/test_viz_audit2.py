"""Audit 2 of the pictures: what a reviewer of SToRe3D's Figure 1 checks, as hand-made cases.

Merged tokens come back as kept, not reactivated (a merge buffer puts them back after every
block, as ToC3D does: nothing is stored); the BEV's ticks read ego-frame metres; a one-panel
BEV's title fits its width; the views stand in nuScenes' order.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from viz_builders import SPEC, FirstFeature
from viz_builders import micro_run as build_micro_run

from sparsekit.data.cameras import CAMERA_NAMES, nuscenes_rig
from sparsekit.sparsity import (
    ComposedStrategy,
    ExplicitSchedule,
    KeepSchedule,
    MergeBuffer,
    SiteContext,
    SparsityState,
    StoreBuffer,
    StrategyConfig,
    Stream,
    StreamPolicy,
    TopKRouter,
)
from sparsekit.viz.bev import BevPanel, BevScene, bev_figure, write_bev
from sparsekit.viz.cameras import HEADER, camera_page, view_layout
from sparsekit.viz.capture import open_run, record_sample
from sparsekit.viz.draw import CATEGORY_COLORS, TINT_ALPHA
from sparsekit.viz.figures import write_token_pages
from sparsekit.viz.record import RecordingStrategy
from sparsekit.viz.stages import DROPPED, KEPT, MERGED, REACTIVATED, STORED, categories

K, S, R, D, M = KEPT, STORED, REACTIVATED, DROPPED, MERGED


def half_at_layer_1(buffer) -> ComposedStrategy:
    """Queries: the best half kept before decoder layer 1; the rest handed to `buffer`
    (a store buffer gives them back before layer 2)."""
    strategy = ComposedStrategy(StrategyConfig(), SPEC)
    schedule = KeepSchedule(ExplicitSchedule({1: 0.5}), reactivate_at=2)
    strategy.policies["decoder"] = StreamPolicy(FirstFeature(), TopKRouter(), buffer, schedule)
    return strategy


def record_three_layers(strategy: ComposedStrategy) -> np.ndarray:
    """Categories `[3, 4]` of four queries (scores 3, 0, 2, 1) over three decoder sites."""
    recorder = RecordingStrategy(strategy)
    state = SparsityState()
    stream = Stream.dense(
        torch.tensor([[[3.0], [0.0], [2.0], [1.0]]]), {"ref": torch.zeros(1, 4, 3)}
    )
    with recorder.capture() as record:
        for layer in range(3):
            ctx = SiteContext(kind="decoder", layer=layer, spec=SPEC)
            stream = recorder.enter(stream, ctx, state)
            stream = recorder.exit(replace(stream, x=stream.x + 1.0), ctx, state)
        recorder.finish(stream, ctx, state)
    return record.categories("decoder")[:, 0]


def test_merged_queries_are_kept_at_the_next_layer_not_reactivated():
    # Layer 1 merges queries 1 and 3 into a representative and puts them back after its block
    # (ToC3D's unmerge): layer 2 processes all four, none of them was ever set aside.
    cats = record_three_layers(half_at_layer_1(MergeBuffer()))
    np.testing.assert_array_equal(cats, [[K, K, K, K], [K, M, K, M], [K, K, K, K]])


def test_stored_queries_are_still_reactivated():
    cats = record_three_layers(half_at_layer_1(StoreBuffer()))
    np.testing.assert_array_equal(cats, [[K, K, K, K], [K, S, K, S], [K, R, K, R]])


def test_a_merge_carried_into_the_next_block_is_merged_there_then_kept():
    # ToC3D keeps a stage's merge through its blocks: after block 1 the stream still holds the
    # representative (position 4 of a layout of 4), and block 3 has the unmerged items back.
    active = [np.array([[0, 1, 2, 3]]), np.array([[0, 2, 4]]), np.array([[0, 2, 4]]),
              np.array([[0, 1, 2, 3]])]  # fmt: skip
    after = [np.array([[0, 1, 2, 3]]), np.array([[0, 2, 4]]), np.array([[0, 1, 2, 3]]),
             np.array([[0, 1, 2, 3]])]  # fmt: skip
    np.testing.assert_array_equal(
        categories(active, 4, after)[:, 0],
        [[K, K, K, K], [K, M, K, M], [K, M, K, M], [K, K, K, K]],
    )


def test_an_item_left_out_after_its_block_comes_back_reactivated():
    active = [np.array([[0, 1]]), np.array([[0]]), np.array([[0, 1]])]
    np.testing.assert_array_equal(categories(active, 2, active)[:, 0], [[K, K], [K, S], [K, R]])


def bev_scene(gt: np.ndarray) -> BevScene:
    return BevScene(gt=gt, relevant=np.ones(len(gt), dtype=bool), pred=np.zeros((0, 9)),
                    extent=50.0, ego_size=(4.0, 2.0))  # fmt: skip


def one_panel() -> BevPanel:
    return BevPanel(title="queries", ref=np.zeros((1, 3)), cats=np.array([KEPT]))


def test_the_bev_ticks_read_the_ego_frame_coordinates_in_metres():
    # An agent 20 m ahead and 10 m to the left (ego +y): drawn left of the ego and above it,
    # where the horizontal axis reads +10 and the vertical one +20.
    agent = np.array([[20.0, 10.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])
    fig = bev_figure([one_panel()], bev_scene(agent), "t")
    ax = fig.axes[0]
    centre = ax.patches[0].get_xy()[:4].mean(axis=0)  # the agent's footprint, first drawn
    np.testing.assert_allclose(centre, [10.0, 20.0])
    to_px = ax.transData.transform
    (u_agent, v_agent), (u_ego, v_ego) = to_px([centre, (0.0, 0.0)])
    assert u_agent < u_ego and v_agent > v_ego  # left of the ego and ahead (pixels grow up)
    left, right = ax.get_xlim()
    assert left == 50.0 and right == -50.0


def test_the_bev_heading_edge_is_the_front_of_the_box():
    # Heading +90 degrees (towards ego +y): the front edge is the one at y = 10 + 2.
    agent = np.array([[20.0, 10.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2, 0.0, 0.0]])
    ax = bev_figure([one_panel()], bev_scene(agent), "t").axes[0]
    front = ax.lines[0].get_xydata()  # the heavier edge drawn with the agent's footprint
    np.testing.assert_allclose(front[:, 0], [12.0, 12.0], atol=1e-9)
    np.testing.assert_allclose(sorted(front[:, 1]), [19.0, 21.0], atol=1e-9)


def test_a_one_panel_bev_title_stays_inside_the_picture(tmp_path: Path):
    title = ("dynamicvit-1_2 (dynamicvit, tkr 0.5) - sample 3: synthetic-val-0000 frame 3\n"
             "4 predictions with score >= 0.3, 3 of 19 agents relevant")  # fmt: skip
    path = tmp_path / "bev.png"
    height, width = write_bev(path, [one_panel()], bev_scene(np.zeros((0, 9))), title)
    image = cv2.imread(str(path))
    assert image.shape[:2] == (height, width)
    band = image[: height // 8]  # the title, above the panel's own title
    ink = band.min(axis=-1) < 128
    assert ink.any()
    assert not ink[:, :3].any() and not ink[:, -3:].any()  # no text runs off either side


def test_views_stand_in_nuscenes_order_front_row_then_back_row():
    rig = nuscenes_rig(128, 352)
    names = [[CAMERA_NAMES[v] for v in row] for row in view_layout(rig.cam_from_ego)]
    assert names == [
        ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"],
        ["CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"],
    ]


def test_the_page_puts_each_view_in_its_layout_cell():
    views = [np.full((8, 10, 3), 10 * (v + 1), dtype=np.uint8) for v in range(6)]
    layout = [[1, 0, 2], [4, 3, 5]]
    page = camera_page(views, layout, "t", [KEPT])
    for r, row in enumerate(layout):
        for c, v in enumerate(row):
            y, x = HEADER + r * (8 + 4), c * (10 + 4)
            assert (page[y : y + 8, x : x + 10] == 10 * (v + 1)).all()


@pytest.fixture(scope="module")
def micro_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder as `sparsekit train` leaves it: the resolved recipe and `final.pt`."""
    return build_micro_run(tmp_path_factory.mktemp("audit2"), "viz-audit2", frames=1)


def test_viz_into_a_run_folder_leaves_the_trainings_temporary_files_alone(cli, micro_run):
    # A checkpoint being written by the training (`.last.pt.XXXXXXXX.tmp`) survives; what a
    # killed viz left of one of its own pictures goes.
    live = micro_run / ".last.pt.abcd1234.tmp"
    stale = micro_run / ".bev.png.abcd1234.tmp"
    live.write_bytes(b"half a checkpoint")
    stale.write_bytes(b"half a picture")
    code, out, _ = cli("viz", str(micro_run), "--sample", "0", "--out", str(micro_run))
    assert code == 0 and f"wrote {micro_run / 'bev.png'}" in out
    assert live.read_bytes() == b"half a checkpoint"
    assert not stale.exists()


def cell_category(cell: np.ndarray, raw: np.ndarray) -> int:
    """The category whose tint, `(1 - a) * raw + a * colour`, is nearest the drawn cell."""
    errors = {
        cat: np.abs(cell - ((1 - TINT_ALPHA[cat]) * raw + TINT_ALPHA[cat] * np.array(color))).mean()
        for cat, color in CATEGORY_COLORS.items()
    }
    return min(errors, key=errors.__getitem__)


def test_every_token_cell_is_tinted_by_its_category_in_its_view_and_patch(micro_run, tmp_path):
    recipe, checkpoint = open_run(micro_run)
    sample = record_sample(recipe, checkpoint, 0, progress=False)
    none = np.zeros((0, 9))  # no boxes: their lines would cross cells
    paths = write_token_pages(sample, tmp_path, none, np.zeros(0, dtype=bool), "t", scale=2)
    cats = sample.record.categories("backbone")
    starts = sample.record.stage_starts("backbone")
    sites = sample.record.of_kind("backbone")
    images = sample.batch["images"][0].numpy()
    rows, cols = sample.spec.grid
    h, w, p = 2 * images.shape[2], 2 * images.shape[3], 2 * 16  # views upscaled twice
    layout = [[1, 0, 2], [4, 3, 5]]  # nuScenes: FRONT_LEFT FRONT FRONT_RIGHT, then the back
    assert len(paths) == len(starts) >= 3
    for path, s in zip(paths, starts, strict=True):
        page = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float64)
        for r, row in enumerate(layout):
            for c, v in enumerate(row):
                view = page[HEADER + r * (h + 4) :, c * (w + 4) :][:h, :w]
                raw = cv2.resize((images[v].transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8),
                                 (w, h), interpolation=cv2.INTER_LINEAR)  # fmt: skip
                for t in range(rows * cols):
                    i, j = divmod(t, cols)
                    if i == 0 and j < 4:  # the camera's name is written there
                        continue
                    inner = (slice(i * p + 2, (i + 1) * p - 2), slice(j * p + 2, (j + 1) * p - 2))
                    assert cell_category(view[inner], raw[inner]) == cats[s, v, t], (path, v, t)
    # The last stage reactivates what the previous stages stored: every token is back.
    last = cats[starts[-1]]
    # Per image: its views are ranked jointly, so each kept its own count (-1 pads the rest).
    before = sites[starts[-1] - 1]
    stored_before = before.total - (before.index >= 0).sum(axis=1)
    assert ((last == REACTIVATED).sum(axis=1) == stored_before).all() and stored_before.sum() > 0
    assert ((last == KEPT) | (last == REACTIVATED)).all()
