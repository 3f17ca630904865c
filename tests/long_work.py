"""Helpers of the long-work audits: `--set` options of a run on a shared cache, and weights."""

from __future__ import annotations

from pathlib import Path

import torch


def sets(cache: Path, *extra: str) -> list[str]:
    """`--set` options for the scene cache `cache`, one thread, and each of `extra`."""
    out = ["--set", f"data.cache_dir={cache}", "--set", "train.threads=1"]
    for item in extra:
        out += ["--set", item]
    return out


def weights(path: Path) -> dict[str, torch.Tensor]:
    """The model weights of a checkpoint file."""
    return torch.load(path, weights_only=True)["model"]
