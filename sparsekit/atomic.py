"""Atomic file writes: a reader sees the old file or the whole new one, never a half.

What every writer built on `atomic_target` guarantees:

- The new content goes to a temporary file in the target's own folder, which is renamed over
  the target (`os.replace`) only once it is complete: another process, a run resumed after a
  kill, or a disk that fills up midway finds the earlier file (or none) or the new one.
- The temporary file is `.NAME.XXXXXXXX.tmp` beside NAME (hidden; XXXXXXXX is mkstemp's random
  part; a NAME too long for one more file name is shortened with a hash: `temp_stem`), and
  `temp_pattern` matches exactly those names.
- A kill (SIGKILL, OOM, power) skips the writer's own clean-up and leaves its temporary file:
  `remove_stale_temps` sweeps them by `temp_pattern` where work starts again.
- The new file gets the permissions `open` would give it (the umask's), not mkstemp's 0600.
- A write the disk or the folder refuses (`WRITE_REFUSED`: full, read-only, ...) raises its
  OSError marked with the target, which `refused_write` names in one line (the file there
  being as it was) instead of a traceback.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from sparsekit.errors import UserError

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def new_file_mode() -> int:
    """The permissions `open` gives a new file under the current umask (`mkstemp` gives 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


# The errors of a write that the disk or the folder refuses: full, over quota, made read-only,
# its permissions taken away, a file larger than the file system holds.
WRITE_REFUSED = frozenset(
    {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}
)


def refused_write(err: OSError, path: Path | None = None) -> UserError | None:
    """The one line for a write to `path` (or to the `target` an atomic write marked `err`
    with) that the disk refused (`WRITE_REFUSED`); None for any other OSError."""
    target = path if path is not None else getattr(err, "target", None)
    if err.errno not in WRITE_REFUSED or target is None:
        return None
    return UserError(
        f"cannot be written ({err.strerror or type(err).__name__}); the file there, if any, is "
        "as it was: free some space (or make the folder writable) and run the command again",
        file=str(target),
    )


# A file name may have 255 bytes, and the temporary one adds 14 (`.`, `.XXXXXXXX.tmp`): a target
# name longer than this is shortened in it, with a hash of the whole name to tell targets apart.
TEMP_STEM_MAX = 200


def temp_stem(name: str) -> str:
    """What the temporary files of the target `name` are named after (`atomic_target`)."""
    if len(name.encode()) <= TEMP_STEM_MAX:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:8]
    return name.encode()[: TEMP_STEM_MAX - 9].decode(errors="ignore") + "~" + digest


def temp_pattern(name: str | None = None) -> re.Pattern[str]:
    """The names `atomic_target` gives the temporary files of the target `name` (of any target
    when None): `.`, `temp_stem(name)`, `.`, mkstemp's 8 random characters, `.tmp`."""
    stem = ".+" if name is None else re.escape(temp_stem(name))
    return re.compile(rf"^\.{stem}\.[a-z0-9_]{{8}}\.tmp$")


@contextmanager
def atomic_target(path: Path) -> Iterator[Path]:
    """A temporary path beside `path` to write to; renamed over `path` when the block ends, so
    readers see the old or the new file, never a half. Named `.NAME.XXXXXXXX.tmp` (a long NAME
    shortened: `temp_stem`), which `remove_stale_temps` sweeps after a kill;
    the file gets the umask's permissions, not mkstemp's 0600. An OSError of a write the disk
    refuses (full, read-only) is raised marked with `target = path`, which `refused_write`
    names."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            dir=path.parent, prefix=f".{temp_stem(path.name)}.", suffix=".tmp"
        )
    except OSError as err:
        if err.errno in WRITE_REFUSED:
            err.target = path  # type: ignore[attr-defined]
        raise
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    except BaseException as err:
        # A folder made read-only meanwhile keeps it: the sweep after a kill takes it then.
        with contextlib.suppress(OSError):
            Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in WRITE_REFUSED:
            err.target = path  # type: ignore[attr-defined]
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file so that readers see the old or the new content, never a half."""
    with atomic_target(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one (the
    umask's permissions, not mkstemp's 0600, so a cache or dataset others read stays readable
    to them)."""
    with atomic_target(path) as tmp:
        tmp.write_bytes(data)


def atomic_save_figure(fig: Figure, path: Path, dpi: int) -> None:
    """Save a matplotlib figure so that readers see the earlier picture or the whole new one,
    never half of one (a kill, a full disk), in the format its suffix names."""
    with atomic_target(path) as tmp:  # named `.tmp`: the format cannot come from its name
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".").lower())


def remove_stale_temps(folder: Path, name: str | None = None, min_age_s: float = 0.0) -> list[Path]:
    """Delete what atomic writes killed before their rename left in `folder` (not below it).

    A kill (SIGKILL, OOM, power) skips the writer's own clean-up, so without this a resumed
    folder keeps a checkpoint-sized temporary file per kill for good. Call it only where no
    other process writes into `folder` at the time, or narrow it: `name`, only the temporary
    files of that target; `min_age_s`, only those last written that long ago (a live write
    takes milliseconds). Returns the files removed, sorted.
    """
    if not folder.is_dir():
        return []
    pattern = temp_pattern(name)
    now = time.time()
    stale = []
    for path in sorted(folder.iterdir()):
        if not pattern.match(path.name):
            continue
        try:
            if path.is_file() and now - path.stat().st_mtime >= min_age_s:
                path.unlink(missing_ok=True)
                stale.append(path)
        except FileNotFoundError:  # renamed or swept by its writer meanwhile
            continue
    return stale


__all__ = [
    "TEMP_STEM_MAX",
    "WRITE_REFUSED",
    "atomic_save_figure",
    "atomic_target",
    "atomic_write_bytes",
    "atomic_write_text",
    "new_file_mode",
    "refused_write",
    "remove_stale_temps",
    "temp_pattern",
    "temp_stem",
]
