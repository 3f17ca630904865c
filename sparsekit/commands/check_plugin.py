"""`sparsekit check-plugin NAME`: run the conformance kit on a registered strategy."""

from __future__ import annotations

import argparse
import sys

from sparsekit import registry
from sparsekit.errors import PluginError
from sparsekit.testing import run_checks


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help="a registered strategy (see `sparsekit plugins`)")


def run(args: argparse.Namespace) -> int:
    try:
        results = run_checks(args.name)
    except PluginError as err:  # named as the recipe key; here it is the argument
        named = PluginError(err.message, file=err.file, key="NAME")
        if args.name not in registry.names():
            raise named from None  # not a plugin at all: a usage error (exit 2)
        # A registered plugin that does not load fails its check, as a failing check does.
        print(f"error: {named.line()}", file=sys.stderr)
        return 1
    for r in results:
        mark = "ok  " if r.ok else "FAIL"
        print(f"{mark} {r.check} (tkr {r.tkr})" + (f": {r.message}" if r.message else ""))
    failed = sum(not r.ok for r in results)
    print(f"{args.name}: {len(results) - failed} passed, {failed} failed")
    return 1 if failed else 0
