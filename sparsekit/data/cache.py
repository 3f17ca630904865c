"""On-disk cache of generated scenes: content-addressed folders and atomic writes.

A reader never sees half a file: everything is written to a temporary file in the same
folder and moved into place with `os.replace`, so concurrent workers (or an interrupted
run) leave either the old state or the new one.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np


def config_hash(values: dict[str, Any]) -> str:
    """A short stable hash of a JSON-serialisable mapping (key order does not matter)."""
    text = json.dumps(values, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """`write` into a temporary file beside `path`, renamed over `path` once whole. The file
    gets the umask's permissions (`recipe.schema.new_file_mode`), not mkstemp's 0600: a cache
    or dataset others read stays readable to them."""
    from sparsekit.recipe.schema import new_file_mode

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            os.fchmod(f.fileno(), new_file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one."""
    _atomic_write(path, lambda f: f.write(data))


def atomic_save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez_compressed` of `arrays` to `path`, atomically."""
    _atomic_write(path, lambda f: np.savez_compressed(f, **arrays))  # type: ignore[arg-type]
