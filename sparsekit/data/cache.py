"""On-disk cache of generated scenes: content-addressed folders and atomic writes.

A reader never sees half a file: everything is written to a temporary file in the same
folder and moved into place with `os.replace`, so concurrent workers (or an interrupted
run) leave either the old state or the new one.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np


def config_hash(values: dict[str, Any]) -> str:
    """A short stable hash of a JSON-serialisable mapping (key order does not matter)."""
    text = json.dumps(values, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one
    (`recipe.schema.atomic_target`: the umask's permissions, not mkstemp's 0600, so a cache or
    dataset others read stays readable to them)."""
    from sparsekit.recipe.schema import atomic_target  # the schema imports the data config

    with atomic_target(path) as tmp:
        tmp.write_bytes(data)


def atomic_save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez_compressed` of `arrays` to `path`, atomically."""
    from sparsekit.recipe.schema import atomic_target

    with atomic_target(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
