"""`sparsekit relevance RECIPE --out DIR [--split val]`: nuScenes-R labels of a dataset split.

Writes `labels.json` (per sample token, one flag per ground-truth box in order),
`distances.npy` (every agent's corridor distance), `cdf.png` (their CDF with the margin
marked) and `summary.json` (the margin in use, the paper's 10th-percentile choice, and the
relevant agents per frame: mean and max), written last: a folder without it holds a run
interrupted before its end (the others may be of that run or an earlier one). `EPILOG`
(the command's `--help`) describes each file's layout.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sparsekit.atomic import atomic_target, atomic_write_text, remove_stale_temps
from sparsekit.commands.check import add_set_option
from sparsekit.commands.writable import check_writable, refused_writes_in_one_line
from sparsekit.progress import progress_bar
from sparsekit.recipe import load_recipe

# The files written into --out, summary.json last.
FILES = ("labels.json", "distances.npy", "cdf.png", "summary.json")

# Where `--margin` came from, as summary.json's "margin_source" says.
GIVEN, DEFAULT = "--margin", "default (the paper's d_min on nuScenes)"

EPILOG = """\
writes into --out:
  labels.json    {sample token: [relevant, ...]}: one flag per ground-truth box of the
                 sample, in the order of the recipe's data (a sample's boxes as sparsekit
                 loads them: on nuScenes its annotations of the detection classes, in
                 sample_annotation order); samples in scene and frame order.
                 relevant = corridor distance <= the margin (SToRe3D eq. 2).
  distances.npy  float64 (N,) each box's closest corridor distance to the ego in metres,
                 in labels.json's order (sample by sample, box by box); NaN for a box
                 without a corridor (no pose), which is never relevant.
  cdf.png        the empirical CDF of the distances, the margin and the --percentile-th
                 percentile marked.
  summary.json   split, margin (m) and where it came from, the percentile of the
                 distances (the paper's way to choose the margin: 10th, 1.2 m on
                 nuScenes), agents, relevant agents per frame; written last: a folder
                 without it holds a run stopped before its end."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("recipe", metavar="RECIPE")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--split", choices=("train", "val"), default="val")
    parser.add_argument(
        "--margin", type=float, default=None, help="d_min in metres (default 1.2, the paper's)"
    )
    parser.add_argument(
        "--percentile",
        type=float,
        default=10.0,
        help="percentile of the distances that proposes d_min from the data, in [0, 100] "
        "(default 10, the paper's); reported, the labels use --margin",
    )
    add_set_option(parser)


@refused_writes_in_one_line()
def run(args: argparse.Namespace) -> int:
    from sparsekit.data.config import MAX_METRES
    from sparsekit.data.loader import load_split
    from sparsekit.errors import UserError, check_out_folder, check_out_paths
    from sparsekit.eval.relevance import (
        D_MIN,
        check_percentile,
        choose_margin,
        plot_distance_cdf,
        relevant_per_frame,
        relevant_within,
        sample_corridor_distance,
    )

    margin = D_MIN if args.margin is None else args.margin
    if not 0 <= margin <= MAX_METRES:  # beyond, squared distances overflowed
        raise UserError(
            f"{margin} is not a margin; use a finite number of metres >= 0, at most "
            f"{MAX_METRES:,.0f}, e.g. {D_MIN}",
            key="--margin",
        )
    check_percentile(args.percentile, key="--percentile")  # before any work
    recipe = load_recipe(args.recipe, args.overrides)
    check_out_folder(args.out)
    check_writable(args.out)
    check_out_paths(args.out, "relevance", files=FILES)
    scenes = load_split(recipe.data, args.split)
    per_sample: dict[str, np.ndarray] = {}
    for scene in progress_bar(iterable=scenes, desc=f"relevance {args.split}", unit="scene"):
        for f in range(len(scene)):
            per_sample[scene.sample_tokens[f]] = sample_corridor_distance(
                scene.boxes[f], scene.future[f], scene.ego_future[f]
            )
    distances = np.concatenate(list(per_sample.values())) if per_sample else np.zeros(0)
    labels = {t: relevant_within(d, margin) for t, d in per_sample.items()}
    args.out.mkdir(parents=True, exist_ok=True)
    # summary.json, written last, says the files beside it are whole and of its margin: an
    # earlier run's would speak for the files replaced next, should a kill stop this one.
    (args.out / "summary.json").unlink(missing_ok=True)
    atomic_write_text(
        args.out / "labels.json", json.dumps({t: v.tolist() for t, v in labels.items()})
    )
    with atomic_target(args.out / "distances.npy") as tmp, open(tmp, "wb") as stream:
        np.save(stream, distances)
    proposed = choose_margin(distances, args.percentile) if np.isfinite(distances).any() else None
    title = f"{args.split} split: {len(per_sample)} frames, {distances.size} agents"
    plot_distance_cdf(distances, args.out / "cdf.png", margin, args.percentile, title=title)
    counts = relevant_per_frame(list(labels.values()))
    summary = {
        "split": args.split,
        "units": "metres",
        "margin": margin,
        "margin_source": DEFAULT if args.margin is None else GIVEN,
        "rule": "relevant = corridor distance <= margin",
        "agents": int(distances.size),
        "agents_without_distance": int(np.count_nonzero(~np.isfinite(distances))),
        "relevant_agents": int(sum(int(np.sum(v)) for v in labels.values())),
        "percentile": args.percentile,
        # Of the finite distances (NaN: no corridor); null when there is none.
        "percentile_distance": proposed,
        f"p{args.percentile:g}_distance": proposed,
        "relevant_per_frame": counts,
    }
    atomic_write_text(args.out / "summary.json", json.dumps(summary, indent=2))
    remove_stale_temps(args.out)  # what an earlier run killed mid-write left beside its files
    print(
        f"{counts['frames']} frames, {distances.size} agents; relevant at d_min = {margin:.2f} m: "
        f"{counts['mean']:.2f} per frame (max {counts['max']}), {100 * counts['share']:.1f}% "
        f"of agents; "
        + (
            "no finite distance to take a percentile of"
            if proposed is None
            else f"the {args.percentile:g}th percentile of distances is {proposed:.2f} m"
        )
    )
    print(f"wrote {args.out}")
    return 0
