"""`sparsekit demo`: the main job on the embedded synthetic data."""

from __future__ import annotations

import argparse

import torch

from sparsekit import registry
from sparsekit.testing.conformance import SPEC, run_pass


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--strategy", default="random", help="a registered strategy")
    parser.add_argument("--tkr", type=float, default=0.5, help="total keep ratio")


def run(args: argparse.Namespace) -> int:
    cls = registry.get(args.strategy)
    config = cls.config_class(name=args.strategy, tkr=args.tkr)
    config.validate()
    torch.manual_seed(0)
    strategy = cls(config, SPEC)
    result = run_pass(strategy, training=False, identity=False)
    print(
        f"strategy {args.strategy} at tkr {args.tkr} on a synthetic stream "
        f"({SPEC.views} views, {SPEC.grid[0]}x{SPEC.grid[1]} tokens, {SPEC.num_queries} queries)"
    )
    for site, count in result.counts.items():
        kind = site.split(".")[0]
        print(f"  {site:<12} kept {count:>4} / {result.totals[kind]}")
    for kind in ("backbone", "decoder"):
        print(f"  mean keep ratio {kind}: {result.state.mean_fraction(kind):.3f}")
    return 0
