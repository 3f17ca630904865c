"""Datasets and DataLoaders in THE batch format (`sparsekit/data/batch.py`).

Training reads in one of two orders: `stream` (each batch slot walks consecutive frames of a
scene and moves on to the next scene when it ends, like StreamPETR's sequential sampler, so a
temporal detector sees every frame after its predecessor) or `shuffle` (independent frames).
Validation always walks the scenes in order.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from sparsekit.data.batch import (
    collate,
    fit_affine,
    flip_sample,
    random_affine,
    to_tensor,
    warp_views,
)
from sparsekit.data.config import AugmentConfig, DataConfig
from sparsekit.data.scene import SceneRecord
from sparsekit.errors import UserError

JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"


def read_image(path: str, *, key: str) -> np.ndarray:
    """An RGB uint8 image `[H, W, 3]`; a missing, unreadable or truncated file is a UserError.

    A JPEG cut short (a copy or download that stopped) still decodes, its missing rows grey,
    with only libjpeg's warning on stderr: one whose data does not end in the end-of-image
    marker is refused instead (trailing zero padding allowed).
    """
    try:
        data = np.fromfile(path, np.uint8)
    except OSError:
        data = None
    raw = data.tobytes() if data is not None else b""
    if raw.startswith(JPEG_START) and not raw.rstrip(b"\0").endswith(JPEG_END):
        raise UserError(
            "is a truncated JPEG (its data ends before the end-of-image marker FF D9)",
            file=path,
            key=key,
        )
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None and data.size else None
    if bgr is None:
        raise UserError("missing or unreadable image", file=path, key=key)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class MultiViewDataset(Dataset):
    """Keyframes of scenes as samples; index i is frame `index[i]` of its scene.

    Args:
        scenes: the scenes.
        image_size: (H, W) of the images handed out.
        augment: training augmentation, or None for none.
    """

    def __init__(
        self,
        scenes: list[SceneRecord],
        image_size: tuple[int, int],
        augment: AugmentConfig | None = None,
    ) -> None:
        self.scenes = scenes
        self.image_size = image_size
        self.augment = augment if augment is not None and augment.enabled else None
        self.index = [(s, f) for s, scene in enumerate(scenes) for f in range(len(scene))]

    def __len__(self) -> int:
        return len(self.index)

    def scene_lengths(self) -> list[int]:
        """Frames per scene, in scene order (sample indices are contiguous per scene)."""
        return [len(s) for s in self.scenes]

    def _images(self, scene: SceneRecord, f: int) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """Views `[V, 3, H, W]` float32 in [0, 1] at the output size, their intrinsics, and
        whether the sample is to be flipped."""
        out_hw = self.image_size
        key = scene.sample_tokens[f]
        arrays = [read_image(p, key=f"sample {key}") for p in scene.image_paths[f]]
        intrinsics = scene.intrinsics[f]
        # One resize and crop serves all views of a sample. The size most views share is the
        # sample's (the first view's on a tie), so the odd image is the one named.
        sizes = Counter(a.shape[:2] for a in arrays)
        src_hw, count = sizes.most_common(1)[0]
        for path, array in zip(scene.image_paths[f], arrays, strict=True):
            if array.shape[:2] != src_hw:
                raise UserError(
                    f"is {array.shape[1]}x{array.shape[0]} pixels where {count} of the "
                    f"sample's {len(arrays)} camera images are {src_hw[1]}x{src_hw[0]}; every "
                    "camera image of a sample must have one size",
                    file=path,
                    key=f"sample {key}",
                )
        base = fit_affine(src_hw, out_hw)
        if base[0, 0] < 0.75:
            # Shrink large images with area averaging first: a bilinear warp would alias.
            s = base[0, 0]
            size = (round(src_hw[1] * s), round(src_hw[0] * s))
            arrays = [cv2.resize(a, size, interpolation=cv2.INTER_AREA) for a in arrays]
            sx, sy = size[0] / src_hw[1], size[1] / src_hw[0]
            # cv2.resize maps pixel centres as u' = s (u + 0.5) - 0.5.
            pre = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
            intrinsics = pre @ intrinsics
            base = fit_affine(arrays[0].shape[:2], out_hw)
        affine, flip = base, False
        if self.augment is not None:
            aug, flip = random_affine(self.augment, out_hw)
            affine = aug @ base
        arrays, intrinsics = warp_views(arrays, intrinsics, affine, out_hw)
        return to_tensor(arrays), torch.as_tensor(intrinsics, dtype=torch.float32), flip

    def __getitem__(self, i: int) -> dict[str, Any]:
        s, f = self.index[i]
        scene = self.scenes[s]
        images, intrinsics, flip = self._images(scene, f)
        sample = {
            "images": images,
            "intrinsics": intrinsics,
            "extrinsics": torch.as_tensor(scene.extrinsics[f], dtype=torch.float32),
            "ego_pose": torch.as_tensor(scene.ego_pose[f], dtype=torch.float64),
            "timestamp": torch.tensor(float(scene.timestamps[f]), dtype=torch.float64),
            # The previous keyframe's pose and time (the frame's own at a scene's start).
            "prev_ego_pose": torch.as_tensor(scene.ego_pose[max(f - 1, 0)], dtype=torch.float64),
            "prev_timestamp": torch.tensor(
                float(scene.timestamps[max(f - 1, 0)]), dtype=torch.float64
            ),
            "scene": scene.name,
            "frame": torch.tensor(f, dtype=torch.long),
            "sample_token": scene.sample_tokens[f],
            "boxes": torch.as_tensor(scene.boxes[f], dtype=torch.float32),
            "labels": torch.as_tensor(scene.labels[f], dtype=torch.long),
            "num_pts": torch.as_tensor(scene.num_pts[f], dtype=torch.long),
            "visibility": torch.as_tensor(scene.visibility[f], dtype=torch.long),
            "attributes": list(scene.attributes[f]),
            "instance": torch.as_tensor(scene.instance[f], dtype=torch.long),
            "future": torch.as_tensor(scene.future[f], dtype=torch.float32),
            "ego_future": torch.as_tensor(scene.ego_future[f], dtype=torch.float32),
        }
        return flip_sample(sample, self.image_size[1]) if flip else sample


def _offsets(lengths: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


class StreamBatchSampler(Sampler[list[int]]):
    """Batches whose slot k walks consecutive frames of one scene, then of the next.

    With `clip_frames`, each scene is first cut into clips of that many consecutive frames,
    starting at a random phase each epoch (the first clip may be shorter), and the clips take
    the scenes' place. Scenes (or clips) are dealt to the `batch_size * world_size` slots of
    all processes from one (per-epoch shuffled) queue; a slot whose scene ends takes the next
    one in the queue.
    The epoch ends when a slot finds the queue empty, so every batch is full.

    Args:
        scene_lengths: frames per scene, in dataset order.
        batch_size: slots per process.
        shuffle: shuffle the scene order each epoch.
        seed: seeds the shuffle (with the epoch).
        rank: this process's index.
        world_size: number of processes.
        clip_frames: frames per clip (0: whole scenes).
    """

    def __init__(
        self,
        scene_lengths: list[int],
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        clip_frames: int = 0,
    ) -> None:
        self.lengths, self.batch_size = list(scene_lengths), batch_size
        self.clip_frames = clip_frames
        self.shuffle, self.seed, self.rank, self.world_size = shuffle, seed, rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use the scene order of epoch `epoch` (as DistributedSampler does)."""
        self.epoch = epoch

    def _runs(self, rng: np.random.Generator) -> list[list[int]]:
        """The runs of consecutive dataset indices the slots walk: scenes, or their clips."""
        starts = _offsets(self.lengths)
        runs = []
        for s, n in enumerate(self.lengths):
            frames = list(range(starts[s], starts[s] + n))
            if not self.clip_frames:
                runs.append(frames)
                continue
            phase = int(rng.integers(self.clip_frames)) if self.shuffle else 0
            cuts = [0, *range(phase or self.clip_frames, n, self.clip_frames), n]
            runs += [frames[a:b] for a, b in zip(cuts, cuts[1:], strict=False) if b > a]
        return runs

    def _batches(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        runs = self._runs(rng)
        order = np.arange(len(runs))
        if self.shuffle:
            order = rng.permutation(order)
        queue = [runs[i] for i in order]
        slots = self.batch_size * self.world_size
        current: list[list[int]] = []
        for _ in range(slots):
            if not queue:
                return []
            current.append(list(queue.pop(0)))
        batches = []
        while True:
            batches.append([frames.pop(0) for frames in current])
            for k in range(slots):
                if not current[k]:
                    if not queue:
                        return [
                            b[self.rank * self.batch_size : (self.rank + 1) * self.batch_size]
                            for b in batches
                        ]
                    current[k] = list(queue.pop(0))

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self._batches())

    def __len__(self) -> int:
        return len(self._batches())


class ShuffleBatchSampler(Sampler[list[int]]):
    """Independent frames in a per-epoch random order, sharded across processes, full batches."""

    def __init__(
        self, size: int, batch_size: int, *, seed: int = 0, rank: int = 0, world_size: int = 1
    ) -> None:
        self.size, self.batch_size, self.seed = size, batch_size, seed
        self.rank, self.world_size, self.epoch = rank, world_size, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[list[int]]:
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.size)
        mine = order[self.rank :: self.world_size]
        for i in range(len(self)):
            yield mine[i * self.batch_size : (i + 1) * self.batch_size].tolist()

    def __len__(self) -> int:
        return (self.size // self.world_size) // self.batch_size


def load_split(cfg: DataConfig, split: str, workers: int = 0) -> list[SceneRecord]:
    """The scenes of a split from the configured source (generating synthetic ones if needed)."""
    if cfg.source == "synthetic":
        from sparsekit.data.synthetic import synthetic_split

        return synthetic_split(cfg, split, workers=workers)
    from sparsekit.data.nuscenes_reader import nuscenes_split

    return nuscenes_split(cfg, split)


def train_loader(
    cfg: DataConfig,
    batch_size: int = 1,
    workers: int = 0,
    *,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    scenes: list[SceneRecord] | None = None,
) -> DataLoader:
    """The training DataLoader (augmented, in `cfg.order`); call `set_epoch` on its sampler.

    Args:
        cfg: data configuration.
        batch_size: samples per batch and process.
        workers: DataLoader worker processes (0: load in the main process).
        seed: seeds the scene/frame order.
        rank: this process's index under DistributedDataParallel.
        world_size: number of processes.
        scenes: the scenes to use instead of loading the train split.
    """
    scenes = load_split(cfg, "train") if scenes is None else scenes
    dataset = MultiViewDataset(scenes, (cfg.image_height, cfg.image_width), cfg.augment)
    if cfg.order == "stream":
        sampler: Sampler[list[int]] = StreamBatchSampler(
            dataset.scene_lengths(),
            batch_size,
            seed=seed,
            rank=rank,
            world_size=world_size,
            clip_frames=cfg.clip_frames,
        )
    else:
        sampler = ShuffleBatchSampler(
            len(dataset), batch_size, seed=seed, rank=rank, world_size=world_size
        )
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=workers,
        persistent_workers=workers > 0,
    )


def val_loader(
    cfg: DataConfig, workers: int = 0, *, scenes: list[SceneRecord] | None = None
) -> DataLoader:
    """The validation DataLoader: one sample per batch, every frame of every scene, in order."""
    scenes = load_split(cfg, "val") if scenes is None else scenes
    dataset = MultiViewDataset(scenes, (cfg.image_height, cfg.image_width), None)
    return DataLoader(dataset, batch_size=1, shuffle=False, collate_fn=collate, num_workers=workers)


def repeat(loader: DataLoader) -> Iterator[dict[str, Any]]:
    """Batches from `loader` forever, advancing its sampler's epoch each pass."""
    epoch = 0
    while True:
        set_epoch = getattr(loader.batch_sampler, "set_epoch", None)
        if set_epoch is not None:
            set_epoch(epoch)
        yield from loader
        epoch += 1
