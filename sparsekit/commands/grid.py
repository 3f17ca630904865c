"""`sparsekit grid GRID --out DIR [--resume] [--list] [--shard I/N]` and
`sparsekit grid --merge DIR... --out DIR`: run an ablation grid resumably and tabulate it."""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from sparsekit.atomic import remove_stale_temps
from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import check_writable, refused_writes_in_one_line
from sparsekit.errors import UserError
from sparsekit.train.config import PROCESS_MAX


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("grid", nargs="?", metavar="GRID", help="the grid TOML file")
    parser.add_argument("--out", type=Path, help="the output folder")
    parser.add_argument("--resume", action="store_true", help="continue a grid in OUT")
    parser.add_argument("--list", action="store_true", help="print the runs, run nothing")
    parser.add_argument("--shard", metavar="I/N", help="run every N-th run, starting at I")
    parser.add_argument(
        "--nproc", type=int, help="train each run under torchrun with this many processes"
    )
    parser.add_argument(
        "--merge", nargs="+", type=Path, metavar="DIR", help="combine shard outputs into OUT"
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no grid, evaluation or bench progress bars (training keeps its own)",
    )
    add_set_option(parser)


@refused_writes_in_one_line()
def run(args: argparse.Namespace) -> int:
    from sparsekit.grid.expand import load_grid
    from sparsekit.grid.shard import check_shard, parse_shard

    if args.merge:
        if args.grid:
            raise UserError("give GRID or --merge DIR..., not both", file="--merge")
        check_merge_options(args)
        return merge(args.merge, _need_out(args))
    if not args.grid:
        raise UserError("name a grid file, or --merge shard outputs", file="GRID")
    # `is not None`: an empty --shard (an unset "$SHARD") is refused, not read as no shard.
    shard = parse_shard(args.shard) if args.shard is not None else None
    if args.nproc is not None and not 1 <= args.nproc <= PROCESS_MAX:
        raise UserError(
            f"{args.nproc} is outside [1, {PROCESS_MAX}]; use 1 or more", file="--nproc"
        )
    grid = load_grid(args.grid, args.overrides, out=args.out)
    check_shard(grid.runs, shard)
    if args.list:
        print(listing(grid, shard, args.out))
        return 0
    from sparsekit.grid.runner import GridOptions, run_grid

    out = _need_out(args)
    options = GridOptions(out, args.resume, shard, args.nproc, progress=not args.quiet)
    # The tables are written while OUT is still held: another grid's sweep would remove them.
    run_grid(grid, options, then=lambda records: publish(records, out, grid.name))
    return 0


def check_merge_options(args: argparse.Namespace) -> None:
    """`--merge` only combines finished runs: the options that select, list or run runs of a
    grid would be ignored, and --list would write the merged output it promises not to."""
    given = [
        ("--list", args.list),
        ("--shard", args.shard is not None),
        ("--nproc", args.nproc is not None),
        ("--set", bool(args.overrides)),
    ]
    for option, present in given:
        if present:
            raise UserError(
                "does not apply to --merge, which combines the finished runs of shard outputs "
                f"as they are; drop {option}, or run `sparsekit grid GRID {option} ...`",
                key=option,
            )


def _need_out(args: argparse.Namespace) -> Path:
    if args.out is None:
        raise UserError("required; give the output folder, e.g. --out runs/abl1", file="--out")
    check_writable(args.out)
    return args.out


def listing(grid: Any, shard: tuple[int, int] | None, out: Path | None) -> str:
    """The runs a grid (shard) expands to: id, row, seed, the row's overrides; with `out`,
    whether each is finished there."""
    from sparsekit.grid.results import RESULTS
    from sparsekit.grid.runner import finished_runs
    from sparsekit.grid.shard import shard_runs

    runs = shard_runs(grid.runs, shard)
    # A line of another grid, or of a run since changed, is no finished run of this one:
    # refused as --resume refuses it, rather than listed as done.
    done = set(finished_runs(grid.name, runs, out / RESULTS)) if out else None
    if grid.pretrain_checkpoint is not None:
        source = f"pre-trained checkpoint {grid.pretrain_checkpoint}"
    else:
        source = f"pre-training {grid.pretrain_recipe.source} into DIR/pretrain/"
    rows, seeds = len({r.row for r in grid.runs}), len(grid.spec.seeds)
    count = f"{len(runs)} runs"
    if shard is not None:
        count = f"shard {shard[0]}/{shard[1]}, {len(runs)} of {len(grid.runs)} runs"
    shape = f"{rows} row{'s' * (rows != 1)} x {seeds} seed{'s' * (seeds != 1)}"
    lines = [f"grid {grid.name}: {count} ({shape}); from {source}"]
    width = max(len(r.id) for r in runs)
    row_width = max(len(r.row) for r in runs)
    # What each run trains, resolved (a row's recipe file may set it): strategy and TKR.
    trains = [f"{r.recipe.strategy.name} {r.recipe.strategy.tkr:g}" for r in runs]
    trains_width = max(len("strategy tkr"), *map(len, trains))
    status = "status  " if done is not None else ""
    lines.append(
        f"{'run':<{width}}  {'row':<{row_width}}  seed  {'strategy tkr':<{trains_width}}  "
        f"{status}overrides"
    )
    for r, what in zip(runs, trains, strict=True):
        mark = f"{'done' if r.id in done else 'todo':<8}" if done is not None else ""
        changes = " ".join(r.overrides) or "(the grid's recipe)"
        lines.append(
            f"{r.id:<{width}}  {r.row:<{row_width}}  {r.seed:<4}  {what:<{trains_width}}  "
            f"{mark}{changes}"
        )
    return "\n".join(lines)


def merge(folders: list[Path], out: Path) -> int:
    """Combine results of shard outputs (deduplicated by run id) and write the tables."""
    from sparsekit.grid.results import RESULTS, write_results
    from sparsekit.grid.runner import check_out
    from sparsekit.train.lock import hold_folder

    check_out(out, resume=True)  # merging adds to what OUT holds; it must be a folder
    with ExitStack() as held:
        if out.is_dir():  # before its results are read: a grid running there appends to them
            held.enter_context(hold_folder(out, "a grid or merge"))
        records, had = merged(folders, out)
        out.mkdir(parents=True, exist_ok=True)
        held.enter_context(hold_folder(out, "a grid or merge"))
        remove_stale_temps(out)  # of an earlier merge killed while writing there
        write_results(out / RESULTS, records)
        grid = next((str(r["grid"]) for r in records if r.get("grid")), out.name)
        print(
            f"merged {len(records)} runs from {len(folders)} folders"
            f"{' and the runs it held' if had else ''} into {out / RESULTS}",
            file=sys.stderr,
        )
        publish(records, out, grid)
    return 0


def merged(folders: list[Path], out: Path) -> tuple[list[dict[str, Any]], bool]:
    """The records of the shard outputs `folders` and of OUT's own results, one per run, and
    whether OUT held results of its own (not one of the `folders`) that are among them."""
    from sparsekit.grid.results import RESULTS, merge_results, read_results

    sources = []
    for folder in folders:
        path = folder / RESULTS
        if not path.is_file():
            what = "is no file" if path.exists() else "is missing"
            raise UserError(
                f"{RESULTS} {what}; give output folders of `sparsekit grid`", file=str(folder)
            )
        sources.append((str(folder), read_results(path)))
    own = out / RESULTS
    had = own.is_file() and out.resolve() not in {f.resolve() for f in folders}
    if had:
        sources.append((str(out), read_results(own)))
    return merge_results(sources), had


def publish(records: list[dict[str, Any]], out: Path, title: str) -> None:
    """Write results.csv, results.md and frontier.png; print the table and the paths."""
    from sparsekit.grid.frontier import write_frontier
    from sparsekit.grid.report import write_tables

    if not records:
        print(f"no finished runs in {out}", file=sys.stderr)
        return
    csv_path, md_path = write_tables(records, out, title)
    plot = write_frontier(records, out / "frontier.png")
    print(md_path.read_text(encoding="utf-8"))
    print(f"table: {md_path}\ncsv: {csv_path}")
    if plot is not None:
        print(f"plot: {plot}")
