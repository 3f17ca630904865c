"""Timing recipes in one process, interleaved round by round so noise hits all alike.

What `measure` does with each recipe's model, in this order:

1. one untimed forward of a scene's first frame: a first frame takes other paths than the
   frames after it (an empty temporal memory; ToC3D scores its tokens without history
   queries), so nothing is measured on it;
2. the counted pass, on the next frame: FLOPs (`count_part_flops`) and the peak bytes of the
   strategy's buffers (`memory.BufferGauge`);
3. the peak-memory pass (`memory.peak_forward_bytes`), on the frame after;
4. `warmup` untimed rounds and then `repeats` timed rounds, each round one forward of every
   recipe in the order given, frame after frame of one scene (steady-state streaming).

Latencies are medians over the timed rounds, each part (`backbone`, `decoder`, the strategy's
site hooks) the median of its own samples from those same rounds. In every round the parts
fit inside the total; their medians need not (of three rounds (9, 1 | 10), (1, 9 | 10),
(9, 9 | 18), backbone and decoder have medians 9 and 9, the total 10): they are reported as
medians all the same, the robust figure of each part.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from sparsekit.bench.inputs import bench_batch
from sparsekit.bench.memory import BufferGauge, peak_forward_bytes
from sparsekit.errors import UserError
from sparsekit.model.detector import Detector
from sparsekit.model.flops import register_cpu_attention_flops
from sparsekit.progress import progress_bar
from sparsekit.recipe import Recipe
from sparsekit.sparsity.strategy import Strategy
from sparsekit.train.build import build_detector, load_weights

PARTS = ("backbone", "decoder")
# Timed or untimed rounds beyond this are a slip of the keyboard, not a benchmark: hours of
# forwards even on the tiny preset.
ROUNDS_MAX = 10_000


class PartTimer:
    """Wall time spent inside named submodules, from forward pre- and post-hooks."""

    def __init__(self, model: Detector) -> None:
        self.seconds: dict[str, float] = {}
        self._start: dict[str, float] = {}
        for part in PARTS:
            module: nn.Module = getattr(model, part)
            module.register_forward_pre_hook(self._enter(part))
            module.register_forward_hook(self._exit(part))

    def _enter(self, part: str):
        def hook(*_: Any) -> None:
            _synchronize()
            self._start[part] = time.perf_counter()

        return hook

    def _exit(self, part: str):
        def hook(*_: Any) -> None:
            _synchronize()
            self.seconds[part] = time.perf_counter() - self._start[part]

        return hook


class HookClock:
    """Wall time spent inside a strategy's site hooks (`enter`, `exit`, `finish`): its
    scoring, routing, splitting, merging and restoring.

    Wraps the hooks of one strategy instance in place; a hook that calls another counts once.
    `seconds` accumulates until reset.
    """

    HOOKS = ("enter", "exit", "finish")

    def __init__(self, strategy: Strategy) -> None:
        self.seconds = 0.0
        self._depth = 0
        for name in self.HOOKS:
            setattr(strategy, name, self._timed(getattr(strategy, name)))

    def _timed(self, hook: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._depth:
                return hook(*args, **kwargs)
            self._depth += 1
            _synchronize()
            start = time.perf_counter()
            try:
                return hook(*args, **kwargs)
            finally:
                _synchronize()
                self.seconds += time.perf_counter() - start
                self._depth -= 1

        return timed


def _synchronize() -> None:
    """Wait for the GPU's queued work (that of the current device: `_measure` makes the one
    it times current, so that `cuda:1` is not timed by waiting on `cuda:0`)."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


@dataclass
class Subject:
    """One recipe's model under measurement, and what was measured."""

    recipe: Recipe
    model: Detector
    timer: PartTimer
    hooks: HookClock
    frame: int = 0
    samples: dict[str, list[float]] = field(
        default_factory=lambda: {"total": [], **{p: [] for p in PARTS}, "strategy": []}
    )
    # Per timed round, the mean fraction of the dense layout that each part's layers processed.
    kept: dict[str, list[float]] = field(default_factory=lambda: {p: [] for p in PARTS})
    last_state: Any = None

    @torch.inference_mode()
    def forward(self, device: torch.device) -> float:
        batch = bench_batch(self.recipe.model, self.frame)
        batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        self.frame += 1
        self.hooks.seconds = 0.0
        _synchronize()
        start = time.perf_counter()
        out = self.model(batch)
        _synchronize()
        total = time.perf_counter() - start
        self.last_state = out.state
        return total

    def record(self, device: torch.device) -> None:
        total = self.forward(device)
        self.samples["total"].append(total)
        for part in PARTS:
            self.samples[part].append(self.timer.seconds[part])
        self.samples["strategy"].append(self.hooks.seconds)
        for part in PARTS:
            self.kept[part].append(self.last_state.mean_fraction(part))


def build_subject(recipe: Recipe, checkpoint: Path | None, device: torch.device) -> Subject:
    """The recipe's model in eval mode (random weights unless a checkpoint is given)."""
    model = build_detector(recipe)
    if checkpoint is not None:
        try:
            load_weights(model, checkpoint)
        except UserError as err:  # with several recipes, say which one it does not fit
            raise UserError(
                f"{err.message} (loading it into the model of {recipe.source or recipe.name})",
                file=err.file,
                key=err.key,
            ) from None
    model.eval().to(device)
    return Subject(recipe, model, PartTimer(model), HookClock(model.strategy))


def count_part_flops(subject: Subject, device: torch.device) -> dict[str, float]:
    """GFLOPs of one forward (the subject's next frame), split into backbone, decoder and total.

    `torch.utils.flop_counter` counts matrix products and convolutions (`2 * m * n * k`), and
    attention by `sparsekit.model.flops` on the CPU; elementwise work, norms, gathers and the
    decoder's bilinear sampling (`embedding_bag`) count zero. A part is what runs inside that
    module's forward: the strategy's scorers count in the part whose sites call them (token
    scorers in the backbone, query scorers in the decoder); the pyramid, the centre head, the
    query initialisation and the memory's motion layer count in the total only. Padded
    window slots count like tokens (see `sparsekit.model.flops`).
    """
    register_cpu_attention_flops()
    batch = bench_batch(subject.recipe.model, subject.frame)
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    subject.frame += 1
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        subject.model(batch)
    counts = counter.get_flop_counts()
    name = type(subject.model).__name__

    def total(key: str) -> float:
        return sum(counts.get(key, {}).values()) / 1e9

    return {
        "backbone": total(f"{name}.backbone"),
        "decoder": total(f"{name}.decoder"),
        "total": total("Global"),
    }


def peak_bytes(subject: Subject, device: torch.device) -> int:
    """Peak memory of one forward (weights included; see `memory.peak_forward_bytes`)."""
    return peak_forward_bytes(subject.model, lambda: subject.forward(device), device)


def measure(
    recipes: list[Recipe],
    *,
    repeats: int,
    warmup: int,
    checkpoint: Path | None = None,
    device: str = "cpu",
    progress: bool = True,
    threads: int = 0,
) -> list[dict[str, Any]]:
    """Latency medians, FLOPs, keep ratios and buffer bytes of each recipe, in the order given
    (see the module docstring for the passes and rounds).

    Args:
        device: `cpu`, `cuda` (the current GPU) or `cuda:N`, made the current GPU while
            measuring; the previous one is current again when this returns.
        threads: torch's thread count while measuring (0: leave it as it is); the count in
            force is reported, and the previous one is back when this returns.

    `mkr` and `query_keep` are the means over the timed rounds of each pass's mean kept
    fraction over layers; `gflops` and `buffer_bytes` are of the counted pass. Every built-in
    router keeps a fixed count per site, so all passes keep the same fractions.
    """
    dev = torch.device(device)
    gpu = None  # the current GPU, current again when this returns
    if dev.type == "cuda":
        gpu = torch.cuda.current_device()
        # `cuda` is the current GPU; `set_device` refuses a device without an index.
        dev = torch.device("cuda", gpu if dev.index is None else dev.index)
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _measure(recipes, repeats, warmup, checkpoint, dev, progress)
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)
        if gpu is not None:
            torch.cuda.set_device(gpu)


def _measure(
    recipes: list[Recipe],
    repeats: int,
    warmup: int,
    checkpoint: Path | None,
    dev: torch.device,
    progress: bool,
) -> list[dict[str, Any]]:
    if dev.type == "cuda":
        torch.cuda.set_device(dev)  # an indexed device (`measure`)
    subjects = [build_subject(r, checkpoint, dev) for r in recipes]
    flops, buffers = [], []
    for s in subjects:
        s.forward(dev)  # a scene's first frame: not what streaming runs
        with BufferGauge(s.model.strategy) as gauge:
            flops.append(count_part_flops(s, dev))
        buffers.append(gauge.peak)
    peaks = [peak_bytes(s, dev) for s in subjects]
    for _ in range(warmup):
        for s in subjects:
            s.forward(dev)
    with _progress(repeats * len(subjects), progress) as tick:
        for _ in range(repeats):
            for s in subjects:
                s.record(dev)
                tick()
    threads = torch.get_num_threads()
    rows = []
    for s, f, held, peak in zip(subjects, flops, buffers, peaks, strict=True):
        rows.append(
            {
                "recipe": s.recipe.source or s.recipe.name,
                "name": s.recipe.name,
                "strategy": s.recipe.strategy.name,
                "tkr": s.recipe.strategy.tkr,
                "mkr": round(statistics.fmean(s.kept["backbone"]), 4),
                "query_keep": round(statistics.fmean(s.kept["decoder"]), 4),
                "latency_ms": {
                    k: round(1000 * statistics.median(v), 2) for k, v in s.samples.items()
                },
                # Whole FLOPs: a small model's decoder is a few MFLOPs.
                "gflops": {k: round(v, 9) for k, v in f.items()},
                "buffer_bytes": int(held),
                "peak_mem_bytes": int(peak),
                "repeats": repeats,
                "threads": threads,
                "device": str(dev) if dev.type != "cuda" else torch.cuda.get_device_name(dev),
            }
        )
    return rows


@contextmanager
def _progress(total: int, enabled: bool) -> Iterator[Any]:
    bar = progress_bar(total=total, enabled=enabled, desc="bench", unit="run", leave=False)
    try:
        yield lambda: bar.update(1)
    finally:
        bar.close()
