"""`sparsekit eval RECIPE --checkpoint CKPT --out DIR [--set k=v]`: metrics on the val split."""

from __future__ import annotations

import argparse
from pathlib import Path

from sparsekit.atomic import remove_stale_temps
from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import check_writable, refused_writes_in_one_line
from sparsekit.errors import check_out_folder, check_out_paths
from sparsekit.recipe import load_recipe
from sparsekit.train.config import EVAL_FILES


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipe", metavar="RECIPE")
    parser.add_argument("--checkpoint", required=True, type=Path, help="weights to evaluate")
    parser.add_argument("--out", required=True, type=Path, help="folder for eval.json")
    add_set_option(parser)


@refused_writes_in_one_line()
def run(args: argparse.Namespace) -> int:
    from sparsekit.train.evaluate import evaluate

    recipe = load_recipe(args.recipe, args.overrides)
    check_out_folder(args.out)
    check_writable(args.out)
    check_out_paths(args.out, "the evaluation", files=EVAL_FILES)
    summary = evaluate(recipe, args.checkpoint, args.out)
    remove_stale_temps(args.out)  # what an earlier eval killed mid-write left beside its files
    print(" ".join(f"{k} {summary[k]:.4f}" for k in ("mAP", "NDS", "mAP_RA", "NDS_RA", "NDS_RM")))
    kept = [f"mkr {summary['mkr']:.3f}", f"query_keep {summary['query_keep']:.3f}"]
    if summary["token_recall"] is not None:
        kept.insert(1, f"token_recall {summary['token_recall']:.3f}")
    print(" ".join(kept))
    print(f"wrote {args.out / 'eval.json'}")
    return 0
