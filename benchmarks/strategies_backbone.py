"""DynamicViT and ToC3D against dense on the ViT backbone: latency, FLOPs and their own cost.

Usage:
    .venv/bin/python benchmarks/strategies_backbone.py [--preset vit-b] [--size 160x400]
        [--views 6] [--tkr 0.5 0.3 0.1] [--repeats 7] [--threads 2] [--train]

Batch 1 (one sample of `--views` images), every variant once per round (interleaved, so machine
noise hits all alike), medians over `--repeats` rounds after a warm-up round, fixed threads.
For each variant it prints the backbone's latency and FLOPs against dense (the sparse code path
at keep 1.0, which is what the detector runs without a strategy), the ratio of the wall-clock
speed-up to the FLOP speed-up, and the share of the dense latency spent inside the strategy's
hooks (scoring, routing, splitting, merging and restoring). ToC3D runs in steady state: a real
`QueryMemory` holds a previous frame, so its history-guided scorer is the one timed.

`--train` times forward + backward in training mode instead (DynamicViT's Gumbel routing,
ToC3D's two branches), with the dense training pass as the lower bound of what DynamicViT's
masked-attention variant would cost (it runs every block at full width).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from collections.abc import Callable

import torch

from sparsekit import registry
from sparsekit.bench.measure import HookClock
from sparsekit.model.flops import count_flops
from sparsekit.model.memory import MemoryState, QueryMemory
from sparsekit.model.vit import SparseViT, ViTConfig
from sparsekit.sparsity import DetectorSpec, SiteContext, SparsityState, Strategy
from sparsekit.sparsity.strategy import StrategyConfig

# Wall clock by default; `--clock cpu` reads this thread's CPU time (with one thread, robust
# to other processes competing for the cores). The hook share is always wall time.
CLOCK: Callable[[], float] = time.perf_counter


def steady_memory(dim: int, slots: int = 256) -> MemoryState:
    """A real memory read at a scene's second frame (every slot valid)."""
    gen = torch.Generator().manual_seed(0)
    memory = QueryMemory(dim, top_k=slots, frames=1)
    frame = {"ego_pose": torch.eye(4, dtype=torch.float64).unsqueeze(0), "scene": ["bench"],
             "timestamp": torch.zeros(1, dtype=torch.float64),
             "frame": torch.tensor([0])}  # fmt: skip
    memory.read(frame)

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(1, slots, *shape, generator=gen)

    memory.push(randn(dim), 20 * randn(3), randn(2), randn(10), frame)
    return memory.read(dict(frame, timestamp=torch.full((1,), 0.5, dtype=torch.float64),
                            frame=torch.tensor([1])))  # fmt: skip


def backbone_call(
    model: SparseViT, images: torch.Tensor, strategy: Strategy, memory: MemoryState,
    train: bool,
) -> Callable[[], None]:  # fmt: skip
    def call() -> None:
        gen = torch.Generator().manual_seed(0)
        model.train(train)
        strategy.train(train)

        def ctx(i: int) -> SiteContext:
            return SiteContext("backbone", i, strategy.spec, training=train, step=10**6,
                               generator=gen, memory=memory)  # fmt: skip

        out = model(images, strategy, SparsityState(), ctx)
        if train:
            out.square().mean().backward()

    return call


def interleaved_medians(
    fns: dict[str, Callable[[], None]], timers: dict[str, HookClock], repeats: int
) -> tuple[dict[str, float], dict[str, float]]:
    """Median seconds per call and median seconds inside the strategy, round-robin (`CLOCK`)."""
    wall: dict[str, list[float]] = {name: [] for name in fns}
    hooks: dict[str, list[float]] = {name: [] for name in fns}
    for round_ in range(repeats + 1):
        for name, fn in fns.items():
            timers[name].seconds = 0.0
            start = CLOCK()
            fn()
            if round_:  # the first round warms up
                wall[name].append(CLOCK() - start)
                hooks[name].append(timers[name].seconds)
    med = statistics.median
    return {k: med(v) for k, v in wall.items()}, {k: med(v) for k, v in hooks.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="vit-b")
    parser.add_argument("--size", default="160x400", help="H x W pixels per view")
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--query-dim", type=int, default=256, help="decoder / memory width")
    parser.add_argument("--tkr", type=float, nargs="+", default=[0.5, 0.3, 0.1])
    parser.add_argument("--strategies", nargs="+", default=["dynamicvit", "toc3d"])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--train", action="store_true", help="time forward + backward")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="cpu: this thread's CPU time, one thread")  # fmt: skip
    args = parser.parse_args()
    global CLOCK
    if args.clock == "cpu":
        CLOCK, args.threads = time.thread_time, 1
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    size = tuple(int(s) for s in args.size.split("x"))
    model = SparseViT(ViTConfig.preset(args.preset, drop_path=0.0))
    spec = DetectorSpec(**model.spec_fields(size), views=args.views, decoder_layers=1,
                        decoder_dim=args.query_dim, num_queries=4)  # fmt: skip
    images = torch.randn(args.views, 3, *size)
    memory = steady_memory(args.query_dim)

    strategies = {"dense": Strategy(StrategyConfig(), spec)}
    for name in args.strategies:
        cls = registry.get(name)
        for tkr in args.tkr:
            config = cls.config_class(tkr=tkr)
            config.validate()
            strategies[f"{name} {tkr:.2f}"] = cls(config, spec)
    timers = {k: HookClock(s) for k, s in strategies.items()}
    fns = {k: backbone_call(model, images, s, memory, args.train) for k, s in strategies.items()}
    mode = "forward + backward, training" if args.train else "forward, inference mode"
    print(f"preset {args.preset}, batch 1 x {args.views} views at {size[0]}x{size[1]}, grid "
          f"{spec.grid}, window {spec.window}, {args.threads} threads, {mode}, "
          f"{args.clock} clock, median of {args.repeats} interleaved rounds")  # fmt: skip
    with contextlib.nullcontext() if args.train else torch.inference_mode():
        wall, hooks = interleaved_medians(fns, timers, args.repeats)
        flops = {name: count_flops(fn) for name, fn in fns.items()}
    base, base_flops = wall["dense"], flops["dense"]
    print(f"{'variant':16s} {'ms':>9s} {'speed-up':>9s} {'GFLOP':>8s} {'FLOP x':>7s} "
          f"{'wall/FLOP':>9s} {'hooks % dense':>13s}")  # fmt: skip
    for name, t in wall.items():
        speed, flop_speed = base / t, base_flops / flops[name]
        share = hooks[name] / base
        print(f"{name:16s} {t * 1e3:9.1f} {speed:9.3f} {flops[name] / 1e9:8.2f} "
              f"{flop_speed:7.3f} {speed / flop_speed:9.3f} {share:13.2%}")  # fmt: skip


if __name__ == "__main__":
    main()
