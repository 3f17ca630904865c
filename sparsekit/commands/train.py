"""`sparsekit train RECIPE --out DIR [--resume] [--set k=v]`: train a detector."""

from __future__ import annotations

import argparse
from pathlib import Path

from sparsekit.commands.check import add_set_option
from sparsekit.recipe import load_recipe


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipe", metavar="RECIPE")
    parser.add_argument("--out", required=True, type=Path, help="the run folder")
    parser.add_argument("--resume", action="store_true", help="continue exactly from OUT/last.pt")
    add_set_option(parser)


def run(args: argparse.Namespace) -> int:
    from sparsekit.train.loop import train

    recipe = load_recipe(args.recipe, args.overrides)
    final = train(recipe, args.out, resume=args.resume)
    print(f"trained {recipe.name}: {final}")
    return 0
