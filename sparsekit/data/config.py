"""The `[data]` table of a recipe: which dataset, how much of it, at what image size."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from sparsekit.errors import UserError

# Metres, and metres per second: no nuScenes map spans more than a few kilometres, and a bound
# far above that keeps every value derived from positions, sizes and speeds finite (the batch
# format's float32 boxes and calibrations, squared distances), where 1e308 overflowed them.
MAX_METRES = 1e6


# Upper bounds of the synthetic world's size (nuScenes: 1,000 scenes of about 40 keyframes).
SPLIT_SIZE_MAX = {"train_scenes": 100_000, "val_scenes": 100_000, "frames_per_scene": 10_000}


@dataclass
class AugmentConfig:
    """Training-time image augmentation that keeps the calibration consistent.

    Attributes:
        enabled: apply augmentation to the training loader (never to validation).
        scale: range of the random resize factor applied before cropping back to the image size.
        shift: largest random crop offset, as a fraction of the image size.
        flip: probability of mirroring a sample left-right (images, boxes, cameras and futures).
    """

    enabled: bool = True
    scale: tuple[float, float] = (0.94, 1.11)
    shift: float = 0.04
    flip: float = 0.0

    def validate(self) -> None:
        lo, hi = self.scale
        if not 0.2 <= lo <= hi <= 5.0:
            raise ValueError(f"scale: {list(self.scale)}; use [lo, hi] with 0.2 <= lo <= hi <= 5")
        if not 0.0 <= self.shift <= 0.5:
            raise ValueError(f"shift: {self.shift}; use a fraction in [0, 0.5]")
        if not 0.0 <= self.flip <= 1.0:
            raise ValueError(f"flip: {self.flip}; use a probability in [0, 1]")


@dataclass
class DataConfig:
    """What the detector trains and is evaluated on.

    Attributes:
        source: "synthetic" (the embedded driving world) or "nuscenes" (a dataset on disk,
            real or exported from the synthetic world).
        seed: seeds the synthetic world; train and val scenes come from different seeds.
        train_scenes: synthetic scenes in the train split.
        val_scenes: synthetic scenes in the val split.
        frames_per_scene: labelled keyframes (2 Hz) per synthetic scene; each has a 5 s future.
        image_height: image height fed to the detector, pixels.
        image_width: image width fed to the detector, pixels.
        agent_density: scales how many agents the synthetic world places along the road.
        min_visible_pixels: a synthetic agent with fewer visible pixels (all cameras together,
            after occlusion) gets `num_pts = 0`, so the evaluation drops it: a camera cannot
            detect what it barely sees.
        cache_dir: where generated scenes are cached ("" = $SPARSEKIT_CACHE or ~/.cache/sparsekit).
        nuscenes_root: dataset folder holding `samples/` and the version folder (source nuscenes).
        nuscenes_version: table folder, e.g. "v1.0-mini" or "v1.0-trainval".
        train_split: scene names for training in a nuScenes dataset ("" = every scene not in
            val_split); a comma-separated list.
        val_split: scene names for validation in a nuScenes dataset ("" = a synthetic export's
            val scenes, else the devkit's official `val` scenes (v1.0-mini's `mini_val` on the
            mini), or else the last 20% by name); comma-separated, blanks around names ignored.
        order: training sample order: "stream" (each batch slot walks consecutive frames of a
            scene, for temporal training) or "shuffle" (independent frames).
        clip_frames: with order "stream", cut every scene into clips of this many consecutive
            frames (at a random phase each epoch) and walk the clips in random order, so the
            temporal memory trains on short sequences while consecutive steps still see
            different scenes (at batch 1 whole scenes give 20 near-identical steps in a row).
            0 walks whole scenes (StreamPETR at batch 16 and more).
        augment: training augmentation.
    """

    source: Literal["synthetic", "nuscenes"] = "synthetic"
    seed: int = 0
    train_scenes: int = 64
    val_scenes: int = 8
    frames_per_scene: int = 20
    image_height: int = 128
    image_width: int = 352
    agent_density: float = 1.0
    min_visible_pixels: int = 8
    cache_dir: str = ""
    nuscenes_root: str = ""
    nuscenes_version: str = "v1.0-mini"
    train_split: str = ""
    val_split: str = ""
    order: Literal["stream", "shuffle"] = "stream"
    clip_frames: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def validate(self) -> None:
        if self.source not in ("synthetic", "nuscenes"):
            raise ValueError(f"source: {self.source!r}; use 'synthetic' or 'nuscenes'")
        if self.order not in ("stream", "shuffle"):
            raise ValueError(f"order: {self.order!r}; use 'stream' or 'shuffle'")
        if self.clip_frames < 0:
            raise ValueError(
                f"clip_frames: {self.clip_frames} is negative; use 0 (whole scenes) or more"
            )
        for key, most in SPLIT_SIZE_MAX.items():
            value = getattr(self, key)
            if value < 1:
                raise ValueError(f"{key}: {value} is below 1; use a positive integer")
            if value > most:  # generated one by one, it would run for weeks before failing
                raise ValueError(f"{key}: {value} is beyond any dataset; use at most {most:,}")
        for key in ("image_height", "image_width"):
            value = getattr(self, key)
            if not 16 <= value <= 4096 or value % 16:
                raise ValueError(f"{key}: {value}; use a multiple of 16 between 16 and 4096")
        if self.min_visible_pixels < 0:
            raise ValueError(f"min_visible_pixels: {self.min_visible_pixels}; use 0 or more")
        if not 0.0 <= self.agent_density <= 10.0:
            raise ValueError(f"agent_density: {self.agent_density}; use a value in [0, 10]")
        folders = {
            "cache_dir": "give an absolute path, or leave it empty for $SPARSEKIT_CACHE",
            "nuscenes_root": "give an absolute path",
        }
        for key, valid in folders.items():
            value = getattr(self, key)
            if value.startswith("~"):
                try:
                    Path(value).expanduser()
                except RuntimeError:
                    raise ValueError(
                        f"{key}: {value!r} names a home folder this machine does not know; {valid}"
                    ) from None
        if self.source == "nuscenes" and not self.nuscenes_root:
            raise ValueError("nuscenes_root: empty; name the folder that holds samples/ and v1.0-*")
        if self.source == "synthetic" and self.nuscenes_root:
            # Not an error: a nuScenes recipe run on the synthetic world (`--set
            # data.source=synthetic`) keeps its root. But a recipe that names a dataset and
            # forgot `source` would train on the synthetic world without a word.
            warnings.warn(
                f"data.nuscenes_root is {self.nuscenes_root!r} but data.source is 'synthetic': "
                "the nuScenes keys are unused; set data.source = 'nuscenes' to read that dataset",
                stacklevel=2,
            )
        try:
            self.augment.validate()
        except ValueError as err:  # built from a recipe, [data.augment] was checked already
            raise ValueError(f"augment.{err}") from None
        if self.augment.flip > 0 and self.order == "stream":
            # A per-frame flip would mirror some frames of a scene and not others.
            raise ValueError("augment.flip: must be 0 with order = 'stream'; use order 'shuffle'")

    def cache_root(self) -> Path:
        """Where generated scenes go: cache_dir, else $SPARSEKIT_CACHE, else ~/.cache/sparsekit."""
        if self.cache_dir:
            return Path(self.cache_dir).expanduser()
        env = os.environ.get("SPARSEKIT_CACHE")
        try:
            return Path(env).expanduser() if env else Path.home() / ".cache" / "sparsekit"
        except RuntimeError:  # `~user` of a user this machine does not know, or no home
            what = f"{env!r} names a home folder" if env else "~/.cache/sparsekit is in a home"
            raise UserError(
                f"{what} this machine does not know; set $SPARSEKIT_CACHE to an absolute "
                "path, or [data] cache_dir",
                key="$SPARSEKIT_CACHE",
            ) from None


def check_version_name(version: str, *, file: str) -> None:
    """`data.nuscenes_version` names one folder inside `nuscenes_root`, as the devkit joins it:
    an absolute path replaced the root (`/etc` read /etc), and `..` or `a/b` put the table folder
    elsewhere, with the images then looked for beside it. `file` is what the version came from
    (a recipe, or the reader's table folder)."""
    if version in ("", ".", "..") or "/" in version or os.sep in version:
        raise UserError(
            f"{version!r} is not a table folder name; give the name of the folder inside "
            "data.nuscenes_root that holds the tables, e.g. v1.0-mini or v1.0-trainval",
            file=file,
            key="data.nuscenes_version",
        )
