"""`sparsekit demo [--out DIR]`: the demo grid on the embedded synthetic data.

Runs `recipes/grids/demo.toml` (dense, random and store3d fine-tuned from the shipped dense
tiny checkpoint, evaluated, and timed on the benchmark preset), resuming whatever an earlier
demo in the same folder finished, then prints the table and the path of the plot.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import refused_writes_in_one_line
from sparsekit.errors import UserError

DEMO = Path(__file__).resolve().parents[2] / "recipes" / "grids" / "demo.toml"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="default runs/demo")
    parser.add_argument("--grid", type=Path, default=DEMO, help="default recipes/grids/demo.toml")
    add_set_option(parser)


@refused_writes_in_one_line()
def run(args: argparse.Namespace) -> int:
    from sparsekit.commands.grid import publish
    from sparsekit.grid.expand import load_grid
    from sparsekit.grid.runner import GridOptions, holds_grid_output, run_grid
    from sparsekit.recipe.load import file_state

    if file_state(args.grid) == "not found":  # a folder or a FIFO: reading it names which
        raise UserError("demo grid not found; run from a sparsekit checkout", file=str(args.grid))
    resume = args.out.is_dir() and any(args.out.iterdir())
    if resume and not holds_grid_output(args.out):
        # The demo resumes what it finds, unasked: never a folder of other files (a training
        # run's, a project's, the home folder), among which it would write its grid.
        raise UserError(
            "holds no earlier demo's output (grid.toml, results.jsonl, runs/ or pretrain/) to "
            "continue; give a new (or empty) --out, or the folder of the demo to continue",
            file=str(args.out),
        )
    grid = load_grid(args.grid, args.overrides, out=args.out)
    options = GridOptions(args.out, resume, None, None, progress=True)
    # The tables are written while OUT is held, as `sparsekit grid` writes them.
    run_grid(grid, options, then=lambda records: publish(records, args.out, grid.name))
    return 0
