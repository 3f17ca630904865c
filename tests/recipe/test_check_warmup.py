"""A linear warm-up of the keep ratios longer than the training is warned of, by `check` and by
`train`: the run would end short of its target ratios and be scored and timed at ratios it
never trained at (a grid's `--set train.steps=100` under rows that warm up over 150)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from sparsekit.recipe import load_recipe
from sparsekit.train.loop import warmup_outlasts_training

ROOT = Path(__file__).resolve().parents[2]
STORE3D = ROOT / "recipes" / "tiny" / "store3d-1_2.toml"  # 1,500 steps, 750 of linear warm-up


def test_a_warm_up_longer_than_the_training_is_named_with_how_far_it_gets():
    recipe = load_recipe(STORE3D, ["train.steps=300", "strategy.warmup_steps=400"])
    assert warmup_outlasts_training(recipe) == (
        f"{STORE3D}: strategy.warmup_steps: 400 steps of linear warm-up outlast train.steps "
        "300: the run ends at 75% of the way to its target keep ratios; shorten "
        "strategy.warmup_steps or lengthen training"
    )


@pytest.mark.parametrize(
    "overrides",
    [
        [],  # the shipped recipe: 750 of 1,500
        ["train.steps=400", "strategy.warmup_steps=400"],  # reaches the targets at the end
        ["train.steps=300", "strategy.warmup_steps=400", "strategy.warmup='flat'"],
        ["train.steps=300", "strategy.warmup_steps=400", "strategy.name='dense'"],
    ],
)
def test_a_warm_up_that_fits_or_none_is_not_warned_of(overrides):
    assert warmup_outlasts_training(load_recipe(STORE3D, overrides)) is None


def test_check_warns_and_still_passes(cli):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, _ = cli("check", str(STORE3D), "--set", "strategy.warmup_steps=2000")
    assert code == 0
    assert [str(w.message) for w in caught if "outlast" in str(w.message)] == [
        f"{STORE3D}: strategy.warmup_steps: 2000 steps of linear warm-up outlast train.steps "
        "1500: the run ends at 75% of the way to its target keep ratios; shorten "
        "strategy.warmup_steps or lengthen training"
    ]
