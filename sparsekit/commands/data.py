"""`sparsekit data prepare|export RECIPE`: generate a recipe's data, or write it as nuScenes.

`prepare` generates (or finds in the cache) the train and val splits of the recipe's
`[data]` table and prints what is there; `export --out DIR` also writes them as a nuScenes
v1.0 dataset that `source = "nuscenes"` (or the nuScenes devkit) can read.
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import check_writable, refused_writes_in_one_line
from sparsekit.recipe import load_recipe
from sparsekit.train.config import PROCESS_MAX

DEFAULT_VERSION = "v1.0-mini"
# A table folder's name: one path component, never "", "." or "..".
VERSION = re.compile(r"[A-Za-z0-9._-]+")


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the command's arguments."""
    parser.add_argument("action", choices=["prepare", "export"])
    parser.add_argument("recipe", metavar="RECIPE")
    parser.add_argument("--out", type=Path, help="export: the dataset folder to write")
    parser.add_argument("--version", default=DEFAULT_VERSION, help="export: table folder name")
    parser.add_argument("--split", choices=["train", "val", "all"], default="all")
    parser.add_argument(
        "--workers", type=int, default=0, help="processes generating scenes (0: all CPUs)"
    )
    add_set_option(parser)


def check_export_out(out: Path | None, version: str) -> None:
    """An export goes into a new dataset folder: never over another dataset's tables or
    images (those an interrupted export left, which no tables name, it writes again)."""
    from sparsekit.data.nuscenes_format import INCOMPLETE
    from sparsekit.errors import UserError, check_out_folder

    if out is None:
        raise UserError("export needs --out DIR", key="--out")
    if not VERSION.fullmatch(version) or version in (".", "..", INCOMPLETE):
        raise UserError(
            f"{version!r} is not a table folder name; use a plain name such as v1.0-mini "
            "(letters, digits, '.', '_', '-')",
            key="--version",
        )
    check_out_folder(out)
    check_writable(out)
    tables = out / version
    if tables.exists() and (not tables.is_dir() or any(tables.iterdir())):
        raise UserError(
            f"already holds {version}; give a new --out (or delete it) so that no dataset is "
            "overwritten",
            file=str(tables),
        )
    samples = out / "samples"
    # An export began there and renamed no tables into place (a kill just after that leaves
    # the folder, beside a whole dataset whose images are not to be written over).
    interrupted = (out / INCOMPLETE).is_dir() and not any(
        (p / "scene.json").is_file() for p in out.iterdir() if p.name != INCOMPLETE
    )
    if samples.exists() and (not samples.is_dir() or (any(samples.iterdir()) and not interrupted)):
        # Synthetic scenes are named by split and index, so another export's images carry the
        # names of this one's: writing them would replace the images that dataset's tables name.
        raise UserError(
            "already holds the images of another dataset, which this export would overwrite; "
            "give a new --out",
            file=str(samples),
        )


@refused_writes_in_one_line()
def run(args: argparse.Namespace) -> int:
    """Prepare or export; mistakes surface as UserError to the CLI."""
    from sparsekit.data.loader import load_split
    from sparsekit.data.nuscenes_format import export_nuscenes
    from sparsekit.errors import UserError

    recipe = load_recipe(args.recipe, args.overrides)
    if args.workers < 0:
        raise UserError(f"{args.workers} is negative; use 0 (all CPUs) or more", key="--workers")
    if args.workers > PROCESS_MAX:
        raise UserError(
            f"{args.workers} is too many; use 0 (all CPUs) to {PROCESS_MAX}", key="--workers"
        )
    if args.action == "export":
        check_export_out(args.out, args.version)
    elif args.out is not None or args.version != DEFAULT_VERSION:
        option = "--out" if args.out is not None else "--version"
        raise UserError(
            "belongs to export; prepare writes only the scene cache (drop it, or run "
            "`sparsekit data export`)",
            key=option,
        )
    splits = ["train", "val"] if args.split == "all" else [args.split]
    scenes = []
    for split in splits:
        start = time.perf_counter()
        part = load_split(recipe.data, split, workers=args.workers)
        frames = sum(len(s) for s in part)
        boxes = sum(len(b) for s in part for b in s.boxes)
        print(
            f"{split}: {len(part)} scenes, {frames} frames, {boxes} boxes "
            f"({time.perf_counter() - start:.1f} s)"
        )
        scenes += part
    if args.action == "export":
        folder = export_nuscenes(scenes, args.out, args.version, progress=True)
        print(f"wrote {folder} and {args.out / 'samples'}")
    return 0
