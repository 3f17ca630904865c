"""Benchmark of the detection metrics: `python -m sparsekit.eval.bench_metrics [--samples N]`.

Builds a seeded val-sized submission (6,000 samples x 300 predictions, 40 ground-truth boxes
per sample, within class range, a third of the predictions near a ground-truth box) and
prints the wall and CPU seconds spent reading and validating the parsed dicts, filtering,
matching and scoring; with `--files`, also those to read them back from JSON files. CPU
seconds are the figure to compare on a shared machine: the work is single-threaded.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval.detection import evaluate


def synthetic_files(samples: int, preds: int, gts: int, seed: int = 0) -> tuple[dict, dict]:
    """A ground-truth file and a submission of the given size, as parsed JSON objects."""
    rng = np.random.default_rng(seed)
    n_gt, n_pred = samples * gts, samples * preds
    ego = rng.uniform(-1000, 1000, (samples, 2))
    gt_label = rng.integers(0, len(DETECTION_CLASSES), n_gt)
    gt_xy = ego.repeat(gts, 0) + rng.uniform(-28, 28, (n_gt, 2))
    near = rng.random(n_pred) < 1 / 3
    pick = rng.integers(0, gts, n_pred) + np.arange(n_pred) // preds * gts
    pred_xy = np.where(
        near[:, None],
        gt_xy[pick] + rng.normal(0, 1, (n_pred, 2)),
        ego.repeat(preds, 0) + rng.uniform(-50, 50, (n_pred, 2)),
    )
    pred_label = np.where(near, gt_label[pick], rng.integers(0, len(DETECTION_CLASSES), n_pred))
    tokens = [f"sample{i:05d}" for i in range(samples)]

    def boxes(xy, label, score):
        size = rng.uniform(0.5, 5, (len(xy), 3)).round(3).tolist()
        yaw = rng.uniform(-np.pi, np.pi, len(xy))
        rot = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1).tolist()
        vel = rng.normal(0, 2, (len(xy), 2)).tolist()
        out = []
        for i, (x, y) in enumerate(xy.tolist()):
            b = {
                "sample_token": "",
                "translation": [x, y, 1.0],
                "size": size[i],
                "rotation": rot[i],
                "velocity": vel[i],
                "detection_name": DETECTION_CLASSES[label[i]],
                "attribute_name": "",
            }
            if score is not None:
                b["detection_score"] = score[i]
            out.append(b)
        return out

    def by_sample(flat, per):
        results = {}
        for s, token in enumerate(tokens):
            chunk = flat[s * per : (s + 1) * per]
            for b in chunk:
                b["sample_token"] = token
            results[token] = chunk
        return results

    gt_boxes = boxes(gt_xy, gt_label, None)
    for b in gt_boxes:
        b["num_pts"] = 10
    pred_boxes = boxes(pred_xy, pred_label, rng.random(n_pred).round(4).tolist())
    poses = {
        t: {"translation": [*ego[i].tolist(), 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
        for i, t in enumerate(tokens)
    }
    gt = {"meta": {}, "results": by_sample(gt_boxes, gts), "ego_poses": poses}
    return gt, {"meta": {"use_camera": True}, "results": by_sample(pred_boxes, preds)}


def main(argv: list[str] | None = None) -> None:
    """Time the metrics on a synthetic submission and print the seconds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=6000)
    parser.add_argument("--preds", type=int, default=300)
    parser.add_argument("--gts", type=int, default=40)
    parser.add_argument("--files", action="store_true", help="also time reading JSON files")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    gt, pred = synthetic_files(args.samples, args.preds, args.gts)
    print(
        f"built {args.samples} samples x {args.preds} predictions "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    warnings.simplefilter("ignore")
    t0, c0 = time.perf_counter(), time.process_time()
    metrics = evaluate(gt, pred)
    print(
        f"evaluate (parsed dicts): {time.perf_counter() - t0:.2f} s wall, "
        f"{time.process_time() - c0:.2f} s CPU; mAP {metrics['mAP']:.4f} NDS {metrics['NDS']:.4f}"
    )
    if args.files:
        with tempfile.TemporaryDirectory() as tmp:
            gt_path, pred_path = Path(tmp, "gt.json"), Path(tmp, "pred.json")
            gt_path.write_text(json.dumps(gt))
            pred_path.write_text(json.dumps(pred))
            del gt, pred
            t0, c0 = time.perf_counter(), time.process_time()
            evaluate(gt_path, pred_path)
            print(
                f"evaluate (JSON files):   {time.perf_counter() - t0:.2f} s wall, "
                f"{time.process_time() - c0:.2f} s CPU"
            )


if __name__ == "__main__":
    main()
