"""Shared tiny synthetic data for the data tests: generated once per session, in a temp cache."""

from __future__ import annotations

import pytest

from sparsekit.data.config import DataConfig
from sparsekit.data.scene import SceneRecord
from sparsekit.data.synthetic import synthetic_split


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory: pytest.TempPathFactory) -> DataConfig:
    cache = tmp_path_factory.mktemp("sparsekit-cache")
    return DataConfig(
        seed=7,
        train_scenes=2,
        val_scenes=1,
        frames_per_scene=4,
        image_height=64,
        image_width=176,
        cache_dir=str(cache),
    )


@pytest.fixture(scope="session")
def tiny_train(tiny_config: DataConfig) -> list[SceneRecord]:
    return synthetic_split(tiny_config, "train", workers=1)
