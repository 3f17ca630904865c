"""Shared tiny synthetic data for the data tests: generated once per session, in a temp cache."""

from __future__ import annotations

from pathlib import Path

import pytest

from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_format import export_nuscenes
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


@pytest.fixture(scope="session")
def exported(tiny_train: list[SceneRecord], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`tiny_train` written as a nuScenes dataset (v1.0-mini); tests edit copies of it only."""
    root = tmp_path_factory.mktemp("nusc")
    export_nuscenes(tiny_train, root, "v1.0-mini")
    return root
