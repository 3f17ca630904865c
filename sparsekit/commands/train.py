"""`sparsekit train RECIPE --out DIR [--resume] [--set k=v]`: train a detector."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import check_writable, refused_writes_in_one_line
from sparsekit.errors import UserError, check_out_folder, check_out_paths
from sparsekit.recipe import load_recipe
from sparsekit.recipe.load import recipe_files
from sparsekit.train.config import RUN_FILES

# What a finished or interrupted run leaves that a fresh start would overwrite.
TRAINED = ("last.pt", "final.pt")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipe", metavar="RECIPE")
    parser.add_argument("--out", required=True, type=Path, help="the run folder")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue exactly from OUT/last.pt (with the recipe OUT/recipe.toml holds)",
    )
    add_set_option(parser)


@refused_writes_in_one_line()
def run(args: argparse.Namespace) -> int:
    from sparsekit.train.loop import train

    recipe = load_recipe(args.recipe, args.overrides)
    check_out(args.out, args.resume)
    check_not_overwritten(Path(args.recipe), args.out, args.resume)
    final = train(recipe, args.out, resume=args.resume)
    if os.environ.get("RANK", "0") == "0":  # under torchrun, once for the run
        print(f"trained {recipe.name} (strategy {recipe.strategy.name}): {final}")
    return 0


def check_out(out: Path, resume: bool) -> None:
    """Refuse a run folder that is a file, that holds a folder where the run writes a file, or
    that holds trained weights without --resume."""
    check_out_folder(out)
    check_writable(out)
    check_out_paths(out, "a run", files=RUN_FILES)
    found = [name for name in TRAINED if (out / name).is_file()]
    if found and not resume:
        raise UserError(
            f"holds a trained run ({', '.join(found)}); add --resume to continue it, or give a "
            "new --out",
            file=str(out),
        )


def check_not_overwritten(recipe: Path, out: Path, resume: bool) -> None:
    """A fresh run writes OUT/recipe.toml, resolved: never over the recipe file it was given
    or a base it chains to (its comments, layout and own base would be lost). A resume may read
    its run's own copy."""
    target = out / "recipe.toml"
    if resume or not target.is_file():
        return
    for i, path in enumerate(recipe_files(recipe)):
        try:
            same = target.samefile(path)
        except OSError:  # the file read a moment ago is gone: nothing of it to keep
            continue
        if same:
            what = "the recipe given" if i == 0 else f"a base of {recipe}"
            raise UserError(
                f"is {what} and also where this run writes its resolved recipe, which would "
                f"replace it; move the recipe out of {out}, or give a new --out",
                file=str(path),
            )
