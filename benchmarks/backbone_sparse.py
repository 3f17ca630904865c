"""Sparse vs dense ViT backbone: latency at keep 1.0 and of thinned windowed attention.

Usage:
    .venv/bin/python benchmarks/backbone_sparse.py [--preset tiny] [--views 6]
        [--size 128x352] [--repeats 15] [--threads 2] [--backward] [--clock wall|cpu]
        [--keep1-only]

Prints, per figure, the median time over interleaved repeats (every variant once per round,
so machine noise hits all alike) and the median of the per-round ratio to the dense baseline,
with a fixed thread count:

1. the whole backbone: the plain dense path (`forward_dense`: reshape windows) against the
   sparse code path under the no-op dense strategy (keep 1.0), and under thinning strategies
   that keep a fraction of the tokens from the first block on: global top-k (windows of
   uneven counts, padded and masked) and ToC3D-style per-window top-k (rectangular windows);
2. one windowed block on a thinned stream: the same two layouts, and the alternative of
   restoring the dense grid around the block, with the padding waste of each layout;
3. FLOPs of the whole backbone (attention counted by `sparsekit.model.flops`).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from collections.abc import Callable

import torch

from sparsekit.model.attention import TokenGeometry
from sparsekit.model.flops import count_flops
from sparsekit.model.vit import SparseViT, ViTConfig, grid_positions
from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    DropBuffer,
    ExplicitSchedule,
    KeepSchedule,
    RandomRouter,
    SiteContext,
    SparsityState,
    Strategy,
    StrategyConfig,
    StreamPolicy,
    WindowTopKRouter,
)
from sparsekit.sparsity.routers import top_k_split
from sparsekit.sparsity.stream import Stream

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def interleaved_timing(
    fns: dict[str, Callable[[], object]], repeats: int, baseline: str, clock: Callable[[], float]
) -> dict[str, tuple[float, float]]:
    """Per function: median seconds per call, and median over rounds of its time over the
    baseline's in the same round (robust to load that drifts between rounds).

    Every round calls each function once, after one warm-up round; the order reverses every
    other round so that no function always follows the same neighbour.
    """
    times: dict[str, list[float]] = {name: [] for name in fns}
    names = list(fns)
    for round_ in range(repeats + 1):
        for name in names if round_ % 2 else reversed(names):
            start = clock()
            fns[name]()
            if round_:
                times[name].append(clock() - start)
    base = times[baseline]
    return {
        name: (
            statistics.median(t),
            statistics.median(a / b for a, b in zip(t, base, strict=True)),
        )
        for name, t in times.items()
    }


def thinning(spec: DetectorSpec, router: object, keep: float) -> Strategy:
    """Keeps `keep` of the tokens from block 0 on and drops the rest (restored at the end)."""
    strategy = ComposedStrategy(StrategyConfig(name="bench"), spec)
    schedule = KeepSchedule(ExplicitSchedule({0: keep}))
    strategy.policies["backbone"] = StreamPolicy(None, router, DropBuffer(), schedule)
    return strategy


def backbone_call(model: SparseViT, images: torch.Tensor, strategy: Strategy, backward: bool):
    spec = strategy.spec

    def call() -> None:
        g = torch.Generator().manual_seed(0)
        ctx = lambda i: SiteContext("backbone", i, spec, generator=g)  # noqa: E731
        out = model(images, strategy, SparsityState(), ctx)
        if backward:
            out.square().mean().backward()

    return call


def dense_call(model: SparseViT, images: torch.Tensor, backward: bool):
    def call() -> None:
        out = model.forward_dense(images)
        if backward:
            out.square().mean().backward()

    return call


def kept_positions(router: str, keep: float, rows: int, spec: DetectorSpec) -> torch.Tensor:
    """Grid positions `[rows, K, 2]` kept by one routing of random scores."""
    n = spec.grid[0] * spec.grid[1]
    pos = grid_positions(spec.grid).expand(rows, n, 2)
    scores = torch.rand(rows, n, generator=torch.Generator().manual_seed(1))
    k = max(1, int(keep * n))
    if router == "window":
        stream = Stream.dense(torch.zeros(rows, n, 1), {"pos": pos})
        kept = WindowTopKRouter().route(scores, k, stream, SiteContext("backbone", 0, spec)).keep
    else:
        kept, _ = top_k_split(scores, k)
    return torch.gather(pos, 1, kept.unsqueeze(-1).expand(-1, -1, 2))


def block_figures(
    model: SparseViT, spec: DetectorSpec, rows: int, repeats: int, clock: Callable[[], float]
) -> None:
    block = model.blocks[next(i for i in range(len(model.blocks)) if i not in model.global_layers)]
    c, window, grid = model.config.dim, model.config.window, spec.grid
    dense_x = torch.randn(rows, *grid, c)
    dense_geometry = model.grid_geometry(rows, grid, dense_x)
    fns: dict[str, Callable[[], object]] = {
        "dense grid": lambda: block.forward_grid(dense_x, dense_geometry, is_global=False)
    }
    notes: dict[str, str] = {}

    def prebuilt(pos: torch.Tensor) -> TokenGeometry:
        geometry = TokenGeometry(pos, grid, window, model.rotary, dense_x.dtype)
        _ = geometry.windows, geometry.rope_window  # built now, as before a run of blocks
        return geometry

    for keep in (1.0, 0.5, 0.25):
        for router in ("topk", "window"):
            if keep == 1.0 and router == "window":
                continue
            pos = kept_positions(router, keep, rows, spec)
            x = torch.randn(rows, pos.shape[1], c)

            def sparse(x=x, pos=pos) -> object:
                geometry = TokenGeometry(pos, grid, window, model.rotary, x.dtype)
                return block(x, geometry, is_global=False)

            built = prebuilt(pos)

            def sparse_prebuilt(x=x, geometry=built) -> object:
                return block(x, geometry, is_global=False)

            name = f"sparse {router:6s} keep {keep:.2f}"
            fns[name] = sparse
            fns[name + " *"] = sparse_prebuilt
            layout = TokenGeometry(pos, grid, window, None, x.dtype).windows
            notes[name] = (
                f"G={layout.groups} M={layout.slots} padding {layout.padding_fraction:5.1%}"
                f" {'rectangular' if layout.mask is None else 'masked'}"
            )
            if keep < 1.0 and router == "topk":
                index = (pos[..., 0] * grid[1] + pos[..., 1]).unsqueeze(-1).expand(-1, -1, c)

                def restored(x=x, index=index) -> object:
                    full = dense_x.flatten(1, 2).scatter(1, index, x).view_as(dense_x)
                    out = block.forward_grid(full, dense_geometry, is_global=False).flatten(1, 2)
                    return torch.gather(out, 1, index)

                fns[f"restore-dense keep {keep:.2f}"] = restored
    with torch.inference_mode():
        timing = interleaved_timing(fns, repeats, "dense grid", clock)
    print(f"\n2. one windowed block, {rows} images of grid {grid[0]}x{grid[1]}, window {window}")
    print("   (* = window layout and RoPE tables prebuilt, as the model shares them between sites)")
    for name, (t, ratio) in timing.items():
        note = notes.get(name.removesuffix(" *"), "")
        print(f"   {name:28s} {t * 1e3:8.2f} ms  {ratio:5.3f}x dense  {note}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--size", default="128x352", help="H x W pixels per view")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--backward", action="store_true", help="time forward + backward")
    parser.add_argument(
        "--keep1-only",
        action="store_true",
        help="only the dense path against the sparse path at keep 1.0 (for many repeats)",
    )
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall time, or this process's CPU time (steadier on a shared machine)",
    )
    args = parser.parse_args()
    clock = CLOCKS[args.clock]
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    size = tuple(int(s) for s in args.size.split("x"))
    model = SparseViT(ViTConfig.preset(args.preset)).eval()
    spec = DetectorSpec(**model.spec_fields(size), views=args.views, decoder_layers=1,
                        decoder_dim=8, num_queries=4)  # fmt: skip
    images = torch.randn(args.views, 3, *size)
    mode = "forward + backward" if args.backward else "forward (inference mode)"
    print(
        f"preset {args.preset}, {args.views} views at {size[0]}x{size[1]}, grid {spec.grid}, "
        f"window {spec.window}, {args.threads} threads, {mode}, median of {args.repeats}, "
        f"{args.clock} clock"
    )

    variants: dict[str, Strategy | None] = {
        "dense path": None,
        "sparse keep 1.00": Strategy(StrategyConfig(), spec),
    }
    for keep in () if args.keep1_only else (0.5, 0.25):
        variants[f"topk    keep {keep:.2f}"] = thinning(spec, RandomRouter(), keep)
        variants[f"window  keep {keep:.2f}"] = thinning(spec, WindowTopKRouter(), keep)
    fns = {
        name: dense_call(model, images, args.backward)
        if s is None
        else backbone_call(model, images, s, args.backward)
        for name, s in variants.items()
    }
    with contextlib.nullcontext() if args.backward else torch.inference_mode():
        timing = interleaved_timing(fns, args.repeats, "dense path", clock)
        flops = {name: count_flops(fn) for name, fn in fns.items()}
    print("\n1. whole backbone (time ratio: median over rounds of variant / dense path)")
    for name, (t, ratio) in timing.items():
        print(
            f"   {name:18s} {t * 1e3:9.2f} ms  {ratio:6.3f}x time  "
            f"{flops[name] / 1e9:8.2f} GFLOP  {flops[name] / flops['dense path']:5.3f}x FLOPs"
        )
    if not args.keep1_only:
        block_figures(model, spec, args.views, args.repeats, clock)


if __name__ == "__main__":
    main()
