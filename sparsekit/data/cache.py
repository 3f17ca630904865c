"""On-disk cache of generated scenes: content-addressed folders, written atomically.

A reader never sees half a file (`sparsekit.atomic`), so concurrent workers (or an
interrupted run) leave either the old state or the new one.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from sparsekit.atomic import atomic_target


def config_hash(values: dict[str, Any]) -> str:
    """A short stable hash of a JSON-serialisable mapping (key order does not matter)."""
    text = json.dumps(values, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def atomic_save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez_compressed` of `arrays` to `path`, atomically."""
    with atomic_target(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
