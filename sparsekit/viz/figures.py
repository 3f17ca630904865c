"""The pictures of one recorded sample, as in SToRe3D's Figure 1.

One PNG per backbone stage (`tokens_stage<k>_<site>.png`): the camera images with each token
tinted kept / stored / reactivated / dropped and the ground-truth boxes projected (relevant
agents in red). One BEV PNG (`bev.png`): a panel per decoder stage with the queries'
reference points by category, ground-truth and predicted boxes, the ego and the relevant
agents.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from sparsekit.atomic import atomic_write_bytes
from sparsekit.data.world import EGO_SIZE
from sparsekit.eval.relevance import sample_relevance
from sparsekit.model.postprocess import top_boxes
from sparsekit.viz.bev import BevPanel, BevScene, write_bev
from sparsekit.viz.cameras import camera_page, camera_view, view_layout, view_name
from sparsekit.viz.capture import RecordedSample
from sparsekit.viz.draw import to_uint8
from sparsekit.viz.record import SiteRecord
from sparsekit.viz.stages import CATEGORY_NAMES, KEPT, REACTIVATED

# Views narrower than this are upscaled (by an integer factor) for legible lines and text.
MIN_VIEW_WIDTH = 600


def auto_scale(width: int) -> int:
    """The integer upscaling that makes a view of `width` pixels at least `MIN_VIEW_WIDTH`."""
    return max(1, math.ceil(MIN_VIEW_WIDTH / width))


def stage_label(sites: list[SiteRecord], starts: list[int], k: int, noun: str) -> str:
    """`blocks 2-4` for stage `k`: the layers from its first site to the next stage's."""
    first = sites[starts[k]].layer
    last = sites[starts[k + 1] - 1].layer if k + 1 < len(starts) else sites[-1].layer
    return f"{noun} {first}" if first == last else f"{noun}s {first}-{last}"


def shares(cats: np.ndarray) -> str:
    """`kept 62% stored 38%`: the categories present and their share of the items."""
    parts = []
    for cat, name in enumerate(CATEGORY_NAMES):
        share = float((cats == cat).mean()) if cats.size else 0.0
        if share > 0:
            parts.append(f"{name} {100 * share:.0f}%")
    return " ".join(parts)


def write_figures(
    sample: RecordedSample, out: Path, score: float = 0.3, scale: int = 0
) -> list[Path]:
    """Write the token pages and the BEV of a recorded sample into `out`; returns the paths.

    Args:
        sample: the recorded sample.
        out: the folder (created if missing).
        score: predicted boxes at or above this score are drawn.
        scale: integer upscaling of the camera images; 0 picks one (`auto_scale`).
    """
    out.mkdir(parents=True, exist_ok=True)
    batch = sample.batch
    gt = batch["boxes"][0].numpy()
    relevant = sample_relevance(gt, batch["future"][0].numpy(), batch["ego_future"][0].numpy())
    strategy = sample.recipe.strategy
    # A dense run's tkr is a value it never applies (every item is kept): not shown.
    kept = "" if strategy.name == "dense" else f", tkr {strategy.tkr:g}"
    heading = (
        f"{sample.recipe.name} ({strategy.name}{kept})"
        f" - sample {sample.index}: {batch['scene'][0]} frame {int(batch['frame'][0])}"
    )
    paths = write_token_pages(sample, out, gt, relevant, heading, scale)
    paths.append(write_query_bev(sample, out / "bev.png", gt, relevant, heading, score))
    return paths


def write_token_pages(
    sample: RecordedSample,
    out: Path,
    gt: np.ndarray,
    relevant: np.ndarray,
    heading: str,
    scale: int = 0,
) -> list[Path]:
    """One camera page per backbone stage; returns the paths written."""
    record, batch = sample.record, sample.batch
    sites = record.of_kind("backbone")
    cats = record.categories("backbone")  # [S, V, N] for the batch's one sample
    starts = record.stage_starts("backbone")
    images = batch["images"][0].numpy()
    intrinsics = batch["intrinsics"][0].numpy()
    extrinsics = batch["extrinsics"][0].numpy()
    views = images.shape[0]
    scale = scale or auto_scale(images.shape[-1])
    layout = view_layout(extrinsics)
    grid = sample.spec.grid
    # The legend lists the categories this run has at any stage, so pages compare at a glance.
    present = sorted({int(c) for c in np.unique(cats[starts])})
    paths = []
    for k, s in enumerate(starts):
        drawn = [
            camera_view(
                to_uint8(images[v]), cats[s, v], grid, intrinsics[v], extrinsics[v], gt,
                relevant, scale, view_name(v, views),
            )
            for v in range(views)
        ]  # fmt: skip
        label = stage_label(sites, starts, k, "block")
        title = f"{heading} - tokens, stage {k + 1}/{len(starts)} ({label}): {shares(cats[s])}"
        path = out / f"tokens_stage{k + 1}_{sites[s].name}.png"
        page = camera_page(drawn, layout, title, present)
        ok, png = cv2.imencode(".png", cv2.cvtColor(page, cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"cannot encode {path}")
        atomic_write_bytes(path, png.tobytes())  # the earlier picture or the new one
        paths.append(path)
    return paths


def write_query_bev(
    sample: RecordedSample,
    path: Path,
    gt: np.ndarray,
    relevant: np.ndarray,
    heading: str,
    score: float = 0.3,
) -> Path:
    """The BEV with one panel per decoder stage; returns its path."""
    record, output = sample.record, sample.output
    sites = record.of_kind("decoder")
    cats = record.categories("decoder")  # [S, 1, Q]
    starts = record.stage_starts("decoder")
    panels = []
    for k, s in enumerate(starts):
        c = cats[s, 0]
        active = int(((c == KEPT) | (c == REACTIVATED)).sum())
        label = stage_label(sites, starts, k, "layer")
        # Queries without reference points (none in this detector) would draw no points.
        ref = sites[s].ref
        ref = ref[0] if ref is not None else np.full((c.size, 3), np.nan)
        panels.append(
            BevPanel(
                title=f"queries, stage {k + 1}/{len(starts)} ({label}): {active} of {c.size}\n"
                f"{shares(c)}",
                ref=ref,
                cats=c,
            )
        )
    max_boxes = sample.recipe.model.max_boxes
    scores, _, boxes = top_boxes(
        output.logits[0], output.boxes[0], max_boxes, sample.recipe.model.nms_radius
    )
    pred = boxes[scores >= score].numpy()
    pc = sample.recipe.model.pc_range
    scene = BevScene(
        gt=gt, relevant=relevant, pred=pred, extent=max(abs(v) for v in (*pc[:2], *pc[3:5])),
        ego_size=EGO_SIZE,
    )  # fmt: skip
    title = (
        f"{heading}\n{len(pred)} prediction{'s' * (len(pred) != 1)} with score >= {score:g}, "
        f"{int(relevant.sum())} of {len(gt)} agents relevant"
    )
    write_bev(path, panels, scene, title)
    return path


__all__ = ["auto_scale", "shares", "stage_label", "write_figures", "write_query_bev",
           "write_token_pages"]  # fmt: skip
