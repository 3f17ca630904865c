"""Tables of a grid's results: per-run CSV, and Markdown shaped like the paper's Tables 4 and 5.

With several seeds every number is `mean ± std` (sample standard deviation over seeds), so a
difference smaller than the noise is visibly so.
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sparsekit.atomic import atomic_write_text
from sparsekit.grid.results import METRICS
from sparsekit.recipe.load import flatten

# Accuracy columns of Table 4 after NDS and mAP, as evaluate() names them.
RELEVANCE_METRICS = ("NDS_RM", "mAP_RA", "NDS_RA")


@dataclass
class RowSummary:
    """One grid row over its seeds: the per-seed values of every tabulated quantity."""

    row: str
    strategy: str
    tkr: float
    note: str
    reference: bool | None  # None: the records predate the runner's `reference` flag
    switches: dict[str, Any]
    seeds: list[int] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=dict)

    def mean(self, key: str) -> float | None:
        got = self.values.get(key, [])
        return statistics.fmean(got) if got else None


def run_values(record: dict[str, Any]) -> dict[str, float]:
    """The tabulated quantities of one run record (metrics, keep ratios, speed); a metric the
    run has no data for (null, or NaN as the evaluation leaves it) is left out, as a missing one."""
    metrics = record.get("metrics", {})
    bench = record.get("bench") or {}
    out = {
        k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)
    }
    if bench:
        out["latency_ms"] = float(bench["latency_ms"]["total"])
        out["fps"] = 1000.0 / out["latency_ms"] if out["latency_ms"] > 0 else 0.0
        out["speedup"] = float(bench["speedup"])
        out["dense_latency_ms"] = float(bench["dense_latency_ms"]["total"])
        out["gflops"] = float(bench["gflops"]["total"])
    return out


def summarize(records: list[dict[str, Any]]) -> list[RowSummary]:
    """Records grouped by row, in grid order."""
    rows: dict[str, RowSummary] = {}
    for record in sorted(records, key=lambda r: (r.get("row_index", 0), r.get("seed", 0))):
        strategy = record.get("strategy", {})
        summary = rows.get(record["row"])
        if summary is None:
            summary = rows[record["row"]] = RowSummary(
                row=record["row"],
                strategy=strategy.get("name", "dense"),
                tkr=float(strategy.get("tkr", 1.0)),
                note=record.get("note", ""),
                reference=record.get("reference"),
                switches=flatten(strategy),
            )
        summary.seeds.append(record.get("seed", 0))
        for key, value in run_values(record).items():
            summary.values.setdefault(key, []).append(value)
    return list(rows.values())


def mean_std(values: list[float], digits: int = 4) -> str:
    """`mean ± std` (sample std over seeds) with `digits` decimals; the mean alone for one."""
    if not values:
        return "—"
    mean = statistics.fmean(values)
    if len(values) < 2:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def relative_change(value: float | None, reference: float | None) -> str:
    """`(value - reference) / reference` in percent with its sign, e.g. `-1.2%`."""
    if value is None or reference is None or reference == 0:
        return "n/a"
    return f"{100.0 * (value - reference) / reference:+.1f}%"


def reference_row(rows: list[RowSummary]) -> RowSummary | None:
    """The row relative changes refer to: the one the runner marked. Records that predate the
    mark fall back to the first dense row; marked records without a marked row among them (a
    shard's own tables, without the reference's runs) have none: another dense row is not it."""
    marked = [r for r in rows if r.reference]
    if not marked and any(r.reference is None for r in rows):
        marked = [r for r in rows if r.strategy == "dense"]
    return marked[0] if marked else None


def markdown_table(head: list[str], body: list[list[str]]) -> str:
    """A GitHub Markdown table."""
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(map(_escaped, cells)) + " |" for cells in body]
    return "\n".join(lines)


def _escaped(cell: str) -> str:
    """A cell that stays one cell: a row's note may hold `|` or line breaks."""
    return " ".join(cell.replace("|", "\\|").split())


def table4(rows: list[RowSummary]) -> str:
    """The matched-keep-ratio comparison: accuracy with relative change, speed with speed-up.

    MKR is the mean fraction of tokens the backbone's blocks processed; token recall the same
    mean over the tokens under the target boxes' centres (above MKR: the strategy keeps objects).
    """
    ref = reference_row(rows)
    head = ["row", "strategy", "TKR", "MKR", "token recall", "NDS", "mAP", *RELEVANCE_METRICS,
            "latency ms", "FPS", "speed-up"]  # fmt: skip
    body = []
    for r in rows:
        cells = [r.row, r.strategy, f"{r.tkr:g}"]
        cells += [mean_std(r.values.get(k, []), 2) for k in ("mkr", "token_recall")]
        for key in ("NDS", "mAP"):
            cell = mean_std(r.values.get(key, []))
            if ref is not None and r is not ref:
                cell += f" ({relative_change(r.mean(key), ref.mean(key))})"
            cells.append(cell)
        cells += [mean_std(r.values.get(k, [])) for k in RELEVANCE_METRICS]
        cells += [
            mean_std(r.values.get("latency_ms", []), 1),
            mean_std(r.values.get("fps", []), 2),
            _speedup(r.values.get("speedup", [])),
        ]
        body.append(cells)
    return markdown_table(head, body)


def _speedup(values: list[float]) -> str:
    if not values:
        return "—"
    text = mean_std(values, 2)
    mean, _, std = text.partition(" ± ")
    return f"{mean}x ± {std}" if std else f"{mean}x"


def ablation_switches(rows: list[RowSummary]) -> dict[str, list[str]]:
    """Per strategy, the `[strategy]` keys other than name and TKR that differ between its
    rows (the design switches of an ablation); strategies without any are left out."""
    out: dict[str, list[str]] = {}
    for strategy in dict.fromkeys(r.strategy for r in rows):
        group = [r for r in rows if r.strategy == strategy]
        keys = sorted({k for r in group for k in r.switches} - {"name", "tkr"})
        varying = [k for k in keys if len({repr(r.switches.get(k)) for r in group}) > 1]
        if varying:
            out[strategy] = varying
    return out


def table5(rows: list[RowSummary]) -> str:
    """The design ablation: one table per strategy whose rows differ in switches, with the
    switches as columns and accuracy, led by the reference row (the paper's "None" line, its
    switches `—`) where that is of another strategy; empty when no strategy has such rows."""
    parts = []
    ref = reference_row(rows)
    for strategy, keys in ablation_switches(rows).items():
        group = [r for r in rows if r.strategy == strategy]
        if ref is not None and ref.strategy != strategy:
            group = [ref, *group]
        head = ["row", "note", "TKR", *keys, "mAP", "NDS", "mAP_RA", "NDS_RA"]
        body = [
            [r.row, r.note, f"{r.tkr:g}", *(_cell(r.switches.get(k)) for k in keys)]
            + [mean_std(r.values.get(m, [])) for m in ("mAP", "NDS", "mAP_RA", "NDS_RA")]
            for r in group
        ]
        parts.append(f"**{strategy}**\n\n" + markdown_table(head, body))
    return "\n\n".join(parts)


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "✓" if value else "✗"
    return "—" if value is None else str(value)


def markdown_report(records: list[dict[str, Any]], title: str) -> str:
    """results.md: how the numbers were made, Table 4, and Table 5 where there are switches."""
    rows = summarize(records)
    seeds = sorted({s for r in rows for s in r.seeds})
    bench: dict[str, Any] = next((r["bench"] for r in records if r.get("bench")), {})
    untimed = sum(1 for r in records if not r.get("bench"))
    ref = reference_row(rows)
    lines = [
        f"# {title}",
        "",
        f"{len(records)} runs, {len(rows)} rows, seeds {seeds}"
        + (
            "; every number is mean ± std over seeds (the sample standard deviation, n - 1; a "
            "number alone is of one seed)."
            if len(seeds) > 1
            else "."
        ),
        f"Relative changes against `{ref.row}`."
        if ref
        else "No reference row among these runs (the grid's `reference`, else its first dense "
        "row): no relative changes.",
    ]
    if bench:
        lines.append(
            f"Speed on the benchmark preset: batch 1, {_timing(bench)}; speed-up against the "
            "dense timed in the same call"
            + (f"; {untimed} runs not timed (bench.seeds)." if untimed else ".")
        )
    elif records:
        lines.append("No run timed (bench.seeds): no speed figures.")
    tables = [table4(rows), table5(rows)]
    if any("—" in t for t in tables):
        lines.append(
            "—: no value (no run of the row timed, or with data for the metric; a switch the "
            "row's strategy lacks)."
        )
    lines += ["", "## Accuracy and speed (Table 4)", "", tables[0], ""]
    if tables[1]:
        lines += ["## Design ablation (Table 5)", "", tables[1], ""]
    return "\n".join(lines)


def _timing(bench: dict[str, Any]) -> str:
    """How a run was timed, from what its bench record holds (older records lack some)."""
    repeats, threads, device = (bench.get(k) for k in ("repeats", "threads", "device"))
    text = "median of " + (f"{repeats} " if repeats is not None else "")
    text += f"interleaved repeat{'s' * (repeats != 1)} with dense in the same process"
    if threads is not None:
        text += f", {threads} thread{'s' * (threads != 1)}"
    return text + (f", device {device}" if device is not None else "")


CSV_FIELDS = ("run", "row", "seed", "strategy", "tkr", "note")
# Columns every results.csv has, where no run has a value for them too (none timed, a metric
# null throughout), so that a script reading the file finds them.
CSV_VALUES = (*METRICS, "latency_ms", "fps", "speedup", "dense_latency_ms", "gflops",
              "latency_ms.backbone", "latency_ms.decoder", "seconds.train", "seconds.eval",
              "seconds.bench", "seconds.total")  # fmt: skip


def csv_rows(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat dict per run: identity, the row's strategy keys, metrics, speed, wall times."""
    out = []
    for r in records:
        strategy = r.get("strategy", {})
        flat: dict[str, Any] = {
            "run": r["run"],
            "row": r["row"],
            "seed": r.get("seed"),
            "strategy": strategy.get("name", "dense"),
            "tkr": strategy.get("tkr", 1.0),
            "note": r.get("note", ""),
        }
        flat.update(
            {f"strategy.{k}": v for k, v in flatten(strategy).items() if k not in ("name", "tkr")}
        )
        flat.update(run_values(r))
        bench = r.get("bench") or {}
        if bench:
            flat.update(
                {f"latency_ms.{k}": bench["latency_ms"][k] for k in ("backbone", "decoder")}
            )
            flat["dense_latency_ms"] = bench["dense_latency_ms"]["total"]
        flat.update({f"seconds.{k}": v for k, v in r.get("seconds", {}).items()})
        out.append(flat)
    return out


def csv_text(records: list[dict[str, Any]]) -> str:
    """results.csv: one line per run; identity, the strategy keys (first-seen order), metrics,
    speed and wall times, then any other value a record holds; empty cells where a run has none."""
    rows = csv_rows(records)
    seen = list(dict.fromkeys(k for row in rows for k in row))
    switches = [k for k in seen if k.startswith("strategy.")]
    fields = list(dict.fromkeys([*CSV_FIELDS, *switches, *CSV_VALUES, *seen]))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _csv_value(v) for k, v in row.items()})
    return buffer.getvalue()


def _csv_value(value: Any) -> Any:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else value


def write_tables(records: list[dict[str, Any]], out: Path, title: str) -> tuple[Path, Path]:
    """Write results.csv and results.md into `out`; returns their paths."""
    csv_path, md_path = out / "results.csv", out / "results.md"
    atomic_write_text(csv_path, csv_text(records))
    atomic_write_text(md_path, markdown_report(records, title) + "\n")
    return csv_path, md_path
