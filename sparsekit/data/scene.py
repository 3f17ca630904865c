"""A scene as the loaders see it, from either source: calibrated keyframes with annotations.

`SceneRecord` is what the synthetic generator and the nuScenes reader both produce, and what
the Dataset turns into samples. Boxes use sparsekit's layout (`sparsekit/classes.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# nuScenes attribute vocabulary; "" for classes without attributes (cones, barriers).
ATTRIBUTES: tuple[str, ...] = (
    "",
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
)
FUTURE_STEPS = 11  # now plus ten keyframes: 5 s at 2 Hz


@dataclass
class SceneRecord:
    """F keyframes of one scene seen by V cameras.

    Attributes:
        name: scene name (unique within a dataset).
        token: scene token.
        sample_tokens: `[F]` keyframe (sample) tokens.
        timestamps: `[F]` float64 seconds.
        ego_pose: `[F, 4, 4]` global-from-ego.
        intrinsics: `[F, V, 3, 3]` at the stored image size.
        extrinsics: `[F, V, 4, 4]` camera-from-ego.
        camera_names: `[V]` channels.
        image_paths: `[F][V]` absolute image paths.
        boxes: per frame `[M, 9]` float32 ego-frame boxes.
        labels: per frame `[M]` int64 class ids.
        attributes: per frame `[M]` attribute names.
        num_pts: per frame `[M]` int64 visibility proxy (0 = not seen by any camera).
        visibility: per frame `[M]` int64 nuScenes visibility level 1-4 (0 = unknown).
        instance: per frame `[M]` int64 instance ids, unique within the dataset split.
        future: per frame `[M, 11, 3]` float32 `[x, y, yaw]` at this and the next ten
            keyframes in this frame's ego frame; NaN where the agent is not annotated.
        ego_future: `[F, 11, 3]` float32 the ego's own future poses, likewise.
        instance_tokens: per frame `[M]` instance tokens (nuScenes), or empty lists.
        annotation_tokens: per frame `[M]` sample_annotation tokens (nuScenes), or empty lists.
        bike_racks: per frame the `static_object.bicycle_rack` annotations (nuScenes), each
            `{"translation", "size", "rotation"}` in the global frame as the table has it: the
            devkit evaluates no bicycle or motorcycle whose centre lies inside one. None where
            the source has none (the synthetic world).
        world_velocity: the boxes' velocities are the world's instantaneous ones (the
            synthetic world), where nuScenes' ground truth is the devkit's `box_velocity`,
            derived from each instance's neighbouring annotations; the evaluation derives that
            from these boxes (`sparsekit.data.ground_truth.with_devkit_velocities`). False
            where they already are the devkit's (the nuScenes reader).
    """

    name: str
    token: str
    sample_tokens: list[str]
    timestamps: np.ndarray
    ego_pose: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    camera_names: tuple[str, ...]
    image_paths: list[list[str]]
    boxes: list[np.ndarray]
    labels: list[np.ndarray]
    attributes: list[list[str]]
    num_pts: list[np.ndarray]
    visibility: list[np.ndarray]
    instance: list[np.ndarray]
    future: list[np.ndarray]
    ego_future: np.ndarray
    instance_tokens: list[list[str]] | None = None
    annotation_tokens: list[list[str]] | None = None
    bike_racks: list[list[dict[str, list[float]]]] | None = None
    world_velocity: bool = False

    def __len__(self) -> int:
        return len(self.sample_tokens)


def _concat(parts: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *shape), dtype=dtype)


def save_scene(record: SceneRecord, folder: Path) -> dict[str, np.ndarray]:
    """The record as arrays for `annotations.npz` (image paths stored relative to `folder`)."""
    sizes = [len(b) for b in record.boxes]
    rel = [[str(Path(p).relative_to(folder)) for p in row] for row in record.image_paths]
    return {
        "name": np.array(record.name),
        "token": np.array(record.token),
        "sample_tokens": np.array(record.sample_tokens),
        "timestamps": record.timestamps,
        "ego_pose": record.ego_pose,
        "intrinsics": record.intrinsics,
        "extrinsics": record.extrinsics,
        "camera_names": np.array(record.camera_names),
        "image_paths": np.array(rel),
        "offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        "boxes": _concat(record.boxes, (9,), np.float32),
        "labels": _concat(record.labels, (), np.int64),
        "attributes": _concat(
            [np.array([ATTRIBUTES.index(a) for a in r], dtype=np.int64) for r in record.attributes],
            (),
            np.int8,
        ),
        "num_pts": _concat(record.num_pts, (), np.int64),
        "visibility": _concat(record.visibility, (), np.int64),
        "instance": _concat(record.instance, (), np.int64),
        "future": _concat(record.future, (FUTURE_STEPS, 3), np.float32),
        "ego_future": record.ego_future.astype(np.float32),
    }


def load_scene(path: Path) -> SceneRecord:
    """Read a scene written by `save_scene` (image paths resolved against its folder)."""
    with np.load(path) as z:
        a = {k: z[k] for k in z.files}
    folder = path.parent
    off = a["offsets"]

    def split(key: str) -> list[np.ndarray]:
        return [a[key][off[i] : off[i + 1]] for i in range(len(off) - 1)]

    return SceneRecord(
        name=str(a["name"]),
        token=str(a["token"]),
        sample_tokens=[str(t) for t in a["sample_tokens"]],
        timestamps=a["timestamps"],
        ego_pose=a["ego_pose"],
        intrinsics=a["intrinsics"],
        extrinsics=a["extrinsics"],
        camera_names=tuple(str(c) for c in a["camera_names"]),
        image_paths=[[str(folder / p) for p in row] for row in a["image_paths"]],
        boxes=split("boxes"),
        labels=split("labels"),
        attributes=[[ATTRIBUTES[i] for i in r] for r in split("attributes")],
        num_pts=split("num_pts"),
        visibility=split("visibility"),
        instance=split("instance"),
        future=split("future"),
        ego_future=a["ego_future"],
    )
