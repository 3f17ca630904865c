"""The README's promise: swapping strategies is a one-line change of `[strategy] name`.

Every shipped recipe with a `[strategy]` table, its name line changed to each registered
strategy, must still validate (and, on the tiny preset, build a detector): the shipped recipes
carry only the keys that every thinning strategy shares, a strategy's own keys stay at their
defaults (as comments), and `dense` accepts the shared keys.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sparsekit import registry
from sparsekit.recipe import load_recipe
from sparsekit.train.build import build_detector

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
STRATEGY_NAME = re.compile(r'(\[strategy\]\s*\nname = ")([a-z0-9_]+)(")')
SHIPPED = sorted(
    p
    for folder in ("tiny", "bench", "paper")
    for p in (RECIPES / folder).glob("*.toml")
    if STRATEGY_NAME.search(p.read_text(encoding="utf-8"))
)


def swapped(recipe: Path, strategy: str) -> tuple[Path, str]:
    """A copy of `recipe` beside it (so relative paths still resolve) with another name line."""
    text = recipe.read_text(encoding="utf-8")
    match = STRATEGY_NAME.search(text)
    assert match is not None
    out = recipe.parent / f".swap-{recipe.stem}-{strategy}.toml"
    return out, text[: match.start(2)] + strategy + text[match.end(2) :]


def test_every_strategy_recipe_is_covered():
    names = {p.stem.split("-")[0] for p in SHIPPED if p.parent.name == "tiny"}
    assert {"dense", "random", "dynamicvit", "toc3d", "store3d"} <= names
    assert len(SHIPPED) >= 30


@pytest.mark.parametrize("recipe", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_one_line_swap_to_every_strategy_validates(recipe: Path):
    for strategy in registry.names():
        path, text = swapped(recipe, strategy)
        path.write_text(text, encoding="utf-8")
        try:
            loaded = load_recipe(path)
            assert loaded.strategy.name == strategy
            if recipe.parent.name == "tiny":
                model = build_detector(loaded)
                assert type(model.strategy) is registry.get(strategy)
        finally:
            path.unlink()


def test_bench_store3d_recipe_writes_out_the_supplement_table():
    # The bench recipes write the supplement's ViT-B table out as shared keys.
    recipe = load_recipe(RECIPES / "bench" / "store3d-1_10.toml")
    plan = recipe.strategy.plan("backbone")
    assert (plan.layers, plan.ratios) == ([5, 7, 9], [0.33, 0.16, 0.10])


def test_the_readme_recipe_example_validates_beside_the_tiny_recipes():
    readme = (RECIPES.parent / "README.md").read_text(encoding="utf-8")
    example = next(b for b in re.findall(r"```toml\n(.*?)```", readme, re.S) if "[strategy]" in b)
    path = RECIPES / "tiny" / ".readme-example.toml"
    path.write_text(example, encoding="utf-8")
    try:
        recipe = load_recipe(path)
        build_detector(recipe)
    finally:
        path.unlink()
    assert (recipe.strategy.name, recipe.strategy.tkr) == ("random", 0.5)
    assert recipe.strategy.plan("backbone").layers == [2, 3, 4]
