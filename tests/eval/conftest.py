"""Fixtures of the evaluation tests."""

from __future__ import annotations

import json

import pytest


@pytest.fixture
def write_json(tmp_path):
    """Write an object as JSON under tmp_path and return the path as a string."""

    def write(name: str, obj) -> str:
        path = tmp_path / name
        path.write_text(json.dumps(obj))
        return str(path)

    return write
