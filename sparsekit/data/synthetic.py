"""Synthetic scenes: simulate, render, annotate, and cache them on disk.

Scene `i` of a split is a pure function of (seed, split, i, frames, image size, density): it
is generated once, written under `<cache>/synthetic-<hash>/<split>/scene-<i>/` (JPEG images
per camera plus `annotations.npz`, written last and atomically), and read back from there.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sparsekit.atomic import atomic_write_bytes, remove_stale_temps
from sparsekit.data.cache import atomic_save_npz, config_hash
from sparsekit.data.cameras import nuscenes_rig
from sparsekit.data.config import DataConfig
from sparsekit.data.motion import STEPS_PER_KEYFRAME, velocity
from sparsekit.data.poses import planar_pose, wrap_angle
from sparsekit.data.render import FrameRender, SceneRenderer
from sparsekit.data.scene import FUTURE_STEPS, SceneRecord, load_scene, save_scene
from sparsekit.data.world import World, simulate_world
from sparsekit.errors import UserError
from sparsekit.progress import progress_bar

GENERATOR_VERSION = 3  # bump when the world or renderer changes what a seed produces
ANNOTATION_RANGE = 60.0  # metres (BEV) from the ego within which agents are annotated
SPLITS = {"train": 0, "val": 1}
JPEG_QUALITY = 93


def token(*parts: object) -> str:
    """A 32-hex-digit token, nuScenes style, determined by `parts`."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def split_folder(cfg: DataConfig, split: str) -> Path:
    """Where the scenes of one split of this configuration are cached."""
    key = config_hash(
        {
            "version": GENERATOR_VERSION,
            "seed": cfg.seed,
            "frames": cfg.frames_per_scene,
            "height": cfg.image_height,
            "width": cfg.image_width,
            "density": cfg.agent_density,
            "min_pixels": cfg.min_visible_pixels,
        }
    )
    return cfg.cache_root() / f"synthetic-{key}" / split


def _ego_frame(world: World, step: int) -> tuple[np.ndarray, float]:
    return world.ego_xy[step], float(world.ego_yaw[step])


def _to_ego(xy: np.ndarray, yaw: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """Global poses `[..., 2]`, `[...]` as `[..., 3]` `[x, y, yaw]` in an ego frame."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    d = xy - ego_xy
    return np.stack(
        [c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], wrap_angle(yaw - ego_yaw)],
        axis=-1,
    )


def annotate(
    world: World, frame: int, render: FrameRender, instance_base: int, min_pixels: int = 0
) -> dict[str, Any]:
    """Annotations of labelled keyframe `frame`: agents within ANNOTATION_RANGE of the ego.

    `num_pts` is the agent's visible pixel count, or 0 below `min_pixels`.
    """
    step = frame * STEPS_PER_KEYFRAME
    ego_xy, ego_yaw = _ego_frame(world, step)
    future_steps = step + STEPS_PER_KEYFRAME * np.arange(FUTURE_STEPS)
    rows, labels, attrs, pts, vis, inst, fut = [], [], [], [], [], [], []
    for i, agent in enumerate(world.agents):
        if np.hypot(*(agent.xy[step] - ego_xy)) > ANNOTATION_RANGE:
            continue
        x, y, yaw = _to_ego(agent.xy[step], agent.yaw[step], ego_xy, ego_yaw)
        vel = velocity(agent.xy)[step]
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        l, w, h = agent.size
        rows.append([x, y, h / 2, l, w, h, yaw, c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1]])
        labels.append(agent.label)
        attrs.append(agent.attribute(step))
        seen = int(render.visible_pixels[i])
        pts.append(seen if seen >= max(min_pixels, 1) else 0)
        v = render.visibility[i]
        vis.append(0 if pts[-1] == 0 else 1 + int(v >= 0.4) + int(v >= 0.6) + int(v >= 0.8))
        inst.append(instance_base + i)
        fut.append(_to_ego(agent.xy[future_steps], agent.yaw[future_steps], ego_xy, ego_yaw))
    ego_future = _to_ego(world.ego_xy[future_steps], world.ego_yaw[future_steps], ego_xy, ego_yaw)
    return {
        "boxes": np.array(rows, dtype=np.float32).reshape(-1, 9),
        "labels": np.array(labels, dtype=np.int64),
        "attributes": attrs,
        "num_pts": np.array(pts, dtype=np.int64),
        "visibility": np.array(vis, dtype=np.int64),
        "instance": np.array(inst, dtype=np.int64),
        "future": np.array(fut, dtype=np.float32).reshape(-1, FUTURE_STEPS, 3),
        "ego_future": ego_future.astype(np.float32),
    }


def scene_rng(cfg: DataConfig, split: str, index: int) -> np.random.Generator:
    """The random generator that scene `index` of `split` is drawn from."""
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, SPLITS[split], index]))


def generate_scene(cfg: DataConfig, split: str, index: int, folder: Path) -> SceneRecord:
    """Simulate, render and annotate one scene, writing its images under `folder`."""
    rng = scene_rng(cfg, split, index)
    frames = cfg.frames_per_scene
    world = simulate_world(rng, frames + FUTURE_STEPS - 1, cfg.agent_density)
    rig = nuscenes_rig(cfg.image_height, cfg.image_width)
    renderer = SceneRenderer(world, rig, rng)
    scene_token = token("sparsekit-synthetic", cfg.seed, split, index)
    t0 = 1.6e9 + SPLITS[split] * 1e7 + index * 100.0
    sample_tokens, poses, paths, per_frame = [], [], [], []
    for f in range(frames):
        render = renderer.render(f)
        row = []
        for v, cam in enumerate(rig.names):
            path = folder / cam / f"{f:03d}.jpg"
            bgr = cv2.cvtColor(render.images[v], cv2.COLOR_RGB2BGR)
            ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            assert ok, "OpenCV failed to encode a JPEG"
            atomic_write_bytes(path, data.tobytes())
            row.append(str(path))
        paths.append(row)
        per_frame.append(annotate(world, f, render, index * 100_000, cfg.min_visible_pixels))
        sample_tokens.append(token(scene_token, f))
        ego_xy, ego_yaw = _ego_frame(world, f * STEPS_PER_KEYFRAME)
        poses.append(planar_pose(ego_xy[0], ego_xy[1], ego_yaw))
    return SceneRecord(
        name=f"synthetic-{split}-{index:04d}",
        token=scene_token,
        sample_tokens=sample_tokens,
        timestamps=t0 + 0.5 * np.arange(frames, dtype=np.float64),
        ego_pose=np.stack(poses),
        intrinsics=np.repeat(rig.intrinsics[None], frames, axis=0),
        extrinsics=np.repeat(rig.cam_from_ego[None], frames, axis=0),
        camera_names=rig.names,
        image_paths=paths,
        boxes=[a["boxes"] for a in per_frame],
        labels=[a["labels"] for a in per_frame],
        attributes=[a["attributes"] for a in per_frame],
        num_pts=[a["num_pts"] for a in per_frame],
        visibility=[a["visibility"] for a in per_frame],
        instance=[a["instance"] for a in per_frame],
        future=[a["future"] for a in per_frame],
        ego_future=np.stack([a["ego_future"] for a in per_frame]),
        world_velocity=True,
    )


def cached_scene(cfg: DataConfig, split: str, index: int) -> SceneRecord:
    """Scene `index` of `split`, from the cache if there, else generated and cached."""
    folder = split_folder(cfg, split) / f"scene-{index:04d}"
    path = folder / "annotations.npz"
    if not path.exists():
        remove_stale_scene_temps(folder)
        record = generate_scene(cfg, split, index, folder)
        atomic_save_npz(path, save_scene(record, folder))
    return replace(load_scene(path), world_velocity=True)


STALE_SCENE_TEMP_AGE_S = 600.0
"""A scene's temporary files this old are a killed generation's (a live write takes
milliseconds): younger ones may be another process's, generating the same scene into a shared
cache (two shards of a grid) at the time."""


def remove_stale_scene_temps(folder: Path) -> None:
    """Delete what a generation of this scene killed mid-write left in its folder and camera
    folders; it is about to be generated again."""
    if folder.is_dir():
        for sub in [folder, *(p for p in folder.iterdir() if p.is_dir())]:
            remove_stale_temps(sub, min_age_s=STALE_SCENE_TEMP_AGE_S)


def make_cache_folder(cfg: DataConfig, folder: Path) -> None:
    """Create a split's cache folder before any scene is generated, so that a cache root that
    is a file (or below one) fails at once, naming the setting that chose it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        key = "data.cache_dir" if cfg.cache_dir else "$SPARSEKIT_CACHE"
        if not cfg.cache_dir and not os.environ.get("SPARSEKIT_CACHE"):
            key = "the default cache ~/.cache/sparsekit"
        raise UserError(
            f"cannot hold the scene cache ({type(err).__name__}: {err.strerror or err}); set "
            "data.cache_dir (or $SPARSEKIT_CACHE) to a folder you can write",
            file=str(cfg.cache_root()),
            key=key,
        ) from None


def _cached_scene_args(args: tuple[DataConfig, str, int]) -> SceneRecord:
    return cached_scene(*args)


def _end_with_parent(parent: int) -> None:
    """A pool worker's initializer: end the worker once `parent`, the process that started it,
    is gone. A parent killed outright (SIGKILL, the OOM killer) never shuts its pool down, and
    its workers would otherwise wait for work for good, each holding torch in memory."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)  # the scene it was generating stays missing: its annotations come last

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


def generate_in_workers(jobs: list[tuple[DataConfig, str, int]], workers: int) -> Iterator[None]:
    """Generate and cache the scenes `jobs` name in up to `workers` processes, yielding once
    per scene done; raises `BrokenProcessPool` where one of them ends abruptly."""
    # spawn, not fork: a forked child can deadlock in torch's thread pool.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        min(workers, len(jobs)),
        mp_context=ctx,
        initializer=_end_with_parent,
        initargs=(os.getpid(),),
    ) as pool:
        for _ in pool.map(_cached_scene_args, jobs):
            yield


def worker_died(cfg: DataConfig, split: str, folder: Path, count: int) -> UserError:
    """The error of a scene-generation process that ended abruptly (SIGKILL, the out-of-memory
    killer): the scenes it did not finish have no annotations, so a rerun makes only those."""
    done = sum((folder / f"scene-{i:04d}" / "annotations.npz").exists() for i in range(count))
    return UserError(
        f"a process generating the {split} scenes ended abruptly (killed, or out of memory); "
        f"{done} of {count} scenes are cached whole and a rerun generates only the others: run "
        "the command again, or first `sparsekit data prepare RECIPE --workers 1` (one process)",
        file=str(folder.parent),
    )


def synthetic_split(cfg: DataConfig, split: str, workers: int = 0) -> list[SceneRecord]:
    """All scenes of a split (`train_scenes` or `val_scenes` of them), generating missing ones.

    Args:
        cfg: the data configuration.
        split: "train" or "val".
        workers: processes generating missing scenes in parallel (0: all CPUs, 1: inline).
    """
    if split not in SPLITS:
        raise ValueError(f"split: {split!r}; use one of {sorted(SPLITS)}")
    count = cfg.train_scenes if split == "train" else cfg.val_scenes
    folder = split_folder(cfg, split)
    missing = [
        i for i in range(count) if not (folder / f"scene-{i:04d}" / "annotations.npz").exists()
    ]
    if missing:
        make_cache_folder(cfg, folder)
    workers = workers or (os.cpu_count() or 1)
    if missing:  # minutes on a fresh cache, before the first training step: say so
        jobs = [(cfg, split, i) for i in missing]
        # Off a terminal it is silent for a minute: a command whose input turns out bad after
        # a few scenes' generation (a checkpoint of another detector) prints its one error line.
        with progress_bar(
            total=len(missing),
            desc=f"generating {split} scenes (cached in {folder.parent})",
            unit="scene",
        ) as bar:
            # A spawned worker costs seconds to start (it imports torch): only for many scenes.
            if len(missing) >= 8 and workers > 1:
                try:
                    for _ in generate_in_workers(jobs, workers):
                        bar.update(1)
                except BrokenProcessPool:
                    raise worker_died(cfg, split, folder, count) from None
            else:
                for job in jobs:
                    _cached_scene_args(job)
                    bar.update(1)
    return [cached_scene(cfg, split, i) for i in range(count)]
