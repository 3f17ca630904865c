"""Memory of one forward pass: weights plus the most live activation bytes at any time, and
the bytes a strategy's buffers hold."""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from sparsekit.sparsity.site import SparsityState
from sparsekit.sparsity.strategy import Strategy

# The stash entries of the buffers (`sparsekit.sparsity.buffers`): each buffer keeps what it
# set aside under the kind of its stream. Other entries are a strategy's per-pass caches.
BUFFER_KEYS = ("backbone", "decoder")


def weight_bytes(model: nn.Module) -> int:
    """Bytes of parameters and buffers."""
    tensors = [*model.parameters(), *model.buffers()]
    return sum(t.numel() * t.element_size() for t in tensors)


class LiveTensorBytes(TorchDispatchMode):
    """Tracks the bytes of storages created by operators while the mode is active.

    Each output storage counts from the op that made it until the last tensor using it is
    freed; views share their base's storage. Scratch space inside a fused kernel is invisible
    here, so this is a lower bound of the allocator's peak.
    """

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0
        self._users: dict[int, list[int]] = {}  # data_ptr -> [bytes, tensors alive]

    def _release(self, ptr: int) -> None:
        entry = self._users.get(ptr)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            self.live -= entry[0]
            del self._users[ptr]

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if not isinstance(t, torch.Tensor) or t.device.type == "meta":
                continue
            storage = t.untyped_storage()
            ptr = storage.data_ptr()
            entry = self._users.get(ptr)
            if entry is None:
                entry = self._users[ptr] = [storage.nbytes(), 0]
                self.live += entry[0]
                self.peak = max(self.peak, self.live)
            entry[1] += 1
            weakref.finalize(t, self._release, ptr)
        return out


def _tensors(value: Any, seen: set[int]) -> Iterator[torch.Tensor]:
    """Every tensor inside `value` (lists, tuples, dicts and dataclasses, followed once each)."""
    if id(value) in seen:
        return
    seen.add(id(value))
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from _tensors(item, seen)
    elif isinstance(value, dict):
        for item in value.values():
            yield from _tensors(item, seen)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield from _tensors(getattr(value, f.name), seen)


def buffer_bytes(state: SparsityState) -> int:
    """Bytes the pass's buffers hold right now: every storage that a buffer's stash reaches
    (the set-aside features and also their indices, grid positions, reference points and
    predictions), each storage counted once.

    `SparsityState.peak_buffer_bytes` counts the features `x` alone (the paper's "stored
    embeddings"); a stored query also carries its latest logits, boxes and context, about as
    many bytes again.
    """
    storages: dict[int, int] = {}
    seen: set[int] = set()
    for key in BUFFER_KEYS:
        for t in _tensors(state.stash.get(key), seen):
            storage = t.untyped_storage()
            if storage.nbytes():
                storages[storage.data_ptr()] = storage.nbytes()
    return sum(storages.values())


class BufferGauge:
    """The peak of `buffer_bytes` over a pass, read after every site hook of a strategy (the
    buffers change only inside them). Installed on the strategy for a `with` block only.
    """

    HOOKS = ("enter", "exit", "finish")

    def __init__(self, strategy: Strategy) -> None:
        self.peak = 0
        self._strategy = strategy
        self._hooks: dict[str, Callable[..., Any]] = {}

    def __enter__(self) -> BufferGauge:
        for name in self.HOOKS:
            hook = self._hooks[name] = getattr(self._strategy, name)
            setattr(self._strategy, name, self._read_after(hook))
        return self

    def __exit__(self, *_: object) -> None:
        for name, hook in self._hooks.items():
            setattr(self._strategy, name, hook)

    def _read_after(self, hook: Callable[..., Any]) -> Callable[..., Any]:
        def read(stream: Any, ctx: Any, state: SparsityState) -> Any:
            out = hook(stream, ctx, state)
            self.peak = max(self.peak, buffer_bytes(state))
            return out

        return read


def peak_forward_bytes(model: nn.Module, run: Callable[[], object], device: torch.device) -> int:
    """Weights plus the peak of live activation bytes while `run()` executes on `device`.

    On CUDA this is the allocator's own peak. On the CPU torch keeps no such statistic, so
    `LiveTensorBytes` follows every operator's outputs: the peak of the storages the pass's
    operators made and had not yet freed (its input batch included), a lower bound of what the
    process held. It leaves out a kernel's scratch space, the allocator's cached and
    fragmented blocks, and tensors made before the pass other than the weights (the temporal
    memory carried from the previous frame). The device decides, not the machine: a CPU run
    on a machine with a GPU is measured on the CPU.
    """
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        run()
        torch.cuda.synchronize(device)
        return weight_bytes(model) + torch.cuda.max_memory_allocated(device) - base
    tracker = LiveTensorBytes()
    with tracker:
        run()
    return weight_bytes(model) + tracker.peak
