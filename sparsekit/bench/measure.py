"""Timing recipes in one process, interleaved round by round so noise hits all alike."""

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
from sparsekit.bench.memory import peak_forward_bytes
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
    if torch.cuda.is_available():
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


def build_subject(recipe: Recipe, checkpoint: Path | None, device: torch.device) -> Subject:
    """The recipe's model in eval mode (random weights unless a checkpoint is given)."""
    model = build_detector(recipe)
    if checkpoint is not None:
        load_weights(model, checkpoint)
    model.eval().to(device)
    return Subject(recipe, model, PartTimer(model), HookClock(model.strategy))


def count_part_flops(subject: Subject, device: torch.device) -> dict[str, float]:
    """GFLOPs of one forward, split into backbone, decoder and total (attention included)."""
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
    """Peak memory of one forward (weights included)."""
    return peak_forward_bytes(subject.model, lambda: subject.forward(device))


def measure(
    recipes: list[Recipe],
    *,
    repeats: int,
    warmup: int,
    checkpoint: Path | None = None,
    device: str = "cpu",
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Latency medians, FLOPs, keep ratios and buffer bytes of each recipe, in the order given."""
    dev = torch.device(device)
    subjects = [build_subject(r, checkpoint, dev) for r in recipes]
    flops = [count_part_flops(s, dev) for s in subjects]
    peaks = [peak_bytes(s, dev) for s in subjects]
    for _ in range(warmup):
        for s in subjects:
            s.forward(dev)
    with _progress(repeats * len(subjects), progress) as tick:
        for _ in range(repeats):
            for s in subjects:
                s.record(dev)
                tick()
    rows = []
    for s, f, peak in zip(subjects, flops, peaks, strict=True):
        state = s.last_state
        rows.append(
            {
                "recipe": s.recipe.source or s.recipe.name,
                "name": s.recipe.name,
                "strategy": s.recipe.strategy.name,
                "tkr": s.recipe.strategy.tkr,
                "mkr": round(state.mean_fraction("backbone"), 4),
                "query_keep": round(state.mean_fraction("decoder"), 4),
                "latency_ms": {
                    k: round(1000 * statistics.median(v), 2) for k, v in s.samples.items()
                },
                "gflops": {k: round(v, 3) for k, v in f.items()},
                "buffer_bytes": int(state.peak_buffer_bytes),
                "peak_mem_bytes": int(peak),
                "repeats": repeats,
                "threads": torch.get_num_threads(),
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
