"""Checkpoints written atomically: a reader sees the previous file or the new one, never half."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from sparsekit.atomic import atomic_target


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """`torch.save` to a temporary file beside `path`, then rename it over `path`."""
    with atomic_target(path) as tmp:
        torch.save(payload, tmp)


def rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """Every global random generator a training step may draw from, as plain tensors (with
    those of a CUDA `device` the step runs on)."""
    _, keys, pos, has_gauss, cached = cast(
        tuple[str, np.ndarray, int, int, float], np.random.get_state(legacy=True)
    )
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "python": {
            "version": version,
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }
    if device is not None and device.type == "cuda":
        # Dropout on the training GPU draws from its generator (under torchrun each process's
        # own, kept in the checkpoint's `ranks`: `Trainer.state`).
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng_state(state: dict[str, Any], device: torch.device | None = None) -> None:
    """Undo `rng_state`, so a resumed run draws the numbers the uninterrupted one would (on a
    CUDA `device`, its generator too, where the run saved one)."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"])
    )
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"].tolist()), p["gauss_next"]))
    if "cuda" in state and device is not None and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)  # a GPU run's, resumed on a GPU
