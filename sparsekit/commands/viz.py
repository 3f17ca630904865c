"""`sparsekit viz RUN_DIR --sample N --out DIR`: pictures of what a run keeps, stores and
reactivates, like SToRe3D's Figure 1."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from sparsekit.atomic import remove_stale_temps
from sparsekit.commands.writable import check_writable
from sparsekit.errors import UserError, check_out_folder

# An upscaled view wider than this is a mistake (a page holds six of them, in memory at once).
MAX_VIEW_WIDTH = 4096

# The pictures' names (`sparsekit.viz.figures`): a backbone stage's page, or the BEV.
PAGE = re.compile(r"^tokens_stage\d+_backbone\.\d+\.png$")
BEV = "bev.png"


def check_picture_paths(out: Path) -> None:
    """No folder stands where a picture goes: refused before any work, as the pictures are
    written one by one and a folder met midway would leave some of them written."""
    if not out.is_dir():
        return
    for path in sorted(out.iterdir()):
        if (PAGE.match(path.name) or path.name == BEV) and path.is_dir():
            raise UserError(
                "is a folder where viz writes a picture; move it away, or give a new --out",
                file=str(path),
            )


def remove_earlier_pages(out: Path, written: list[Path]) -> list[Path]:
    """Delete the stage pages of an earlier viz in `out` that this one did not write (a run
    with other stages): left beside the new ones, they would read as this sample's."""
    keep = {p.name for p in written}
    stale = [p for p in sorted(out.iterdir()) if PAGE.match(p.name) and p.name not in keep]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="a `sparsekit train` folder")
    parser.add_argument(
        "--sample", required=True, type=int, help="position in the validation split (0-based)"
    )
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="folder for the PNGs (an earlier viz's pages there are replaced)",
    )
    parser.add_argument(
        "--score", type=float, default=0.3, help="draw predicted boxes at or above this score"
    )
    parser.add_argument(
        "--scale", type=int, default=0, help="integer upscaling of camera images (0: automatic)"
    )


def run(args: argparse.Namespace) -> int:
    from sparsekit.viz.capture import open_run, record_sample
    from sparsekit.viz.figures import write_figures

    if args.scale < 0:
        raise UserError(
            f"{args.scale} is negative; use 0 (automatic) or a factor >= 1", key="--scale"
        )
    if args.sample < 0:  # the split's size is known once its scenes are loaded; no size is < 0
        raise UserError(
            f"{args.sample} is negative; use a position in the validation split, 0 or more",
            key="--sample",
        )
    if not 0 <= args.score <= 1:
        raise UserError(f"{args.score} is not a score; use one in [0, 1], e.g. 0.3", key="--score")
    check_out_folder(args.out)
    check_writable(args.out)
    check_picture_paths(args.out)
    recipe, checkpoint = open_run(args.run_dir)
    width = recipe.model.image_size[1]
    if args.scale * width > MAX_VIEW_WIDTH:
        raise UserError(
            f"{args.scale} makes the {width}-pixel views {args.scale * width} pixels wide; use 0 "
            f"(automatic) or at most {max(1, MAX_VIEW_WIDTH // width)}",
            key="--scale",
        )
    sample = record_sample(recipe, checkpoint, args.sample)
    try:
        paths = write_figures(sample, args.out, score=args.score, scale=args.scale)
    except OSError as err:
        raise UserError(f"cannot write the pictures ({err})", file=str(args.out)) from None
    for path in paths:
        # What an earlier viz killed mid-write left of this picture; only its own temporary
        # files, as --out may be a run folder whose training is writing a checkpoint.
        remove_stale_temps(args.out, path.name)
        print(f"wrote {path}")
    for path in remove_earlier_pages(args.out, paths):
        print(f"removed {path} (an earlier viz's page)")
    return 0
