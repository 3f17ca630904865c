"""Token recall: how many of the tokens under objects each backbone site's block processed."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sparsekit.data.loader import val_loader
from sparsekit.recipe import load_recipe
from sparsekit.sparsity import SiteContext, SparsityState, Stream
from sparsekit.train.build import build_detector
from sparsekit.train.evaluate import TokenRecall, ViewKeep, evaluate, object_tokens
from sparsekit.train.loop import train

MICRO = Path(__file__).with_name("micro.toml")


def site(layer: int, spec=None) -> SiteContext:
    return SiteContext(kind="backbone", layer=layer, spec=spec)


def active(index: list[list[int]], total: int) -> Stream:
    idx = torch.tensor(index)
    return Stream(x=torch.zeros(*idx.shape, 4), index=idx, total=total)


def test_kept_of_counts_the_marked_items_each_site_processed():
    state = SparsityState()
    state.record(site(0), Stream.dense(torch.zeros(2, 6, 4)))
    # Row 0 keeps 1, 4 and a merged representative (position 6: past the layout); row 1 keeps 0, 5.
    state.record(site(1), active([[1, 4, 6], [0, 5, 6]], 6))
    state.record(SiteContext(kind="decoder", layer=0, spec=None), active([[0]], 3))
    marked = torch.tensor([[0, 1, 1, 0, 0, 0], [1, 0, 0, 0, 0, 1]], dtype=torch.bool)
    assert state.kept_of("backbone", marked) == {"backbone.0": (4, 4), "backbone.1": (3, 4)}


def test_kept_of_refuses_a_mark_of_another_layout():
    state = SparsityState()
    state.record(site(0), active([[1, 2]], 6))
    with pytest.raises(ValueError, match="2 rows of 6, but site backbone.0 streams 1 rows of a 6"):
        state.kept_of("backbone", torch.zeros(2, 6, dtype=torch.bool))
    # Two images of 3 side by side would be one joint row of 6; of 6 each, they are not.
    assert state.kept_of("backbone", torch.ones(2, 3, dtype=torch.bool)) == {"backbone.0": (2, 6)}


def test_token_recall_pools_frames_per_site_then_averages_sites():
    recall = TokenRecall()
    for kept in ([[0, 1]], [[2, 3]]):
        state = SparsityState()
        state.record(site(0), Stream.dense(torch.zeros(1, 4, 4)))
        state.record(site(1), active(kept, 4))
        recall.add(state, torch.tensor([[True, True, True, False]]))
    # Site 1 kept 2 of 3 marked tokens, then 1 of 3: 3 of 6 over both frames.
    assert recall.per_site() == {"backbone.0": 1.0, "backbone.1": 0.5}
    assert recall.mean() == 0.75
    assert TokenRecall().mean() is None


def test_object_tokens_marks_the_cell_under_each_box_centre_in_range(cache):
    recipe = load_recipe(MICRO)
    model = build_detector(recipe)
    batch = next(iter(val_loader(recipe.data)))
    front = 0
    ego_from_cam = torch.linalg.inv(batch["extrinsics"][0, front].double())
    k = batch["intrinsics"][0, front].double()
    # A box 12 m along the front camera's axis, and one past the detection range.
    centre = ego_from_cam[:3, :3] @ torch.tensor([0.5, 0.3, 12.0], dtype=torch.float64)
    centre = centre + ego_from_cam[:3, 3]
    box = torch.tensor([*centre.tolist(), 4.0, 2.0, 1.5, 0.0, 0.0, 0.0])
    far = box.clone()
    far[0] = 80.0
    batch["boxes"] = [torch.stack([box, far]).float()]
    batch["labels"] = [torch.tensor([0, 0])]
    batch["num_pts"] = [torch.tensor([5, 5])]
    marked = object_tokens(model, batch)
    rows, cols = model.spec.grid
    assert marked.shape == (model.cfg.views, rows * cols)
    u = k[0, 0] * 0.5 / 12.0 + k[0, 2]
    v = k[1, 1] * 0.3 / 12.0 + k[1, 2]
    stride = model.cfg.vit.patch
    cell = int((v + 0.5) // stride) * cols + int((u + 0.5) // stride)
    assert marked[front].nonzero().flatten().tolist() == [cell]


def test_mkr_by_view_is_each_cameras_share_of_its_tokens_over_sites_and_frames():
    """Two cameras of 4 tokens. Frame 1 keeps 2 of each image's (rows per image), frame 2
    ranks the views jointly (one row of 8) and keeps 3 of camera 0's and 1 of camera 1's,
    plus a merged representative (position 8), which stands for no token."""
    keep = ViewKeep(views=2, tokens=4)
    first = SparsityState()
    first.record(site(0), Stream.dense(torch.zeros(2, 4, 1)))
    first.record(site(1), active([[0, 3], [1, 2]], 4))
    first.record(SiteContext(kind="decoder", layer=0, spec=None), active([[0]], 3))
    keep.add(first, images=2)
    second = SparsityState()
    second.record(site(0), Stream.dense(torch.zeros(2, 4, 1)))
    second.record(site(1), active([[0, 1, 3, 6, 8]], 8))
    keep.add(second, images=2)
    # Camera 0: 1, 1/2, 1, 3/4 over the four site records; camera 1: 1, 1/2, 1, 1/4.
    assert keep.mean() == [pytest.approx(3.25 / 4), pytest.approx(2.75 / 4)]
    assert ViewKeep(views=3, tokens=4).mean() == [1.0, 1.0, 1.0]


def test_eval_reports_token_recall_beside_mkr(cache, tmp_path):
    final = train(load_recipe(MICRO, ["train.steps=1"]), tmp_path / "run")
    dense = evaluate(load_recipe(MICRO), final, tmp_path / "dense", progress=False)
    assert dense["token_recall"] == 1.0
    assert dense["token_recall_sites"] == {"backbone.0": 1.0, "backbone.1": 1.0}
    thinned = load_recipe(
        MICRO, ["strategy.name=random", "strategy.tkr=0.5", "strategy.tokens.layers=[1]"]
    )
    sparse = evaluate(thinned, final, tmp_path / "random", progress=False)
    sites = sparse["token_recall_sites"]
    assert sites["backbone.0"] == 1.0 and 0.0 < sites["backbone.1"] < 1.0
    assert sparse["token_recall"] == pytest.approx((1.0 + sites["backbone.1"]) / 2)
    # Ranked per image, every camera keeps what all do.
    assert dense["mkr_by_view"] == [1.0] * len(dense["mkr_by_view"])
    assert sparse["mkr_by_view"] == pytest.approx([sparse["mkr"]] * len(sparse["mkr_by_view"]))
