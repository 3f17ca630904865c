"""Errors meant for people: one line naming the file, the key, the bad value and what is valid."""

from __future__ import annotations

import sys
import sysconfig
import traceback
from pathlib import Path

# Characters that would end the one line (str.splitlines breaks at all of them), written as
# Python escapes: a file name, key or value carrying one (a JSON key "a\nb") stays one line.
_LINE_BREAKS = {c: repr(chr(c))[1:-1] for c in (*range(32), 127, 0x85, 0x2028, 0x2029)}


class UserError(Exception):
    """A mistake in user input: the CLI prints `error: FILE: KEY: message` and exits with 2."""

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None) -> None:
        self.file = file
        self.key = key
        self.message = message
        super().__init__(self.line())

    def line(self) -> str:
        parts = [p for p in (self.file, self.key) if p]
        return ": ".join([*parts, self.message]).translate(_LINE_BREAKS)


class RecipeKeyError(UserError):
    """A recipe value that only the data it names shows to be wrong (a split's scene names):
    raised without a file by code that sees a config, not the recipe's file; the CLI names
    the recipe (or grid) it was given."""


class PluginError(UserError):
    """A strategy plugin that cannot be found, loaded or validated."""


def describe_error(err: BaseException, *, inside: str | None = None) -> str:
    """`Type: message (raised at FILE:LINE)`: an exception from code that is not ours to trust
    (a plugin) as one line, with the innermost frame of its traceback to look at.

    Args:
        inside: a source file whose own frames are not worth naming (the caller's).
    """
    text = f"{type(err).__name__}: {err}"
    frames = traceback.extract_tb(err.__traceback__)
    # The innermost frame of the code that called into a library (torch's `__getattr__` of a
    # module never initialised, a stdlib function handed the wrong type) is the one to look at.
    own = [f for f in frames if not _in_library(f.filename)]
    frame = (own or frames)[-1] if frames else None
    if frame is not None and (
        inside is None or Path(frame.filename).resolve() != Path(inside).resolve()
    ):
        text += f" (raised at {frame.filename}:{frame.lineno})"
    return text


def _in_library(filename: str) -> bool:
    """Whether a source file is the standard library's (not a package installed beside it) or
    torch's, numpy's or scipy's."""
    path = Path(filename).resolve()
    stdlib = Path(sysconfig.get_paths()["stdlib"]).resolve()
    if path.is_relative_to(stdlib):
        parts = path.relative_to(stdlib).parts
        if "site-packages" not in parts and "dist-packages" not in parts:
            return True
    for name in ("torch", "numpy", "scipy"):
        module = sys.modules.get(name)
        origin = getattr(module, "__file__", None) if module is not None else None
        if origin and path.is_relative_to(Path(origin).resolve().parent):
            return True
    return False


def not_utf8(err: UnicodeDecodeError) -> str:
    """Where a file read as UTF-8 is not: `byte 0xe9 at line 2 (byte offset 40) is no UTF-8
    character`, or that it is UTF-16."""
    data = err.object
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "it is UTF-16: it starts with a UTF-16 byte-order mark"
    line = data.count(b"\n", 0, err.start) + 1
    return (
        f"byte 0x{data[err.start]:02x} at line {line} (byte offset {err.start}) is no UTF-8 "
        "character"
    )


def check_out_folder(out: Path) -> None:
    """`--out` names a folder, or nothing yet: not a file, nor a path below one."""
    if out.exists() and not out.is_dir():
        raise UserError("exists and is not a folder; give a folder for --out", file=str(out))
    check_below_folder(out, "a folder for --out")


def check_out_paths(
    out: Path, what: str, files: tuple[str, ...] = (), folders: tuple[str, ...] = ()
) -> None:
    """Nothing in `out` stands where `what` (e.g. "a run") writes: no folder at one of its
    `files`, no file at one of its `folders` (paths relative to `out`). Checked before any
    work, so that a long run does not end in a traceback when it writes its results."""
    for name in folders:
        if (out / name).exists() and not (out / name).is_dir():
            raise UserError(
                f"is a file where {what} makes its {Path(name).name} folder; move it away, or "
                "give a new --out",
                file=str(out / name),
            )
    for name in files:
        if (out / name).is_dir():
            raise UserError(
                f"is a folder where {what} writes its {Path(name).name}; move it away, or give a "
                "new --out",
                file=str(out / name),
            )


def check_below_folder(path: Path, what: str) -> None:
    """`path` can be created: its nearest existing ancestor is a folder, not a file."""
    above = next((p for p in path.absolute().parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise UserError(
            f"lies below {above}, which is a file; give {what} that is not inside a file",
            file=str(path),
        )
