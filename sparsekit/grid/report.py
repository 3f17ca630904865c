"""Tables of a grid's results: per-run CSV, and Markdown shaped like the paper's Tables 4 and 5.

With several seeds every number is `mean ± std` (sample standard deviation over seeds), so a
difference smaller than the noise is visibly so.
"""

from __future__ import annotations

import csv
import io
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sparsekit.recipe import atomic_write_text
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
    reference: bool
    switches: dict[str, Any]
    seeds: list[int] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=dict)

    def mean(self, key: str) -> float | None:
        got = self.values.get(key, [])
        return statistics.fmean(got) if got else None


def run_values(record: dict[str, Any]) -> dict[str, float]:
    """The tabulated quantities of one run record (metrics, keep ratios, speed)."""
    metrics = record.get("metrics", {})
    bench = record.get("bench") or {}
    out = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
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
                reference=bool(record.get("reference", False)),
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
    """The row relative changes refer to: the one marked, else the first dense one."""
    candidates = [r for r in rows if r.reference] or [r for r in rows if r.strategy == "dense"]
    return candidates[0] if candidates else None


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
    switches as columns and accuracy; empty when no strategy has such rows."""
    parts = []
    for strategy, keys in ablation_switches(rows).items():
        group = [r for r in rows if r.strategy == strategy]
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
        + ("; every number is mean ± std over seeds." if len(seeds) > 1 else "."),
        f"Relative changes against `{ref.row}`." if ref else "No dense row: no relative changes.",
    ]
    if bench:
        repeats, threads = bench.get("repeats"), bench.get("threads")
        lines.append(
            f"Speed on the benchmark preset: batch 1, median of {repeats} interleaved "
            f"repeat{'s' * (repeats != 1)} with dense in the same process, {threads} "
            f"thread{'s' * (threads != 1)}, device {bench.get('device')}"
            + (f"; {untimed} runs not timed (bench.seeds)." if untimed else ".")
        )
    lines += ["", "## Accuracy and speed (Table 4)", "", table4(rows), ""]
    ablation = table5(rows)
    if ablation:
        lines += ["## Design ablation (Table 5)", "", ablation, ""]
    return "\n".join(lines)


CSV_FIELDS = ("run", "row", "seed", "strategy", "tkr", "note")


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
    """results.csv: one line per run, columns in first-seen order."""
    rows = csv_rows(records)
    fields = list(dict.fromkeys(k for row in rows for k in row))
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
