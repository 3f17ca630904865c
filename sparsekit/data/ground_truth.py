"""Ground truth for evaluation: per-sample arrays, relevance inputs and the GT JSON file.

The file format and its box conversion belong to `sparsekit.eval` (`gt_boxes`, `write_gt`);
this module feeds them from SceneRecords, so the detector's validation loop, `sparsekit
metrics` and `sparsekit relevance` all see the same ground truth as the batches.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sparsekit.data.scene import SceneRecord


@dataclass
class SampleTruth:
    """The ground truth of one keyframe (M boxes).

    Attributes:
        sample_token: the sample.
        scene: scene name.
        frame: index of the keyframe in its scene.
        ego_pose: `[4, 4]` global-from-ego.
        boxes: `[M, 9]` ego-frame boxes.
        labels: `[M]` class ids.
        attributes: `[M]` attribute names.
        num_pts: `[M]` visibility proxy (0: not evaluated).
        instance: `[M]` instance ids.
        future: `[M, 11, 3]` agents' `[x, y, yaw]` over 5 s in this ego frame (NaN: absent).
        ego_future: `[11, 3]` the ego's.
    """

    sample_token: str
    scene: str
    frame: int
    ego_pose: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    attributes: list[str]
    num_pts: np.ndarray
    instance: np.ndarray
    future: np.ndarray
    ego_future: np.ndarray

    def corridor_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        """Ego `(11, 5)` and agents `(M, 11, 5)` footprints `[x, y, length, width, yaw]` for
        `sparsekit.eval.relevance_labels` (sizes from the boxes and `EGO_SIZE`, the ego's box
        centred at its pose; see `sparsekit.eval.relevance.sample_corridors`)."""
        from sparsekit.eval.relevance import sample_corridors

        return sample_corridors(self.boxes, self.future, self.ego_future)


def samples(scenes: list[SceneRecord]) -> Iterator[SampleTruth]:
    """Every keyframe's ground truth, scene by scene, in frame order."""
    for scene in scenes:
        for f in range(len(scene)):
            yield SampleTruth(
                scene.sample_tokens[f],
                scene.name,
                f,
                scene.ego_pose[f],
                scene.boxes[f].astype(np.float64),
                scene.labels[f],
                list(scene.attributes[f]),
                scene.num_pts[f],
                scene.instance[f],
                scene.future[f].astype(np.float64),
                scene.ego_future[f].astype(np.float64),
            )


def relevance(truth: SampleTruth, margin: float | None = None) -> np.ndarray:
    """`(M,)` planning relevance of the sample's boxes (nuScenes-R, `sparsekit.eval`)."""
    from sparsekit.eval.relevance import D_MIN, sample_relevance

    margin = D_MIN if margin is None else margin
    return sample_relevance(truth.boxes, truth.future, truth.ego_future, margin)


def ground_truth_results(
    scenes: list[SceneRecord], *, with_relevance: bool = True, margin: float | None = None
) -> tuple[dict[str, list[dict]], dict[str, np.ndarray]]:
    """GT boxes per sample token in the submission format (with `num_pts`, and `relevant`
    unless disabled) and each sample's global-from-ego pose."""
    from sparsekit.eval import gt_boxes

    results, poses = {}, {}
    for truth in samples(scenes):
        rel = relevance(truth, margin) if with_relevance else None
        results[truth.sample_token] = gt_boxes(
            truth.sample_token,
            truth.boxes,
            truth.labels,
            truth.ego_pose,
            attributes=truth.attributes,
            num_pts=truth.num_pts.tolist(),
            relevant=None if rel is None else rel.tolist(),
        )
        poses[truth.sample_token] = truth.ego_pose
    return results, poses


def write_ground_truth(
    scenes: list[SceneRecord],
    path: str | Path,
    *,
    with_relevance: bool = True,
    margin: float | None = None,
) -> Path:
    """Write the GT JSON file `sparsekit metrics --gt` reads, for these scenes."""
    from sparsekit.eval import write_gt

    results, poses = ground_truth_results(scenes, with_relevance=with_relevance, margin=margin)
    meta = {"scenes": [s.name for s in scenes]}
    return write_gt(path, results, poses, meta=meta, bike_racks=bike_racks(scenes))


def bike_racks(scenes: list[SceneRecord]) -> dict[str, list[dict]] | None:
    """The bicycle racks of every keyframe that has one, by sample token (the ground-truth
    file's `bike_racks`), or None where no scene carries racks (the synthetic world)."""
    if all(scene.bike_racks is None for scene in scenes):
        return None
    return {
        token: racks
        for scene in scenes
        if scene.bike_racks is not None
        for token, racks in zip(scene.sample_tokens, scene.bike_racks, strict=True)
        if racks
    }
