"""Parsing JSON text as a user error where it is not: a repeated key, a nesting too deep to
read or an integer too long to convert is named, not dropped or raised as a traceback."""

from __future__ import annotations

import json
import math
import re
import sys
from typing import Any

from sparsekit.errors import UserError


def parse_json(
    text: str, *, file: str, key: str = "", invalid: str = "invalid JSON", expected: str = ""
) -> Any:
    """The value of the JSON `text` read from `file`.

    Args:
        key: the path of the whole value in messages (`sample` for the table sample.json): a
            repeated key is named below it (`sample[3].prev`).
        invalid: how a message calls text that is not JSON.
        expected: what the file should hold, added to the message about text that is not
            JSON (e.g. "give a nuScenes submission: {...}").
    """
    valid = f"; {expected}" if expected else ""
    where = key or None
    if text.startswith("\ufeff"):
        raise UserError(
            f"{invalid}: starts with a byte-order mark (U+FEFF), which JSON does not allow; "
            "save the file as UTF-8 without a BOM",
            file=file,
            key=where,
        )
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as err:
        raise UserError(
            f"{invalid} at line {err.lineno} column {err.colno}: {err.msg}{valid}",
            file=file,
            key=where,
        ) from None
    except _DuplicateKeyError:
        raise UserError(
            "repeated in its object; give each key once (JSON readers keep only the last)",
            file=file,
            key=_first_repeated_key(json.loads(text, object_pairs_hook=_Pairs), key),
        ) from None
    except RecursionError:
        raise UserError(f"{invalid}: nested too deeply to read", file=file, key=where) from None
    except ValueError:  # an integer of more digits than Python converts
        raise UserError(_long_integer(text, invalid), file=file, key=where) from None


class _DuplicateKeyError(Exception):
    """An object of the JSON text repeats a key."""


class _Pairs(list):
    """A JSON object as its (key, value) pairs, repeated keys kept."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        raise _DuplicateKeyError
    return obj


def _first_repeated_key(node: Any, path: str = "") -> str | None:
    """The path (`results.TOKEN[0].size`) of the first repeated key in a tree of `_Pairs`."""
    if isinstance(node, _Pairs):
        seen: set[str] = set()
        for key, _ in node:
            if key in seen:
                return f"{path}.{key}" if path else key
            seen.add(key)
        children = [(f"{path}.{key}" if path else key, value) for key, value in node]
    elif isinstance(node, list):
        children = [(f"{path}[{i}]", value) for i, value in enumerate(node)]
    else:
        return None
    return next(
        (found for at, value in children if (found := _first_repeated_key(value, at))), None
    )


def _long_integer(text: str, invalid: str) -> str:
    """Where `text` holds an integer longer than Python converts, as an error message."""
    limit = sys.get_int_max_str_digits()
    found = re.search(rf"(?<![\w.\"])-?\d{{{limit + 1},}}", text)
    if found is None:  # pragma: no cover - the limit is the only ValueError json.loads raises
        return f"{invalid}: an integer of more than {limit} digits"
    line = text.count("\n", 0, found.start()) + 1
    column = found.start() - (text.rfind("\n", 0, found.start()) + 1) + 1
    digits = len(found.group().lstrip("-"))
    return (
        f"{invalid} at line {line} column {column}: an integer of {digits} digits; at most {limit}"
    )


def fits_a_float(value: float) -> bool:
    """Whether a JSON number converts to a float (an integer beyond 1e308 does not)."""
    try:
        float(value)
    except OverflowError:
        return False
    return True


def finite_number(value: float) -> bool:
    """Whether a JSON number is a finite float (not NaN, infinite or beyond 1e308)."""
    return fits_a_float(value) and math.isfinite(value)
