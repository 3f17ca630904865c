"""`sparsekit metrics --gt GT.json --pred PRED.json [--json] [--nuscenes-r]`.

Prints mAP, the five TP errors, NDS and a per-class table, or with `--json` one JSON object
(NaN, for TP errors a class does not have, written as null). Boxes the official evaluation
skips are reported as `warning:` lines on stderr. `--nuscenes-r` adds the relevant-area and
relevant-motion metrics (the ground truth then needs ego positions and `relevant` flags).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings

from sparsekit.errors import UserError
from sparsekit.eval.detection import TP_METRICS, TP_SUMMARY_NAMES, evaluate
from sparsekit.eval.nuscenes_r import RelevantArea, evaluate_all

R_NAMES = ("mAP_RA", "NDS_RA", "mAP_RM", "NDS_RM")


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the command's arguments."""
    parser.add_argument(
        "--gt",
        required=True,
        metavar="GT.json",
        help="ground truth in the submission format, with num_pts per box",
    )
    parser.add_argument(
        "--pred", required=True, metavar="PRED.json", help="a nuScenes detection submission"
    )
    parser.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    parser.add_argument(
        "--nuscenes-r",
        action="store_true",
        help="also the nuScenes-R metrics mAP_RA, NDS_RA, mAP_RM, NDS_RM",
    )
    parser.add_argument(
        "--ra-radius",
        type=float,
        metavar="M",
        help=f"with --nuscenes-r: radius of the relevant area around the ego (default "
        f"{RelevantArea().radius} m)",
    )


def run(args: argparse.Namespace) -> int:
    """Evaluate and print; input mistakes surface as `UserError` to the CLI."""
    radius = RelevantArea().radius if args.ra_radius is None else args.ra_radius
    if not 0 < radius < math.inf:
        raise UserError(
            f"{radius} is not a radius; use a positive, finite number of metres, e.g. 20",
            key="--ra-radius",
        )
    if args.ra_radius is not None and not args.nuscenes_r:
        # Only the nuScenes-R metrics have a relevant area: the radius would change nothing.
        raise UserError(
            f"{args.ra_radius:g} applies only to the nuScenes-R metrics; add --nuscenes-r or "
            "drop --ra-radius",
            key="--ra-radius",
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if args.nuscenes_r:
            everything = evaluate_all(args.gt, args.pred, area=RelevantArea(radius))
            metrics = everything["standard"] | {k: everything[k] for k in R_NAMES}
        else:
            metrics = evaluate(args.gt, args.pred)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    if args.json:
        print(json.dumps(_nan_to_none(metrics), indent=2))
    else:
        print(format_metrics(metrics))
    return 0


def format_metrics(metrics: dict) -> str:
    """The summary and per-class table, laid out like the devkit's printout."""
    lines = [f"mAP: {metrics['mAP']:.4f}"]
    lines += [f"{TP_SUMMARY_NAMES[m]}: {metrics[TP_SUMMARY_NAMES[m]]:.4f}" for m in TP_METRICS]
    lines.append(f"NDS: {metrics['NDS']:.4f}")
    lines += [f"{name}: {metrics[name]:.4f}" for name in R_NAMES if name in metrics]
    lines += [
        "",
        "Per-class results:",
        f"{'Object Class':<22}{'AP':>7}{'ATE':>7}{'ASE':>7}{'AOE':>7}{'AVE':>7}{'AAE':>7}",
    ]
    for name, ap in metrics["mean_dist_aps"].items():
        errors = metrics["label_tp_errors"][name]
        cells = "".join(
            f"{errors[m]:>7.3f}"
            for m in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
        )
        lines.append(f"{name:<22}{ap:>7.3f}{cells}")
    return "\n".join(lines)


def _nan_to_none(value):
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
