"""Recipes: validated TOML that composes a strategy, a detector, data and training."""

from sparsekit.recipe.schema import Recipe, atomic_write_text, load_recipe

__all__ = ["Recipe", "atomic_write_text", "load_recipe"]
