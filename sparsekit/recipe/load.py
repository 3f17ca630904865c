"""Reading recipes: TOML files, `base` chains merged deeply, `--set` overrides."""

from __future__ import annotations

import json
import re
import stat
import tomllib
from pathlib import Path
from typing import Any

from sparsekit.errors import UserError, not_utf8
from sparsekit.recipe.validate import BARE_KEY
from sparsekit.train.config import CHECKPOINT_KEYS


def read_toml(path: Path) -> dict[str, Any]:
    """One TOML file as a table; missing files and syntax errors are user errors."""
    special = special_file(path)
    if special is not None:
        raise UserError(
            f"is {special}, not a file; give the path of a UTF-8 TOML file", file=str(path)
        )
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(
            "file not found; give the path of an existing TOML file", file=str(path)
        ) from None
    except UnicodeDecodeError as err:
        raise UserError(
            f"cannot read (UnicodeDecodeError); give a UTF-8 TOML file ({not_utf8(err)})",
            file=str(path),
        ) from None
    except (IsADirectoryError, PermissionError) as err:
        raise UserError(
            f"cannot read ({err.__class__.__name__}); give a UTF-8 TOML file", file=str(path)
        ) from None
    except OSError as err:  # a name too long, a symlink loop
        raise UserError(
            f"cannot read ({err.strerror or err}); give the path of a UTF-8 TOML file",
            file=str(path),
        ) from None
    if text.startswith("\ufeff"):
        raise UserError(
            "starts with a byte-order mark (U+FEFF), which TOML does not allow; save the file "
            "as UTF-8 without a BOM",
            file=str(path),
        )
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"TOML syntax error: {err}; fix the syntax there", file=str(path)) from None
    except RecursionError:
        raise UserError(
            "TOML nested too deeply to read; a recipe nests tables and arrays a few levels deep",
            file=str(path),
        ) from None


def special_file(path: Path) -> str | None:
    """What `path` is when it exists but is neither a regular file nor a folder (a FIFO, which
    reading would wait on for ever, or a device or socket); None otherwise."""
    try:
        mode = path.stat().st_mode
    except (OSError, ValueError):  # missing, a loop, a NUL: reading names why
        return None
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO) or a process substitution"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return None


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over` on top of `base`: tables merge key by key, everything else is replaced."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def anchor_paths(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    """`[train] init` and `backbone_init`, where this file sets them relative, made absolute
    against `folder` (the file's own), so a base file's weights path means the same from every
    recipe built on it."""
    train = data.get("train")
    if not isinstance(train, dict):
        return data
    anchored = dict(train)
    for key in CHECKPOINT_KEYS:
        path = train.get(key)
        if (
            isinstance(path, str)
            and path
            and not path.startswith("~")
            and not Path(path).is_absolute()
        ):
            anchored[key] = str(folder / path)
    return {**data, "train": anchored}


def resolve_chain(path: Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A recipe with its `base` chain merged in (the base first, this file on top).

    `base` (and `[train] init`, `backbone_init`) are paths relative to the file that names
    them. Cycles are rejected.
    """
    special = special_file(path)
    if special is not None:  # before resolving: /dev/fd/N resolves to a name that is no file
        raise UserError(
            f"is {special}, not a file; give the path of a UTF-8 TOML file", file=str(path)
        )
    try:
        path = path.resolve()
    except (OSError, RuntimeError) as err:  # Python 3.11 raises RuntimeError at a symlink loop
        raise UserError(
            f"cannot be resolved ({err}); give the path of a TOML file", file=str(path)
        ) from None
    if path in _seen:
        chain = " -> ".join(p.name for p in (*_seen, path))
        raise UserError(
            f"base cycle {chain}; a recipe cannot inherit from itself",
            file=str(_seen[-1]),
            key="base",
        )
    data = anchor_paths(read_toml(path), path.parent)
    if not data:
        # Every key at its default is the paper's ViT-B at 320x800: never what an empty (or
        # truncated) file meant.
        raise UserError(
            "holds no keys; a recipe names at least its base (e.g. base = "
            '"recipes/base/tiny.toml") or its [model] and [data]',
            file=str(path),
        )
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise UserError(
            f"got {base!r}; expected a relative path string", file=str(path), key="base"
        )
    base_path = path.parent / base
    what = file_state(base_path)
    if what != "file":
        raise UserError(
            f"base file {base!r} {what} (looked at {base_path}); give the path of a TOML file "
            "relative to this recipe",
            file=str(path),
            key="base",
        )
    return deep_merge(resolve_chain(base_path, (*_seen, path)), data)


def recipe_files(path: Path) -> list[Path]:
    """The recipe file and the bases it chains to, the recipe first (a chain that
    `resolve_chain` has read: it holds no cycle and every base exists)."""
    files = [Path(path)]
    while isinstance(base := read_toml(files[-1]).get("base"), str) and len(files) < 1000:
        files.append(files[-1].parent / base)
    return files


def file_setting(path: Path, key: str) -> Path | None:
    """The file of `path`'s base chain (the recipe first) whose own table sets `key` (a dotted
    TOML path, `[i]` indices dropped), or sets a value where `key` goes through a table; None
    where no file does (a default, a preset's value, or a key naming two fields)."""
    try:
        nested: Any = tomllib.loads(re.sub(r"\[\d+\]", "", key) + " = 0")
    except tomllib.TOMLDecodeError:
        return None
    parts: list[str] = []
    while isinstance(nested, dict):
        part, nested = next(iter(nested.items()))
        parts.append(part)
    for file in recipe_files(path):
        value: Any = read_toml(file)
        for part in parts:
            if not isinstance(value, dict) or part not in value:
                break
            value = value[part]
        else:
            return file
        if not isinstance(value, dict):  # a scalar where the key needs a table
            return file
    return None


def file_state(path: Path) -> str:
    """`file`, `is a folder`, `not found`, a link to nothing, or why `path` cannot be looked at
    (a name too long for the file system), as the error that names `path` says it."""
    try:
        if path.is_file():
            return "file"
        if path.is_dir():
            return "is a folder"
        if path.is_symlink():  # is_file follows links: a dangling one or a loop reads as missing
            return "is a symbolic link to nothing (dangling, or a loop)"
        special = special_file(path)
        return f"is {special}, not a file" if special else "not found"
    except OSError as err:
        return f"cannot be looked at ({err.strerror or err})"


def parse_override(text: str) -> tuple[list[str], Any]:
    """`key.path=value` as (path, value); the value is read as TOML, else as a plain string."""
    key, sep, raw = text.partition("=")
    keys = [k.strip() for k in key.split(".")]
    if not sep or not all(keys):
        raise UserError(f"{text!r} is not KEY=VALUE; write e.g. strategy.tkr=0.3", file="--set")
    odd = next((k for k in keys if not BARE_KEY.fullmatch(k)), None)
    if odd is not None:
        # Quotes are not read as TOML's: `"train.steps"=3` would set a key named `"train`.
        raise UserError(
            f"{text!r}: {odd!r} is no recipe key; write KEY as unquoted names of letters, "
            "digits, _ and - joined by dots, e.g. strategy.tkr=0.3",
            file="--set",
        )
    if not raw.strip():
        # Most often an unset shell variable; an empty string is written as a TOML string.
        raise UserError(
            f"{text!r} has no value; write {key.strip()}=VALUE ({key.strip()}='' for an empty "
            "string)",
            file="--set",
        )
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        if raw.strip()[0] in "[{\"'":
            # Meant as an array, table or quoted string: read as plain text it would be set
            # silently, brackets and quotes included.
            raise UserError(
                f"{text!r}: the value starts like a TOML array, table or string but is not "
                "valid TOML; close its brackets and quotes, or quote a string that starts with "
                "one (KEY='[...')",
                file="--set",
            ) from None
        value = raw.strip()
    except RecursionError:
        raise UserError(
            f"{key.strip()}=...: the value is nested too deeply to read; give a value a few "
            "levels deep",
            file="--set",
        ) from None
    return keys, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """The recipe table with each `--set key.path=value` applied in order. A table value merges
    into the table there key by key, as a recipe's table merges into its base's
    (`--set 'train={steps=3, lr=1e-3}'` sets two keys and keeps the recipe's `init`)."""
    out = deep_merge({}, data)
    for text in overrides:
        keys, value = parse_override(text)
        table = out
        for i, key in enumerate(keys[:-1]):
            nxt = table.setdefault(key, {})
            if not isinstance(nxt, dict):
                raise UserError(
                    f"{'.'.join(keys[: i + 1])} is not a table; cannot set {text!r}",
                    file="--set",
                    key=".".join(keys),
                )
            table[key] = nxt = dict(nxt)
            table = nxt
        current = table.get(keys[-1])
        if isinstance(value, dict) and isinstance(current, dict):
            value = deep_merge(current, value)
        table[keys[-1]] = value
    return out


def flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables as dotted keys: `{"tokens": {"layers": [1]}}` -> `{"tokens.layers": [1]}`."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def toml_value(value: Any) -> str:
    """A value as TOML writes it inline (what `--set` reads back)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    return repr(value)
