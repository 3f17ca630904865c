"""`sparsekit bench RECIPE... [--json] [--sweep tokens|queries]`: latency, FLOPs, keep ratios."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from sparsekit.atomic import remove_stale_temps
from sparsekit.bench.measure import ROUNDS_MAX
from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import check_writable
from sparsekit.device import check_device
from sparsekit.errors import UserError, check_below_folder
from sparsekit.recipe import Recipe, load_recipe
from sparsekit.recipe.load import flatten
from sparsekit.train.config import PROCESS_MAX


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipes", nargs="+", metavar="RECIPE")
    parser.add_argument("--json", action="store_true", help="one JSON object per recipe per line")
    parser.add_argument("--repeats", type=int, default=10, help="timed rounds (default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed rounds first (default 2)")
    parser.add_argument(
        "--threads", type=int, default=0, help="torch threads (default: torch's choice, reported)"
    )
    parser.add_argument("--checkpoint", type=Path, help="weights to load (default: random)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument(
        "--sweep",
        choices=("tokens", "queries"),
        help="vary one axis (100%%, 50%%, 10%%) on the first recipe",
    )
    parser.add_argument("--plot", type=Path, help="with --sweep: where to write the figure")
    add_set_option(parser)


def run(args: argparse.Namespace) -> int:
    from sparsekit.bench.measure import measure
    from sparsekit.bench.sweep import sensitivity_rows, sweep_recipes, write_sweep_plot

    check_options(args)
    check_device(args.device, key="--device")
    recipes = [load_recipe(p, args.overrides) for p in args.recipes]
    for line in detector_differences(recipes):
        print(f"warning: {line}", file=sys.stderr)
    if args.sweep:
        if recipes[0].strategy.name != "dense":
            print(
                f"warning: {recipes[0].source or recipes[0].name}: --sweep thins the {args.sweep} "
                f"of this recipe's detector at random; its strategy "
                f"{recipes[0].strategy.name!r} is not used",
                file=sys.stderr,
            )
        recipes = sweep_recipes(recipes[0], args.sweep)
    rows = measure(
        recipes,
        repeats=args.repeats,
        warmup=args.warmup,
        checkpoint=args.checkpoint,
        device=args.device,
        progress=True,  # on stderr: --json's lines on stdout stay clean
        threads=args.threads,  # set while measuring, restored after
    )
    if args.json:
        for row in rows:
            print(json.dumps(row))
    else:
        print_table(rows)
    if args.sweep:
        # With --json, stdout holds the JSON lines alone: what is said beside them goes to stderr.
        # The plot first: a plot that cannot be written is then the one line a failure prints.
        said = sys.stderr if args.json else sys.stdout
        plot = sweep_plot(args)
        remove_stale_temps(plot.parent, name=plot.name)  # of a sweep killed while drawing it
        try:
            write_sweep_plot(rows, args.sweep, plot)
        except OSError as err:
            raise UserError(f"cannot write the plot ({err})", file=str(plot)) from None
        for line in [*sensitivity_rows(rows, args.sweep), f"plot: {plot}"]:
            print(line, file=said)
    return 0


def detector_differences(recipes: list[Recipe]) -> list[str]:
    """A line for each recipe whose `[model]` differs from the first's: its speed-up would
    compare two detectors, not two strategies on one (a tiny recipe beside a bench one)."""
    first = flatten({"model": asdict(recipes[0].model)})
    lines = []
    for recipe in recipes[1:]:
        table = flatten({"model": asdict(recipe.model)})
        keys = sorted(k for k in first.keys() | table.keys() if first.get(k) != table.get(k))
        if keys:
            shown = ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")
            lines.append(
                f"{recipe.source or recipe.name}: [model] differs from the first recipe's "
                f"({shown}); its speed-up compares two detectors, not two strategies on one"
            )
    return lines


def check_options(args: argparse.Namespace) -> None:
    """The counts and the plot path, before any recipe is loaded or timed."""
    if args.repeats < 1:
        raise UserError(f"{args.repeats} is below 1; use 1 or more timed rounds", key="--repeats")
    if args.warmup < 0:
        raise UserError(f"{args.warmup} is negative; use 0 or more untimed rounds", key="--warmup")
    for option, rounds in (("--repeats", args.repeats), ("--warmup", args.warmup)):
        if rounds > ROUNDS_MAX:
            raise UserError(f"{rounds} rounds are too many; use at most {ROUNDS_MAX}", key=option)
    if not 0 <= args.threads <= PROCESS_MAX:
        raise UserError(
            f"{args.threads} is outside [0, {PROCESS_MAX}]; use 0 (torch's choice) or a thread "
            "count",
            key="--threads",
        )
    if args.sweep and len(args.recipes) > 1:
        raise UserError(
            f"sweeps one recipe, and {len(args.recipes)} were given ({', '.join(args.recipes)}); "
            "give one RECIPE with --sweep, or drop --sweep to compare the recipes",
            key="--sweep",
        )
    if args.plot is not None or args.sweep:
        check_plot(sweep_plot(args), args.sweep)


def sweep_plot(args: argparse.Namespace) -> Path:
    """Where `--sweep` draws its figure: `--plot`, else `sweep-AXIS.png` here."""
    return args.plot if args.plot is not None else Path(f"sweep-{args.sweep}.png")


def check_plot(plot: Path, sweep: str | None) -> None:
    """`--plot` comes with `--sweep` and names a file of a format matplotlib writes."""
    from matplotlib.backend_bases import FigureCanvasBase

    if sweep is None:
        raise UserError(
            "is drawn only with --sweep tokens|queries; add --sweep or drop --plot", key="--plot"
        )
    formats = sorted(FigureCanvasBase.get_supported_filetypes())
    if plot.suffix.lstrip(".").lower() not in formats:
        raise UserError(
            f"{str(plot)!r} is not a picture file; end it in one of .{', .'.join(formats)}, "
            "e.g. sweep.png",
            key="--plot",
        )
    if plot.is_dir():
        raise UserError("is a folder; give a file such as sweep.png", file=str(plot))
    check_below_folder(plot, "a --plot file")
    check_writable(plot.parent, "--plot a file in a folder")
    check_plot_format(plot)


def check_plot_format(plot: Path) -> None:
    """`.pgf` is written by running LaTeX (`pgf.texsystem`, xelatex by default): without it,
    the sweep would find out only once it had been timed, in a traceback."""
    import shutil

    from matplotlib import rcParams

    tex = rcParams["pgf.texsystem"]
    if plot.suffix.lower() == ".pgf" and shutil.which(tex) is None:
        raise UserError(
            f"{str(plot)!r}: a .pgf figure needs {tex}, which this machine lacks; install it or "
            "end the file in .png, .pdf or .svg",
            key="--plot",
        )


def print_table(rows: list[dict]) -> None:
    """A readable table against the first recipe: wall-clock and FLOP speed-ups, their ratio
    (1.0: the sparsity computed is the sparsity obtained) and the strategy's own cost (time in
    its site hooks: scoring, routing, buffers) as a share of the first recipe's latency."""
    base = rows[0]["latency_ms"]["total"]
    base_flops = rows[0]["gflops"]["total"]
    # As wide as the longest name: cut to 28, a sweep's `...-tokens-100%` read `...-tokens-10`.
    width = max(28, *(len(r["name"]) for r in rows))
    head = (
        f"{'recipe':<{width}} {'strategy':<10} {'tkr':>5} {'mkr':>5} {'qkeep':>5} "
        f"{'backbone':>9} {'decoder':>8} {'total ms':>9} {'speed-up':>8} {'GFLOPs':>8} "
        f"{'FLOP x':>7} {'wall/FLOP':>9} {'hooks %':>7} {'buffer MB':>9} {'peak MB':>8}"
    )
    print(head)
    for r in rows:
        lat = r["latency_ms"]
        speed, flop_speed = base / lat["total"], base_flops / r["gflops"]["total"]
        print(
            f"{r['name']:<{width}} {r['strategy']:<10} {r['tkr']:>5.2f} {r['mkr']:>5.2f} "
            f"{r['query_keep']:>5.2f} {lat['backbone']:>9.1f} {lat['decoder']:>8.1f} "
            f"{lat['total']:>9.1f} {speed:>7.2f}x {r['gflops']['total']:>8.1f} "
            f"{flop_speed:>6.2f}x {speed / flop_speed:>9.2f} {lat['strategy'] / base:>7.1%} "
            f"{r['buffer_bytes'] / 1e6:>9.2f} {r['peak_mem_bytes'] / 1e6:>8.1f}"
        )
    repeats, threads = rows[0]["repeats"], rows[0]["threads"]
    print(
        f"{repeats} interleaved repeat{'s' * (repeats != 1)}, medians; {threads} "
        f"thread{'s' * (threads != 1)}; device {rows[0]['device']}"
    )
