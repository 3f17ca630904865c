"""One process or many: `torchrun` sets the environment, gloo carries it on CPUs, nccl on GPUs."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class World:
    """This process's place among the training processes."""

    rank: int = 0
    size: int = 1

    @property
    def main(self) -> bool:
        """Whether this process writes logs, checkpoints and progress."""
        return self.rank == 0


def init_world(cuda: bool = False) -> World:
    """Join the process group `torchrun` describes (gloo for CPU tensors, nccl for CUDA ones,
    each process on the GPU of its `LOCAL_RANK`), or run alone."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size == 1:
        return World()
    if not dist.is_initialized():
        if cuda and torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if cuda and torch.cuda.is_available() else "gloo")
    return World(rank=dist.get_rank(), size=dist.get_world_size())


def close_world(world: World) -> None:
    """Leave the process group."""
    if world.size > 1 and dist.is_initialized():
        dist.destroy_process_group()


def any_rank(flag: bool, world: World, device: torch.device) -> bool:
    """Whether `flag` holds on some process (itself when alone): a decision every process must
    take alike, such as a stop on a clock each of them reads for itself."""
    if world.size == 1:
        return flag
    out = torch.tensor(float(flag), device=device)
    dist.all_reduce(out, op=dist.ReduceOp.MAX)
    return bool(out)


def mean_over_ranks(values: dict[str, float], world: World) -> dict[str, float]:
    """Each value's mean over the processes that have it (a term a process's batch did not make
    is left out of its mean), in the order the main process has them; `values` when alone."""
    if world.size == 1:
        return values
    every: list[dict[str, float]] = [{} for _ in range(world.size)]
    dist.all_gather_object(every, values)
    keys = dict.fromkeys(k for one in every for k in one)
    return {
        k: sum(one[k] for one in every if k in one) / sum(k in one for one in every) for k in keys
    }


def gather_on_main(value: Any, world: World) -> list[Any] | None:
    """Every process's `value`, in rank order, on the main process (its tensors on the CPU);
    None on the others, `[value]` when alone. Every process must call it."""
    if world.size == 1:
        return [value]
    every: list[Any] | None = [None] * world.size if world.main else None
    dist.gather_object(_on_cpu(value), every, dst=0)
    return every


def _on_cpu(value: Any) -> Any:
    """`value` with every tensor in it (through dicts, lists and tuples) on the CPU."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {k: _on_cpu(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_on_cpu(v) for v in value)
    return value
