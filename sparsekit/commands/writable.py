"""The folders a command writes, tried before any work: one that cannot be made is one line."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sparsekit.atomic import refused_write
from sparsekit.errors import UserError


def check_writable(path: Path, what: str = "--out a folder") -> None:
    """A folder can be made at `path` (or inside it, where it is one already).

    Tried with an empty folder made and removed at once in `path`'s nearest existing folder:
    permission bits alone do not say (root, read-only mounts, /proc).
    """
    here = path if path.is_dir() else next((p for p in path.absolute().parents if p.is_dir()), None)
    if here is None:
        return
    try:
        Path(tempfile.mkdtemp(prefix=".sparsekit-write-", dir=here)).rmdir()
    except OSError as err:
        raise UserError(
            f"cannot be written ({err.strerror or type(err).__name__} in {here}); give {what} "
            "you can write",
            file=str(path),
        ) from None


@contextmanager
def refused_writes_in_one_line() -> Iterator[None]:
    """Around a command's work: a write the disk refuses midway (full, made read-only) is the
    one line of `refused_write`, not a traceback; atomic writes keep the file that was there."""
    try:
        yield
    except OSError as err:
        error = refused_write(err)
        if error is None:
            raise
        raise error from None
