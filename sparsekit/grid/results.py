"""results.jsonl: one JSON line per finished run, appended atomically, merged across shards.

A line is written with one `write` of the complete line, then flushed and fsynced, so a run
killed at any moment leaves either its whole line or (at worst) a torn last line, which
readers ignore and the next append cuts away.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from sparsekit.atomic import WRITE_REFUSED, atomic_write_text
from sparsekit.errors import UserError
from sparsekit.strict_json import finite_number, fits_a_float

RESULTS = "results.jsonl"


def cut_torn_tail(path: Path) -> None:
    """Truncate `path` after its last newline (a line torn by a kill has none); a complete
    record that only lacks its newline (a hand-edited file) gets the newline instead."""
    if not path.is_file():
        return
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end == len(data):
        return
    try:
        whole = isinstance(json.loads(data[end:]), dict)
    except (ValueError, RecursionError):  # JSONDecodeError, bytes that are not UTF-8, ...
        whole = False
    with open(path, "r+b") as f:
        if whole:
            f.seek(0, os.SEEK_END)
            f.write(b"\n")
        else:
            f.truncate(end)
        f.flush()
        os.fsync(f.fileno())


def append_result(path: Path, record: dict[str, Any]) -> None:
    """Append one record as one complete line: a single `write`, then flush and fsync."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cut_torn_tail(path)
    line = (json.dumps(record, sort_keys=True, default=float) + "\n").encode()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            written = os.write(fd, line)
            if written != len(line):  # a disk that filled up mid-line refuses the rest
                os.write(fd, line[written:])  # raises ENOSPC then, rather than short again
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as err:  # a torn line is cut by the next append, and the run done again
        if err.errno not in WRITE_REFUSED:
            raise
        raise UserError(
            f"cannot be written ({err.strerror}); the runs finished before are kept in it: free "
            "some space (or make the folder writable) and continue with --resume",
            file=str(path),
        ) from None


def read_results(path: Path) -> list[dict[str, Any]]:
    """The records of a results file; a torn last line is ignored, a bad line elsewhere is an
    error (something other than this module wrote there)."""
    if not path.exists():
        return []
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(
            f"cannot read ({err.__class__.__name__}); results.jsonl is a UTF-8 file of one JSON "
            "object per line, written by `sparsekit grid`",
            file=str(path),
        ) from None
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (ValueError, RecursionError) as err:  # also an integer too long, nesting too deep
            torn = isinstance(err, json.JSONDecodeError) and number == len(lines)
            if torn:  # the last line, without its newline: torn by a kill
                continue
            raise UserError(
                f"line {number} is not JSON; remove it (results.jsonl holds one JSON object "
                "per line)",
                file=str(path),
            ) from None
        check_record(record, f"line {number}", str(path))
        records.append(record)
    return records


# The fields the tables read (dotted: inside an object), and the types they must have where
# present.
RECORD_FIELDS: dict[str, tuple[type, ...]] = {
    "run": (str,),
    "row": (str,),
    "grid": (str,),
    "row_index": (int,),
    "seed": (int,),
    "strategy": (dict,),
    "strategy.name": (str,),
    "strategy.tkr": (int, float),
    "metrics": (dict,),
    "bench": (dict, type(None)),
    "note": (str,),
    "reference": (bool,),
    "seconds": (dict,),
    "config_sha": (str,),
    "finished_at": (str,),
}
REQUIRED_FIELDS = ("run", "row")
# What the tables read of a timed run's `bench` (one that is not null or empty): numbers.
BENCH_NUMBERS = (
    "latency_ms.total",
    "latency_ms.backbone",
    "latency_ms.decoder",
    "dense_latency_ms.total",
    "speedup",
    "gflops.total",
)
# Those a table or the frontier divides by (a latency, a speed-up); the others may be 0.
POSITIVE_BENCH_NUMBERS = ("latency_ms.total", "dense_latency_ms.total", "speedup")
# The metrics a run record holds: each a fraction, NaN where a run has no data for it.
METRICS = ("mAP", "NDS", "mAP_RA", "NDS_RA", "mAP_RM", "NDS_RM", "mkr", "token_recall",
           "query_keep")  # fmt: skip


def _field(record: dict[str, Any], path: str) -> tuple[str, bool, Any]:
    """How far the dotted `path` reaches into `record`: the path to the last value found on
    the way (shorter than `path` where a value on it is not an object), whether anything was
    found, and that value."""
    value: Any = record
    keys = path.split(".")
    for i, key in enumerate(keys):
        if not isinstance(value, dict):
            return ".".join(keys[:i]), True, value
        if key not in value:
            return path, False, None
        value = value[key]
    return path, True, value


def _type_names(types: tuple[type, ...]) -> str:
    names = {type(None): "null", int: "an integer", float: "a number", str: "a string"}
    names |= {bool: "true or false", dict: "an object"}
    if set(types) == {int, float}:
        return "a number"
    return " or ".join(names.get(t, t.__name__) for t in types)


def check_record(record: Any, where: str, file: str) -> None:
    """A run record as `sparsekit grid` writes it: an object with `run` and `row`, and the
    fields the tables read of the right type (a timed run's speed numbers all there)."""
    if not isinstance(record, dict):
        raise UserError(f"{where} is not a run record (a JSON object)", file=file)
    missing = [k for k in REQUIRED_FIELDS if k not in record]
    if missing:
        raise UserError(f"{where} is not a run record (no {missing[0]!r})", file=file)
    for key, types in RECORD_FIELDS.items():
        reached, found, value = _field(record, key)
        if (
            found
            and reached == key
            and (not isinstance(value, types) or (isinstance(value, bool) and bool not in types))
        ):
            raise UserError(
                f"{where}: {key} is {value!r}; a run record has {_type_names(types)} there",
                file=file,
            )
        if found and reached == key and float in types and not finite_number(value):
            raise UserError(
                f"{where}: {key} is {value!r}; a run record has a finite number there",
                file=file,
            )
    metrics = record.get("metrics")
    for key, value in metrics.items() if isinstance(metrics, dict) else ():
        if value is not None and (
            not isinstance(value, int | float) or isinstance(value, bool) or not fits_a_float(value)
        ):
            raise UserError(
                f"{where}: metrics.{key} is {value!r}; a run record has a number there (or "
                "null where a run has none)",
                file=file,
            )
        if key in METRICS and value is not None and not (0 <= value <= 1 or math.isnan(value)):
            raise UserError(
                f"{where}: metrics.{key} is {value!r}; a run record has a fraction in [0, 1] "
                "there (NaN or null where a run has none)",
                file=file,
            )
    if not record.get("bench"):
        return
    for key in BENCH_NUMBERS:
        reached, found, value = _field(record["bench"], key)
        if (
            not found
            or not isinstance(value, (int, float))
            or isinstance(value, bool)
            or not finite_number(value)
        ):
            got = f"is {value!r}" if found else "is missing"
            valid = "a finite number" if reached == key else "an object"
            raise UserError(
                f"{where}: bench.{reached} {got}; a timed run record has {valid} there "
                "(or bench null for an untimed run)",
                file=file,
            )
        positive = key in POSITIVE_BENCH_NUMBERS
        if value < 0 or (positive and value == 0):
            valid = "a number > 0" if positive else "a number >= 0"
            raise UserError(
                f"{where}: bench.{key} is {value!r}; a timed run record has {valid} there",
                file=file,
            )


def finished_records(path: Path) -> list[dict[str, Any]]:
    """The records of a grid's own results file, one per run: a run whose line is there twice
    (two results files joined by hand) is tabulated once, as `--merge` keeps it, not as two
    seeds."""
    return merge_results([(str(path), read_results(path))])


def merge_results(sources: list[tuple[str, list[dict[str, Any]]]]) -> list[dict[str, Any]]:
    """Records of several outputs, one per run id, in grid order.

    The same run found twice with the same `config_sha` (a retried shard) keeps the earlier
    finished copy; with different `config_sha`s the outputs are of different grids, an error,
    as are records of different `grid` names.

    Args:
        sources: (name for errors, records) per output folder.
    """
    chosen: dict[str, tuple[str, dict[str, Any]]] = {}
    first_grid: tuple[str, dict[str, Any]] | None = None
    for name, records in sources:
        for record in records:
            run = record["run"]
            if record.get("grid") is not None:
                first_grid = first_grid or (name, record)
                other_name, other = first_grid
                if record["grid"] != other["grid"]:
                    raise UserError(
                        f"run {run!r} is of grid {record['grid']!r}, run {other['run']!r} of "
                        f"{other_name} of grid {other['grid']!r}; merge the shards of one grid",
                        file=name,
                        key=run,
                    )
            if run not in chosen:
                chosen[run] = (name, record)
                continue
            other_name, other = chosen[run]
            if other.get("config_sha") != record.get("config_sha") and other_name == name:
                raise UserError(
                    f"run {run!r} is there twice, of two configurations (config "
                    f"{other.get('config_sha')} and {record.get('config_sha')}); keep the line of "
                    "the configuration the grid runs, and remove the other",
                    file=name,
                    key=run,
                )
            if other.get("config_sha") != record.get("config_sha"):
                raise UserError(
                    f"run {run!r} differs between {other_name} and {name} (config "
                    f"{other.get('config_sha')} vs {record.get('config_sha')}); merge outputs "
                    "of one grid, or rename a row",
                    file=name,
                    key=run,
                )
            if record.get("finished_at", "") < other.get("finished_at", ""):
                chosen[run] = (name, record)
    return sort_records([record for _, record in chosen.values()])


def sort_records(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Grid order: rows as listed, then seeds."""
    return sorted(records, key=lambda r: (r.get("row_index", 0), r.get("seed", 0), r["run"]))


def write_results(path: Path, records: list[dict[str, Any]]) -> None:
    """Replace a results file with `records` (for merged outputs), atomically."""
    text = "".join(json.dumps(r, sort_keys=True, default=float) + "\n" for r in records)
    atomic_write_text(path, text)
