"""`sparsekit check RECIPE... [--set key=value]`: validate recipes and print them resolved."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from sparsekit.data.nuscenes_tables import check_table_folder
from sparsekit.errors import UserError
from sparsekit.recipe import load_recipe
from sparsekit.train.build import check_builds
from sparsekit.train.config import CHECKPOINT_KEYS
from sparsekit.train.loop import missing_teacher, warmup_outlasts_training


def add_set_option(parser: argparse.ArgumentParser) -> None:
    """The `--set key.path=value` option every recipe command takes."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a recipe key (repeatable)",
    )


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipes", nargs="+", metavar="RECIPE")
    add_set_option(parser)


def run(args: argparse.Namespace) -> int:
    for path in args.recipes:
        recipe = load_recipe(path, args.overrides)
        detector = check_builds(recipe)
        # A warning: the recipe may be meant for eval or bench, which need no teacher.
        missing = missing_teacher(recipe, detector.strategy.wants_teacher)
        if missing is not None:
            warnings.warn(f"{missing.line()} (before train refuses it)", stacklevel=1)
        if recipe.data.source == "nuscenes":
            # The folder only: reading every table of v1.0-trainval takes minutes. A warning:
            # the recipe is valid, and may be checked where its data is not (yet).
            try:
                check_table_folder(Path(recipe.data.nuscenes_root), recipe.data.nuscenes_version)
            except UserError as err:
                warnings.warn(f"{err.line()} (before train or eval read it)", stacklevel=1)
        for key in CHECKPOINT_KEYS:
            # A warning too: the weights may be made later (a grid's pre-training, say).
            value = getattr(recipe.train, key)
            weights = recipe.resolve_path(value) if value else None
            if weights is not None and not weights.is_file():
                missing = UserError(
                    f"{weights} is no file (before train reads it); give the path of a "
                    "checkpoint, relative to the recipe that sets it, or absolute",
                    file=recipe.source,
                    key=f"train.{key}",
                )
                warnings.warn(missing.line(), stacklevel=1)
        if (short := warmup_outlasts_training(recipe)) is not None:
            warnings.warn(short, stacklevel=1)
        if len(args.recipes) > 1:
            print(f"# {path}")
        print(recipe.to_toml())
    return 0
