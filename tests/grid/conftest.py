"""Grid test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def scene_cache(tmp_path_factory) -> Path:
    """One synthetic-scene cache for every grid test (scenes are generated once)."""
    return tmp_path_factory.mktemp("scenes")
