"""results.jsonl: one JSON line per finished run, appended atomically, merged across shards.

A line is written with one `write` of the complete line, then flushed and fsynced, so a run
killed at any moment leaves either its whole line or (at worst) a torn last line, which
readers ignore and the next append cuts away.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from sparsekit.errors import UserError
from sparsekit.recipe import atomic_write_text

RESULTS = "results.jsonl"


def cut_torn_tail(path: Path) -> None:
    """Truncate `path` after its last newline (a line torn by a kill has none)."""
    if not path.exists():
        return
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as f:
            f.truncate(end)
            f.flush()
            os.fsync(f.fileno())


def append_result(path: Path, record: dict[str, Any]) -> None:
    """Append one record as one complete line: a single `write`, then flush and fsync."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cut_torn_tail(path)
    line = (json.dumps(record, sort_keys=True, default=float) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        written = os.write(fd, line)
        if written != len(line):
            raise OSError(f"{path}: short write ({written} of {len(line)} bytes)")
        os.fsync(fd)
    finally:
        os.close(fd)


def read_results(path: Path) -> list[dict[str, Any]]:
    """The records of a results file; a torn last line is ignored, a bad line elsewhere is an
    error (something other than this module wrote there)."""
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8").split("\n")
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):  # the last line, without its newline: torn by a kill
                continue
            raise UserError(
                f"line {number} is not JSON; remove it (results.jsonl holds one JSON object "
                "per line)",
                file=str(path),
            ) from None
        if not isinstance(record, dict) or "run" not in record:
            raise UserError(f"line {number} is not a run record (no 'run')", file=str(path))
        records.append(record)
    return records


def finished_ids(records: list[dict[str, Any]]) -> set[str]:
    """The run ids present in `records`."""
    return {r["run"] for r in records}


def merge_results(sources: list[tuple[str, list[dict[str, Any]]]]) -> list[dict[str, Any]]:
    """Records of several outputs, one per run id, in grid order.

    The same run found twice with the same `config_sha` (a retried shard) keeps the earlier
    finished copy; with different `config_sha`s the outputs are of different grids, an error.

    Args:
        sources: (name for errors, records) per output folder.
    """
    chosen: dict[str, tuple[str, dict[str, Any]]] = {}
    for name, records in sources:
        for record in records:
            run = record["run"]
            if run not in chosen:
                chosen[run] = (name, record)
                continue
            other_name, other = chosen[run]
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
