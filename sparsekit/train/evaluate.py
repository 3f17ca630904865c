"""`sparsekit eval`: a checkpoint on the validation split, scored with nuScenes and nuScenes-R."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from sparsekit.data.loader import val_loader
from sparsekit.eval.export import gt_boxes, write_gt, write_submission
from sparsekit.eval.nuscenes_r import evaluate_all
from sparsekit.eval.relevance import sample_relevance
from sparsekit.recipe import Recipe, atomic_write_text
from sparsekit.train.build import build_detector, load_weights


def evaluate(recipe: Recipe, checkpoint: Path, out: Path, progress: bool = True) -> dict[str, Any]:
    """Predict every validation frame in scene order, write the submission and ground-truth
    files and `eval.json` into `out`, and return the metrics."""
    model = build_detector(recipe)
    load_weights(model, checkpoint, trained=True)
    model.eval()
    model.reset_memory()
    results: dict[str, list[dict]] = {}
    truth: dict[str, list[dict]] = {}
    poses: dict[str, np.ndarray] = {}
    fractions = {"backbone": [], "decoder": []}
    generator = torch.Generator().manual_seed(recipe.seed)
    start = time.monotonic()
    loader = val_loader(recipe.data)
    with torch.inference_mode():
        for batch in tqdm(loader, desc=f"eval {recipe.name}", unit="frame", disable=not progress):
            output = model(batch, generator=generator)
            for kind, values in fractions.items():
                values.append(output.state.mean_fraction(kind))
            for i, boxes in enumerate(model.predict(output, batch, recipe.model.max_boxes)):
                token = batch["sample_token"][i]
                pose = batch["ego_pose"][i].numpy()
                gt = batch["boxes"][i].numpy()
                relevant = sample_relevance(
                    gt, batch["future"][i].numpy(), batch["ego_future"][i].numpy()
                )
                results[token] = boxes
                poses[token] = pose
                truth[token] = gt_boxes(
                    token,
                    gt,
                    batch["labels"][i].numpy(),
                    pose,
                    batch["attributes"][i],
                    batch["num_pts"][i].numpy(),
                    relevant,
                )
    seconds = time.monotonic() - start
    out.mkdir(parents=True, exist_ok=True)
    pred_path = write_submission(out / "predictions.json", results)
    gt_path = write_gt(out / "gt.json", truth, poses)
    metrics = evaluate_all(gt_path, pred_path)
    summary = {key: metrics[key] for key in ("mAP", "NDS", "mAP_RA", "NDS_RA", "mAP_RM", "NDS_RM")}
    summary.update(
        mkr=float(np.mean(fractions["backbone"])),
        query_keep=float(np.mean(fractions["decoder"])),
        frames=len(results),
        seconds=round(seconds, 2),
        checkpoint=str(checkpoint),
        recipe=recipe.name,
        detail={k: metrics[k] for k in ("standard", "RA", "RM")},
    )
    atomic_write_text(out / "eval.json", json.dumps(summary, indent=2, default=float))
    return summary
