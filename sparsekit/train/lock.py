"""One process at a time per output folder: a second `train`, `grid` or `grid --merge` into a
folder that another process is writing is refused, not interleaved with it (two resumes of one
run appended every step's line twice to metrics.jsonl; two of one grid ran each run twice and
appended it twice to results.jsonl, and each swept the temporary files the other was writing).
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator
from pathlib import Path

from sparsekit.errors import UserError

try:
    import fcntl
except ImportError:  # not POSIX: folders are not locked
    fcntl = None  # type: ignore[assignment]

# The folders this process holds (resolved path -> [descriptor, depth]): a holder may call code
# that takes the same folder again (a grid publishing its tables) without locking itself out.
_HELD: dict[str, list[int]] = {}


def _close_in_child() -> None:
    """A forked child (a DataLoader worker) inherits the descriptors; closing its copies keeps
    the lock with the parent alone, so that it ends when the parent does, even SIGKILLed,
    while the child lingers (closing a copy does not unlock the parent's)."""
    for fd, _ in _HELD.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_in_child)


@contextlib.contextmanager
def hold_folder(folder: Path, what: str) -> Iterator[None]:
    """Hold `folder` (which must exist) for this process while the block runs; a `UserError`
    where another process holds it. `what` names the work, for the refusal ("a training").

    The lock is the kernel's (`flock` on the folder itself): it leaves no file behind and ends
    with its process, a SIGKILLed one too, so a kill never leaves a folder that refuses its
    resume. Where the file system has no `flock` (some network mounts), the block runs
    unlocked, as before this lock existed.
    """
    key = str(folder.resolve())
    held = _HELD.get(key)
    if held is not None:  # this process holds it already
        held[1] += 1
        try:
            yield
        finally:
            held[1] -= 1
        return
    fd = _lock(folder, what)
    if fd is None:
        yield
        return
    _HELD[key] = [fd, 1]
    try:
        yield
    finally:
        _HELD[key][1] -= 1
        if _HELD[key][1] == 0:
            del _HELD[key]
            os.close(fd)


def _lock(folder: Path, what: str) -> int | None:
    """A descriptor of `folder` holding its exclusive `flock`; None where the system has none."""
    if fcntl is None:
        return None
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        os.close(fd)
        if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            return None  # no flock on this file system
        raise UserError(
            f"another process is running {what} in this folder now; two at once would "
            "interleave their writes: wait for it to end (or stop it) and run again, or give "
            "a new --out",
            file=str(folder),
        ) from None
    return fd
