"""`sparsekit plugins [--json]`: the registered strategies."""

from __future__ import annotations

import argparse
import json

from sparsekit import registry


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print a JSON array of objects")


def run(args: argparse.Namespace) -> int:
    infos = registry.describe()
    if args.json:
        print(json.dumps([i.as_dict() for i in infos], indent=2))
        return 0
    rows = [("name", "distribution", "module", "summary")]
    rows += [
        (i.entry.name, f"{i.entry.distribution} {i.entry.version}", i.entry.module, i.summary)
        for i in infos
    ]
    widths = [max(len(r[c]) for r in rows) for c in range(3)]
    for r in rows:
        print("  ".join(r[c].ljust(widths[c]) for c in range(3)) + "  " + r[3])
    return 0
