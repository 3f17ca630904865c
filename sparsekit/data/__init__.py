"""Data: the synthetic driving world, the nuScenes reader, multi-view batches.

The batch format every loader yields is documented in `sparsekit.data.batch`. Exports load
lazily, so reading a recipe (which needs only `DataConfig`) does not import torch or OpenCV.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "AugmentConfig": "sparsekit.data.config",
    "DataConfig": "sparsekit.data.config",
    "MultiViewDataset": "sparsekit.data.loader",
    "SceneRecord": "sparsekit.data.scene",
    "collate": "sparsekit.data.batch",
    "export_nuscenes": "sparsekit.data.nuscenes_format",
    "load_split": "sparsekit.data.loader",
    "read_nuscenes": "sparsekit.data.nuscenes_reader",
    "repeat": "sparsekit.data.loader",
    "train_loader": "sparsekit.data.loader",
    "val_loader": "sparsekit.data.loader",
    "write_ground_truth": "sparsekit.data.ground_truth",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sparsekit.data' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
