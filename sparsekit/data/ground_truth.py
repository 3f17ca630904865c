"""Ground truth for evaluation: per-sample arrays, relevance inputs and the GT JSON file.

The file format and its box conversion belong to `sparsekit.eval` (`gt_boxes`, `write_gt`);
this module feeds them from SceneRecords, so the detector's validation loop, `sparsekit
metrics` and `sparsekit relevance` all see the same ground truth as the batches.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sparsekit.data.nuscenes_format import timestamp_us
from sparsekit.data.nuscenes_reader import box_velocity, ground_from_global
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


def with_devkit_velocities(scene: SceneRecord) -> SceneRecord:
    """The scene with its boxes' velocities as the devkit's evaluation has them: a scene of the
    world's instantaneous velocities (`world_velocity`) gets what `box_velocity` derives from
    its export (`sparsekit data export`), any other comes back as it is.

    As the export writes the scene: an instance's annotations are linked in frame order over
    the keyframes that annotate it, each centre is `ego_pose @ [x, y, z, 1]` and each time the
    keyframe's timestamp in whole microseconds; as the nuScenes reader reads the velocity back,
    it is the global one derived from those (NaN for a lone annotation or one whose neighbours
    are too far apart in time) taken into the ego frame by `ground_from_global`. So
    `sparsekit eval` of a synthetic recipe scores velocities as the devkit scores its export.
    """
    if not scene.world_velocity:
        return scene
    centres: dict[tuple[int, int], np.ndarray] = {}  # (frame, row) -> global centre
    at: dict[int, list[tuple[int, int]]] = {}  # instance -> its (frame, row)s in frame order
    for f, frame_boxes in enumerate(scene.boxes):
        for k, box in enumerate(frame_boxes):
            centres[f, k] = scene.ego_pose[f] @ np.array([*box[:3], 1.0], dtype=np.float64)
            at.setdefault(int(scene.instance[f][k]), []).append((f, k))
    times = [timestamp_us(t) for t in scene.timestamps]
    grounds = [ground_from_global(pose) for pose in scene.ego_pose]  # one per keyframe
    boxes = [b.copy() for b in scene.boxes]
    for chain in at.values():
        for i, (f, k) in enumerate(chain):
            first, last = chain[max(i - 1, 0)], chain[min(i + 1, len(chain) - 1)]
            vel = np.full(3, np.nan)
            if first != last:
                vel = box_velocity(
                    centres[first][:3],
                    centres[last][:3],
                    times[first[0]],
                    times[last[0]],
                    centred=0 < i < len(chain) - 1,
                )
            boxes[f][k, 7:9] = grounds[f] @ vel[:2]
    return replace(scene, boxes=boxes, world_velocity=False)


def samples(scenes: list[SceneRecord]) -> Iterator[SampleTruth]:
    """Every keyframe's ground truth, scene by scene, in frame order (velocities as the
    devkit's, `with_devkit_velocities`)."""
    for scene in map(with_devkit_velocities, scenes):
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
