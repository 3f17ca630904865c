"""Generation and loading speed of the synthetic world: `python -m sparsekit.data.bench`.

Prints frames (six views) per second for each stage, by wall clock and by this process's CPU
time (the second is steadier on a shared machine), and the DataLoader's batch rate from cache.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable

from sparsekit.data.cameras import nuscenes_rig
from sparsekit.data.config import DataConfig
from sparsekit.data.loader import train_loader
from sparsekit.data.render import SceneRenderer
from sparsekit.data.synthetic import scene_rng, synthetic_split
from sparsekit.data.world import simulate_world


class _Clock:
    """Wall and CPU seconds spent per stage."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def time(self, stage: str, fn: Callable, *args):
        w, c = time.perf_counter(), time.process_time()
        out = fn(*args)
        self.wall[stage] = self.wall.get(stage, 0.0) + time.perf_counter() - w
        self.cpu[stage] = self.cpu.get(stage, 0.0) + time.process_time() - c
        return out


def bench(cfg: DataConfig, scenes: int, batch_size: int) -> dict[str, tuple[float, float]]:
    """Frames per second (wall, CPU) of simulate / scene setup / render / whole generation,
    and batches per second of the training loader reading the cache."""
    clock = _Clock()
    frames = cfg.frames_per_scene
    rig = nuscenes_rig(cfg.image_height, cfg.image_width)
    for i in range(scenes):
        rng = scene_rng(cfg, "train", i)
        world = clock.time("simulate", simulate_world, rng, frames + 10, cfg.agent_density)
        renderer = clock.time("scene setup (ground map)", SceneRenderer, world, rig, rng)
        for f in range(frames):
            clock.time("render", renderer.render, f)
    with tempfile.TemporaryDirectory() as tmp:
        cached = DataConfig(**{**cfg.__dict__, "cache_dir": tmp, "train_scenes": scenes})
        clock.time("generate + cache (end to end)", synthetic_split, cached, "train", 1)
        loader = train_loader(cached, batch_size=batch_size)
        batches = clock.time("load batches", lambda: sum(1 for _ in loader))
    total = scenes * frames
    out = {k: (total / clock.wall[k], total / max(clock.cpu[k], 1e-9)) for k in clock.wall}
    out["load batches"] = (
        batches / clock.wall["load batches"],
        batches / max(clock.cpu["load batches"], 1e-9),
    )
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print one line per stage."""
    parser = argparse.ArgumentParser(prog="python -m sparsekit.data.bench", description=__doc__)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=352)
    parser.add_argument("--batch-size", type=int, default=1)
    args = parser.parse_args(argv)
    cfg = DataConfig(frames_per_scene=args.frames, image_height=args.height, image_width=args.width)
    print(
        f"synthetic world: {args.scenes} scenes x {args.frames} frames, 6 views at "
        f"{args.height}x{args.width}"
    )
    for stage, (wall, cpu) in bench(cfg, args.scenes, args.batch_size).items():
        unit = "batches/s" if stage == "load batches" else "frames/s"
        print(f"  {stage:32s} {wall:8.1f} {unit} wall  {cpu:8.1f} {unit} CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
