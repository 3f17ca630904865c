"""Data: the synthetic driving world, the nuScenes reader, multi-view batches.

The batch format every loader yields is documented in `sparsekit.data.batch`.
"""

from sparsekit.data.batch import collate
from sparsekit.data.config import AugmentConfig, DataConfig
from sparsekit.data.loader import MultiViewDataset, load_split, repeat, train_loader, val_loader
from sparsekit.data.scene import SceneRecord

__all__ = [
    "AugmentConfig",
    "DataConfig",
    "MultiViewDataset",
    "SceneRecord",
    "collate",
    "load_split",
    "repeat",
    "train_loader",
    "val_loader",
]
