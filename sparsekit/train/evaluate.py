"""`sparsekit eval`: a checkpoint on the validation split, scored with nuScenes and nuScenes-R."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sparsekit.atomic import atomic_write_text
from sparsekit.data.ground_truth import bike_racks, with_devkit_velocities
from sparsekit.data.loader import load_split, val_loader
from sparsekit.device import process_device, to_device
from sparsekit.eval.export import gt_boxes, write_gt, write_submission
from sparsekit.eval.nuscenes_r import evaluate_all
from sparsekit.eval.relevance import sample_relevance
from sparsekit.model.detector import Detector
from sparsekit.progress import progress_bar
from sparsekit.recipe import Recipe
from sparsekit.sparsity import SparsityState
from sparsekit.sparsity.site import SiteKind
from sparsekit.train.build import build_detector, load_weights


def object_tokens(model: Detector, batch: dict[str, Any]) -> torch.Tensor:
    """`[B * V, N]` True at the token under each target box's projected centre, in every view
    that sees it: the cells the centre head learns to fire at (`Detector.centre_targets`)."""
    return model.centre_targets(batch).centre.flatten(0, 1)


class TokenRecall:
    """How many object tokens (`object_tokens`) each backbone site's block processed, summed
    over frames: a strategy that favours objects keeps more of them than of all tokens."""

    def __init__(self) -> None:
        self.counts: dict[str, list[int]] = {}

    def add(self, state: SparsityState, marked: torch.Tensor) -> None:
        for site, (kept, count) in state.kept_of("backbone", marked).items():
            total = self.counts.setdefault(site, [0, 0])
            total[0] += kept
            total[1] += count

    def per_site(self) -> dict[str, float]:
        """Fraction of the object tokens processed, per site (sites that saw none left out)."""
        return {site: kept / count for site, (kept, count) in self.counts.items() if count}

    def mean(self) -> float | None:
        """Mean over sites, as MKR is of all tokens; None when no frame had an object token."""
        values = list(self.per_site().values())
        return float(np.mean(values)) if values else None


class ViewKeep:
    """MKR per camera slot: the mean fraction of each camera's tokens that the backbone's
    blocks processed, over sites and frames (merged representatives, past the layout, count
    for none). Ranked per image every camera keeps alike; ranked over a frame's views jointly
    (store3d's `rank_tokens = "joint"`), a busy view keeps more than an empty one.

    Args:
        views: cameras per sample.
        tokens: tokens of one image's grid.
    """

    def __init__(self, views: int, tokens: int) -> None:
        self.views, self.tokens = views, tokens
        self.sums = np.zeros(views)
        self.count = 0

    def add(self, state: SparsityState, images: int) -> None:
        """The sites of one pass over `images` camera images (batch x views)."""
        # Each camera's tokens marked in turn: `kept_of` reads per-image and joint sites alike.
        kept: dict[str, tuple[int, int]] = {}
        for v in range(self.views):
            marked = torch.zeros(images, self.tokens, dtype=torch.bool)
            marked[v :: self.views] = True
            kept = state.kept_of("backbone", marked)
            self.sums[v] += sum(k / c for k, c in kept.values())
        self.count += len(kept)  # the sites, the same for every camera

    def mean(self) -> list[float]:
        """Per camera slot (the data's camera order); 1.0 each when nothing was recorded."""
        if not self.count:
            return [1.0] * self.views
        return [float(v) for v in self.sums / self.count]


def evaluate(recipe: Recipe, checkpoint: Path, out: Path, progress: bool = True) -> dict[str, Any]:
    """Predict every validation frame in scene order, write the submission and ground-truth
    files and `eval.json` into `out`, and return the metrics.

    Besides the nuScenes and nuScenes-R metrics: `mkr` and `query_keep`, the mean fraction of
    tokens (queries) the blocks processed, and `token_recall`, the same mean over the tokens
    under the target boxes' centres (`token_recall_sites` per site; None without any), and
    `mkr_by_view`, MKR per camera slot (`ViewKeep`).
    """
    if recipe.train.threads:  # as training does: `sparsekit eval` reads the same key
        torch.set_num_threads(recipe.train.threads)
    device = process_device(recipe.train.device, key="train.device", file=recipe.source or None)
    model = build_detector(recipe)
    load_weights(model, checkpoint, trained=True)
    model.eval().to(device)
    model.reset_memory()
    results: dict[str, list[dict]] = {}
    truth: dict[str, list[dict]] = {}
    poses: dict[str, np.ndarray] = {}
    fractions: dict[SiteKind, list[float]] = {"backbone": [], "decoder": []}
    recall = TokenRecall()
    rows, cols = model.spec.grid
    view_keep = ViewKeep(model.cfg.views, rows * cols)
    generator = torch.Generator().manual_seed(recipe.seed)
    start = time.monotonic()
    # The ground truth's velocities as the devkit scores them (the synthetic world's are
    # instantaneous ones): the detector reads no box at inference.
    scenes = [with_devkit_velocities(s) for s in load_split(recipe.data, "val")]
    loader = val_loader(recipe.data, scenes=scenes)
    with torch.inference_mode():
        # Piped, an evaluation under a minute prints no bar: stderr keeps to warnings and errors.
        frames = progress_bar(
            iterable=loader, desc=f"eval {recipe.name}", unit="frame", enabled=progress
        )
        for batch in frames:
            on_device = to_device(batch, device)  # the ground truth is read from `batch`
            output = model(on_device, generator=generator)
            for kind, values in fractions.items():
                values.append(output.state.mean_fraction(kind))
            marked = object_tokens(model, on_device)
            recall.add(output.state, marked)
            view_keep.add(output.state, marked.shape[0])
            predictions = model.predict(output, on_device, recipe.model.max_boxes)
            for i, boxes in enumerate(predictions):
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
    # An earlier eval.json speaks of the files replaced next: a kill before the new one is
    # written leaves none, not one that reads as this evaluation's.
    (out / "eval.json").unlink(missing_ok=True)
    pred_path = write_submission(out / "predictions.json", results)
    gt_path = write_gt(out / "gt.json", truth, poses, bike_racks=bike_racks(scenes))
    metrics = evaluate_all(gt_path, pred_path)
    summary = {key: metrics[key] for key in ("mAP", "NDS", "mAP_RA", "NDS_RA", "mAP_RM", "NDS_RM")}
    summary.update(
        mkr=float(np.mean(fractions["backbone"])),
        mkr_by_view=view_keep.mean(),
        query_keep=float(np.mean(fractions["decoder"])),
        token_recall=recall.mean(),
        token_recall_sites=recall.per_site(),
        frames=len(results),
        seconds=round(seconds, 2),
        checkpoint=str(checkpoint),
        recipe=recipe.name,
        strategy=recipe.strategy.name,
        detail={k: metrics[k] for k in ("standard", "RA", "RM")},
    )
    atomic_write_text(out / "eval.json", json.dumps(summary, indent=2, default=float))
    return summary
