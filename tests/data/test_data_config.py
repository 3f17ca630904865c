"""DataConfig: defaults that validate, errors that name the key, the cache location."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from sparsekit.data.config import AugmentConfig, DataConfig
from sparsekit.data.synthetic import split_folder


def test_defaults_validate():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DataConfig().validate()
        DataConfig(source="nuscenes", nuscenes_root="/data/nuscenes").validate()


def test_a_dataset_root_on_the_synthetic_source_is_named_in_a_warning():
    with pytest.warns(UserWarning, match=r"data.nuscenes_root is '/data/nuscenes' but data.source"):
        DataConfig(nuscenes_root="/data/nuscenes").validate()


@pytest.mark.parametrize(
    ("cfg", "key"),
    [
        (DataConfig(train_scenes=0), "train_scenes"),
        (DataConfig(image_height=100), "image_height"),
        (DataConfig(order="random"), "order"),
        (DataConfig(source="nuscenes"), "nuscenes_root"),
        (DataConfig(augment=AugmentConfig(scale=(1.2, 1.0))), "augment.scale"),
        (DataConfig(augment=AugmentConfig(flip=0.5)), "augment.flip"),
    ],
)
def test_invalid_values_name_their_key(cfg, key):
    with pytest.raises(ValueError, match=f"^{key}:"):
        cfg.validate()


def test_cache_root_prefers_the_field_then_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("SPARSEKIT_CACHE", str(tmp_path / "env"))
    assert DataConfig().cache_root() == tmp_path / "env"
    assert DataConfig(cache_dir=str(tmp_path / "x")).cache_root() == tmp_path / "x"
    monkeypatch.delenv("SPARSEKIT_CACHE")
    assert DataConfig().cache_root() == Path.home() / ".cache" / "sparsekit"


def test_cache_key_depends_on_what_changes_the_data_only(tmp_path):
    base = DataConfig(cache_dir=str(tmp_path))
    assert split_folder(base, "train") == split_folder(
        DataConfig(cache_dir=str(tmp_path), train_scenes=3), "train"
    )
    assert split_folder(base, "train") != split_folder(
        DataConfig(cache_dir=str(tmp_path), seed=1), "train"
    )
    assert split_folder(base, "train").parent == split_folder(base, "val").parent
