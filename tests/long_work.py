"""Helpers of the long-work audits: the micro recipe's scene cache, `--set` options of a run on
it, and weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from malformed import MICRO


def micro_cache(tmp_path_factory: pytest.TempPathFactory, name: str) -> Path:
    """A new folder `name` holding the micro recipe's scenes (one train and one val scene of two
    frames), for a module's cache fixture to generate once."""
    from sparsekit.cli import main

    folder = tmp_path_factory.mktemp(name)
    assert main(["data", "prepare", str(MICRO), "--set", f"data.cache_dir={folder}"]) == 0
    return folder


def sets(cache: Path, *extra: str) -> list[str]:
    """`--set` options for the scene cache `cache`, one thread, and each of `extra`."""
    out = ["--set", f"data.cache_dir={cache}", "--set", "train.threads=1"]
    for item in extra:
        out += ["--set", item]
    return out


def weights(path: Path) -> dict[str, torch.Tensor]:
    """The model weights of a checkpoint file."""
    return torch.load(path, weights_only=True)["model"]
