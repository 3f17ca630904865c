"""Recipes: validated TOML that composes a strategy, a detector, data and training."""

from sparsekit.recipe.schema import Recipe, load_recipe

__all__ = ["Recipe", "load_recipe"]
