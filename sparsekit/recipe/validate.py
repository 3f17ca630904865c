"""Build typed config dataclasses from TOML tables, with errors that say what would be valid."""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin

from sparsekit.errors import UserError, describe_error

T = TypeVar("T")

# A key TOML writes unquoted; every recipe key is one.
BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
# TOML integers are 64-bit signed; a longer one cannot be written back or reach torch.
INT_RANGE = (-(2**63), 2**63 - 1)


def build(cls: type[T], data: dict[str, Any], *, file: str, prefix: str = "") -> T:
    """An instance of dataclass `cls` from a mapping, checked key by key.

    Unknown keys are rejected with the nearest valid one; values are checked against the field
    types; afterwards the instance's own `validate()` (if any) checks ranges.

    Args:
        cls: the config dataclass.
        data: the TOML table.
        file: the recipe file, named in errors.
        prefix: the dotted path of this table in the recipe, named in errors.
    """
    if not isinstance(data, dict):
        raise UserError(f"expected a table, got {_describe(data)}", file=file, key=prefix or None)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{prefix}.{toml_key(key)}" if prefix else toml_key(key)
        if key not in fields:
            raise UserError(_unknown(key, list(fields)), file=file, key=path)
        values[key] = _convert(hints[key], value, file=file, path=path)
    missing = [
        name
        for name, f in fields.items()
        if name not in values
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        key = f"{prefix}.{missing[0]}" if prefix else missing[0]
        raise UserError("required key is missing", file=file, key=key)
    instance = cls(**values)
    check = getattr(instance, "validate", None)
    if callable(check):
        try:
            check()
        except (ValueError, AssertionError) as err:  # an assert is a check too (a plugin's)
            key, message = keyed_message(err)
            full = ".".join(p for p in (prefix, key) if p)
            raise UserError(message, file=file, key=full or None) from None
        except Exception as err:  # a check that breaks (a plugin's): where, not a traceback
            raise UserError(
                f"validate() failed: {describe_error(err)}", file=file, key=prefix or None
            ) from None
    return instance


KEY_PATH = re.compile(r"[A-Za-z_][\w.]*")


def keyed_message(err: BaseException) -> tuple[str, str]:
    """A check's `"KEY: what is wrong"` as (KEY, what is wrong); ("", the text) where the text
    before the first `: ` is no key path (a sentence that has a colon in it, or none)."""
    key, _, message = str(err).partition(": ")
    if message and KEY_PATH.fullmatch(key):
        return key, message
    return "", str(err)


def toml_key(key: str) -> str:
    """`key` as TOML writes it in a dotted path: bare, or quoted where it holds a dot, a space
    or nothing (`"train.steps"` is one key, not `train.steps`)."""
    return key if BARE_KEY.fullmatch(key) else json.dumps(key, ensure_ascii=False)


def _unknown(key: str, valid: list[str]) -> str:
    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    hint = f"did you mean {near[0]!r}? " if near else ""
    return f"unknown key; {hint}valid keys: {', '.join(sorted(valid))}"


def _describe(value: Any) -> str:
    kind = {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(type(value))
    return f"{kind or type(value).__name__} {value!r}" if not isinstance(value, dict) else "a table"


_PLURALS = {int: "integers", float: "numbers", str: "strings", bool: "booleans"}


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (list, tuple):
        args = [a for a in get_args(tp) if a is not Ellipsis]
        if origin is tuple and args and Ellipsis not in get_args(tp):
            return f"an array of {len(args)} values, each {_type_name(args[0])}"
        if not args:
            return "an array"
        plural = _PLURALS.get(args[0])
        return f"an array of {plural}" if plural else f"an array, each item {_type_name(args[0])}"
    if origin is dict:
        return "a table"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


class _WrongType(UserError):
    """A value of another type than its field's (not one of the right type out of range)."""


def _convert(tp: Any, value: Any, *, file: str, path: str) -> Any:
    def wrong() -> UserError:
        return _WrongType(f"got {_describe(value)}; expected {_type_name(tp)}", file=file, key=path)

    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in get_args(tp) if a is not type(None)]
        for option in options:
            try:
                return _convert(option, value, file=file, path=path)
            except _WrongType:  # another option may take it; an option of the value's type
                continue  # that refuses it (NaN for a number) says why, and is raised
        raise wrong()
    if origin is Literal:
        if value not in get_args(tp) or isinstance(value, bool) != any(
            isinstance(a, bool) for a in get_args(tp)
        ):
            raise wrong()
        return value
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise wrong()
        args = get_args(tp)
        if origin is tuple and args and Ellipsis not in args and len(value) != len(args):
            raise wrong()
        item_tp = args[0] if args else Any
        items = [_convert(item_tp, v, file=file, path=f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise wrong()
        item_tp = get_args(tp)[1] if get_args(tp) else Any
        return {k: _convert(item_tp, v, file=file, path=f"{path}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return build(tp, value, file=file, prefix=path)  # type: ignore[arg-type]
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise wrong()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong()
        if not INT_RANGE[0] <= value <= INT_RANGE[1]:
            raise UserError(
                f"{value} does not fit a 64-bit integer; use a value in [-2^63, 2^63)",
                file=file,
                key=path,
            )
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong()
        if not math.isfinite(value):
            raise UserError(f"got {value}; expected a finite number", file=file, key=path)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise wrong()
        if "\0" in value:
            # No path can hold one (the OS refuses it), and no other string needs one.
            raise UserError(
                f"got {value!r}, which holds a NUL character; remove it", file=file, key=path
            )
        return value
    raise UserError(f"unsupported config type {tp!r}", file=file, key=path)


def to_table(instance: Any) -> dict[str, Any]:
    """A dataclass as a TOML-ready table (None values left out, tuples as arrays)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {
                f.name: plain(getattr(v, f.name))
                for f in dataclasses.fields(v)
                if getattr(v, f.name) is not None
            }
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items() if x is not None}
        return v

    return plain(instance)
