"""Training test fixtures."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One synthetic-world cache for the module, so scenes are rendered once."""
    path = tmp_path_factory.mktemp("cache")
    os.environ["SPARSEKIT_CACHE"] = str(path)
    yield path
    os.environ.pop("SPARSEKIT_CACHE", None)
