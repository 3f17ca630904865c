"""The `sparsekit` command line. Each command lives in its own module with `configure` and `run`.

A command module defines `configure(parser: argparse.ArgumentParser) -> None` and
`run(args: argparse.Namespace) -> int`, and is listed once in `COMMANDS`. Modules are imported
only when their command runs, so `sparsekit --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import re
import signal
import sys
import warnings
from typing import NoReturn

from sparsekit.errors import RecipeKeyError, UserError
from sparsekit.malloc import keep_freed_memory

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "plugins": ("sparsekit.commands.plugins", "list registered strategies"),
    "data": ("sparsekit.commands.data", "generate a recipe's data or export it as nuScenes"),
    "check": ("sparsekit.commands.check", "validate recipes and print them resolved"),
    "check-plugin": ("sparsekit.commands.check_plugin", "run the conformance checks on a strategy"),
    "demo": ("sparsekit.commands.demo", "run the demo job on the embedded synthetic data"),
    "train": ("sparsekit.commands.train", "train a detector from a recipe"),
    "eval": ("sparsekit.commands.eval", "evaluate a checkpoint on the validation split"),
    "relevance": ("sparsekit.commands.relevance", "nuScenes-R relevance labels of a split"),
    "bench": ("sparsekit.commands.bench", "latency, FLOPs and keep ratios at batch 1"),
    "metrics": ("sparsekit.commands.metrics", "nuScenes detection metrics of a submission file"),
    "grid": ("sparsekit.commands.grid", "run an ablation grid resumably and tabulate it"),
    "viz": ("sparsekit.commands.viz", "draw kept, stored and reactivated tokens and queries"),
}


# Commands whose long work a rerun with --resume continues.
RESUMABLE = ("train", "grid")


# argparse's refusal of an option whose value it read as another option.
_NO_VALUE = re.compile(r"argument (\S+): expected (?:one|at least one) argument")


class OneLineParser(argparse.ArgumentParser):
    """An `ArgumentParser` whose usage errors are one line, `error: OPTION: what is wrong; see
    --help`, with status 2, like every other user error (argparse prints the usage first).

    Attributes:
        argv: the command line being parsed, where an error quotes the value it is about.
    """

    argv: list[str] = []

    def error(self, message: str) -> NoReturn:
        message = self.option_like_value(message) or message
        message = message.removeprefix("argument ").replace("\n", " ")
        self.exit(2, f"error: {message}; see `{self.prog} --help`\n")

    def option_like_value(self, message: str) -> str | None:
        """For `--shard -1/2` or `--margin -1e3`, which argparse refuses as an option without
        its value (a value starting with `-` reads as an option unless it is a plain negative
        number): the message naming that value and how to give it; None for any other error."""
        match = _NO_VALUE.fullmatch(message)
        if match is None:
            return None
        names = match[1].split("/")
        options = self._option_string_actions
        for option, value in zip(self.argv, self.argv[1:], strict=False):
            named = option in names or (
                option.startswith("--")
                and len(option) > 2
                and any(n.startswith(option) for n in names)
            )
            # Another option of this command after it: the value is missing, as argparse says.
            known = value.partition("=")[0] in options or (
                value.startswith("--") and any(o.startswith(value) for o in options)
            )
            if named and value.startswith("-") and len(value) > 1 and not known:
                return (
                    f"{match[1]}: the value {value!r} starts with '-' and reads as an option; "
                    f"write {names[-1]}={value} to give it as the value"
                )
        return None


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser, with the sub-parser of the command named in `argv` configured."""
    parser = OneLineParser(prog="sparsekit", description=__doc__.splitlines()[0])
    parser.argv = argv
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.argv = argv
        if name in argv:
            importlib.import_module(module).configure(p)
    return parser


def one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    line: str | None = None,
) -> str:
    """A warning as the command line shows it: `warning: <message>`, without source lines."""
    return f"warning: {message}\n"


def recipe_named(args: argparse.Namespace) -> str | None:
    """The recipe file a command was given: RECIPE, the grid, or a run folder's recipe."""
    if getattr(args, "recipe", None) or getattr(args, "grid", None):
        return str(getattr(args, "recipe", None) or args.grid)
    run_dir = getattr(args, "run_dir", None)
    return str(run_dir / "recipe.toml") if run_dir is not None else None


def close_progress_bars() -> None:
    """End the progress bars an interrupt left open, so that the interrupt's line stands on a
    line of its own and is the last one (an open bar is redrawn when it is collected)."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.close()


def interrupted(args: argparse.Namespace) -> str:
    """The line a Ctrl-C prints: what it left and how to go on (checkpoints are written
    atomically, so the last one is whole)."""
    out = getattr(args, "out", None)
    if args.command == "demo" and out:  # it resumes whatever its folder holds
        return f"interrupted; the same command continues where it stopped (--out {out})"
    if args.command not in RESUMABLE or not out or getattr(args, "merge", None):
        return "interrupted"
    if args.command == "train" and not (out / "last.pt").is_file():
        return (
            f"interrupted before the first checkpoint; nothing to resume in {out}: run the "
            "same command again (without --resume) to start over"
        )
    kept = f"; {out / 'last.pt'}, the last checkpoint, is intact" if args.command == "train" else ""
    return f"interrupted{kept}; continue with the same command and --resume (--out {out})"


def main(argv: list[str] | None = None) -> int:
    """Run one command; user errors print one line and exit with status 2."""
    warnings.formatwarning = one_line_warning
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args, extra = parser.parse_known_args(argv)
    if extra:  # named against the command's own help, which lists what it takes
        prog = f"sparsekit {args.command}" if args.command else "sparsekit"
        parser.exit(2, f"error: unrecognized arguments: {' '.join(extra)}; see `{prog} --help`\n")
    if args.command is None:
        parser.print_help()
        return 2
    keep_freed_memory()  # a tenth of a forward's time went to page faults (sparsekit.malloc)
    try:
        code = importlib.import_module(COMMANDS[args.command][0]).run(args)
    except UserError as err:
        if isinstance(err, RecipeKeyError) and err.file is None:
            err.file = recipe_named(args)
        print(f"error: {err.line()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        close_progress_bars()
        print(interrupted(args), file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader (e.g. `head`) went away; that is not an error of ours.
        sys.stderr.close()
        return 0
    return int(code or 0)


def entry() -> NoReturn:
    """The `sparsekit` console script and `python -m sparsekit`: `main`, then exit. Once the
    command has finished, a Ctrl-C is ignored: arriving while the interpreter shuts down (its
    exit handlers join worker processes and threads), it would print a traceback and no line."""
    code = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    entry()
