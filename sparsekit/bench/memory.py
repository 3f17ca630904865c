"""Peak memory of one forward pass: weights plus the most live activation bytes at any time."""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves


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


def peak_forward_bytes(model: nn.Module, run: Callable[[], object]) -> int:
    """Weights plus the peak of live activation bytes while `run()` executes.

    On CUDA this is the allocator's own peak; on the CPU torch keeps no such statistic, so
    `LiveTensorBytes` follows every operator's outputs.
    """
    if torch.cuda.is_available():
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        run()
        torch.cuda.synchronize()
        return weight_bytes(model) + torch.cuda.max_memory_allocated() - base
    tracker = LiveTensorBytes()
    with tracker:
        run()
    return weight_bytes(model) + tracker.peak
