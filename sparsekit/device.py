"""Which torch device a command computes on: `bench --device` and a recipe's `train.device`."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch

from sparsekit.errors import UserError


def check_device(name: str, *, key: str, file: str | None = None) -> torch.device:
    """`name` as a torch device this machine has (`cpu`, `cuda`, `cuda:N`); a `UserError`
    naming `key` (and `file`) otherwise."""

    def refuse(message: str) -> UserError:
        return UserError(message, file=file, key=key)

    try:
        device = torch.device(name)
    except RuntimeError:
        raise refuse(f"{name!r} is not a device; use cpu or cuda") from None
    if device.type not in ("cpu", "cuda"):
        raise refuse(f"{name!r}: only cpu and cuda are supported")
    if device.type == "cpu" and device.index not in (None, 0):
        # torch takes any index for the CPU and runs on the one CPU device all the same.
        raise refuse(f"{name!r}: there is one CPU device; use cpu")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise refuse(f"{name!r}: this machine has no CUDA device; use cpu")
    if device.type == "cuda" and device.index is not None:
        count = torch.cuda.device_count()
        if device.index >= count:
            raise refuse(
                f"{name!r}: this machine has {count} CUDA device{'s' * (count != 1)}; use cuda "
                f"or cuda:0 to cuda:{count - 1}"
            )
    return device


def process_device(name: str, *, key: str, file: str | None = None) -> torch.device:
    """The device this process computes on for a recipe's `name`: `cuda` is, under `torchrun`,
    the GPU of the process's `LOCAL_RANK` (one GPU a process, as DistributedDataParallel
    wants), else the current one; `cpu` and `cuda:N` are themselves."""
    device = check_device(name, key=key, file=file)
    processes = int(os.environ.get("WORLD_SIZE", "1"))
    if device.type == "cuda" and device.index is not None and processes > 1:
        raise UserError(
            f"{name!r} puts all {processes} processes on one GPU; use cuda (each process the "
            "GPU of its LOCAL_RANK)",
            file=file,
            key=key,
        )
    if device.type == "cuda" and device.index is None:
        rank = os.environ.get("LOCAL_RANK")
        local = int(rank) if rank is not None else torch.cuda.current_device()
        device = check_device(f"cuda:{local}", key=key, file=file)
    return device


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """The batch with its tensors, and the tensors of its lists (per-sample boxes and labels),
    on `device`; everything else (names, tokens) as it is."""

    def move(value: Any) -> Any:
        if isinstance(value, torch.Tensor):
            return value.to(device, non_blocking=True)
        if isinstance(value, list) and value and isinstance(value[0], torch.Tensor):
            return [v.to(device, non_blocking=True) for v in value]
        return value

    return {k: move(v) for k, v in batch.items()}


__all__ = ["check_device", "process_device", "to_device"]
