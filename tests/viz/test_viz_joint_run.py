"""A store3d run that ranks a frame's views jointly (`rank_tokens = "joint"`), from the
command line: evaluated, and drawn image by image."""

from __future__ import annotations

import json

import pytest
import torch
from viz_builders import micro_run

from sparsekit.cli import main
from sparsekit.viz.capture import open_run, record_sample


def test_a_joint_run_evaluates_and_draws_every_image_from_the_command_line(tmp_path):
    """`sparsekit eval` and `sparsekit viz` on a run that ranks views jointly: the
    token recall counts the joint sites' tokens, and the token pages show every view with
    its own kept count."""
    run = micro_run(tmp_path)
    recipe = run / "recipe.toml"
    # The resolved recipe writes every key out: store3d's default ranks views jointly.
    assert 'rank_tokens = "joint"' in recipe.read_text(encoding="utf-8")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        code = main(["viz", str(run), "--sample", "1", "--out", str(tmp_path / "viz")])
        assert code == 0
        assert sorted(p.name for p in (tmp_path / "viz").glob("tokens_*.png")) == [
            "tokens_stage1_backbone.0.png",
            "tokens_stage2_backbone.1.png",
            "tokens_stage3_backbone.3.png",
        ]
        recipe_of_run, checkpoint = open_run(run)
        assert recipe_of_run.strategy.rank_tokens == "joint"
        sample = record_sample(recipe_of_run, checkpoint, 1, progress=False)
        site = sample.record.of_kind("backbone")[1]  # thinned before block 1
        views = sample.spec.views
        assert site.index.shape[0] == views
        kept = (site.index >= 0).sum(1)
        ratio = sample.output.state.fractions["backbone.1"]
        assert int(kept.sum()) == round(ratio * views * site.total)
        code = main(["eval", str(recipe), "--checkpoint", str(run / "final.pt"),
                     "--out", str(tmp_path / "eval")])  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    assert code == 0
    metrics = json.loads((tmp_path / "eval" / "eval.json").read_text(encoding="utf-8"))
    assert 0.0 <= metrics["token_recall"] <= 1.0 and metrics["mkr"] < 1.0
    # MKR per camera: its mean over the cameras is MKR (no merged representatives here), and
    # ranked jointly the cameras keep unequal shares.
    by_view = metrics["mkr_by_view"]
    assert len(by_view) == 6 and sum(by_view) / 6 == pytest.approx(metrics["mkr"])
    assert max(by_view) > min(by_view)
