"""One process or many: `torchrun` sets the environment, gloo carries it on CPUs, nccl on GPUs."""

from __future__ import annotations

import os
from dataclasses import dataclass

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


def all_mean(value: torch.Tensor, world: World) -> torch.Tensor:
    """The mean of a scalar over all processes (itself when alone)."""
    if world.size == 1:
        return value
    out = value.detach().clone()
    dist.all_reduce(out)
    return out / world.size
