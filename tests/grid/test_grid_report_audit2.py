"""Tables and plot of a grid, audited on hand-made records: mean ± sample std over seeds,
relative change and speed-up against the right rows, rows in grid order, values a run lacks
(NaN, null, not timed, an older record), CSV columns, Markdown cell counts, the frontier's
corner cases and the merge of shard outputs."""

from __future__ import annotations

import csv
import io
import math
import statistics

import pytest
from grid_builders import record

from sparsekit.errors import UserError
from sparsekit.grid.frontier import write_frontier
from sparsekit.grid.report import csv_text, markdown_report, summarize, table4, table5, write_tables
from sparsekit.grid.results import merge_results, read_results, write_results

DENSE = {"name": "dense", "tkr": 1.0}
RANDOM = {"name": "random", "tkr": 0.5, "buffer": "drop"}
STORE = {"name": "store3d", "tkr": 0.1, "buffer": "store", "prune": "both"}
# What a script reading results.csv relies on: identity, every metric, speed, wall time.
CSV_COLUMNS = ("run", "row", "seed", "strategy", "tkr", "note", "mAP", "NDS", "mAP_RA", "NDS_RA",
               "mAP_RM", "NDS_RM", "mkr", "token_recall", "query_keep", "latency_ms", "fps",
               "speedup", "dense_latency_ms", "seconds.total")  # fmt: skip


def cells(line: str) -> list[str]:
    """The cells of one Markdown table line (`\\|` inside a cell does not split it)."""
    assert line.startswith("| ") and line.endswith(" |"), line
    parts, cell, i = [], "", 0
    body = line[2:-2]
    while i < len(body):
        if body[i] == "\\" and i + 1 < len(body):
            cell += body[i : i + 2]
            i += 2
            continue
        if body.startswith(" | ", i):
            parts.append(cell)
            cell, i = "", i + 3
            continue
        cell += body[i]
        i += 1
    return [*parts, cell]


def table4_rows(records) -> dict[str, dict[str, str]]:
    """Table 4 as {row: {column: cell}}, its cell count checked against the header."""
    lines = table4(summarize(records)).splitlines()
    head = cells(lines[0])
    assert lines[1] == "|" + "|".join("---" for _ in head) + "|"
    out = {}
    for line in lines[2:]:
        body = cells(line)
        assert len(body) == len(head), line
        out[body[0]] = dict(zip(head, body, strict=True))
    return out


def pm(values: list[float], digits: int) -> str:
    """The rule restated: mean ± the sample standard deviation (n - 1) over seeds."""
    return f"{statistics.fmean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def three_seed_grid():
    """Dense (the reference) and random at 0.5 over seeds 0-2, every run timed."""
    dense_nds, dense_map = [0.40, 0.43, 0.41], [0.30, 0.31, 0.35]
    sparse_nds, sparse_map = [0.35, 0.37, 0.36], [0.22, 0.26, 0.21]
    dense_lat, sparse_lat = [1000.0, 980.0, 1010.0], [600.0, 640.0, 610.0]
    speedups = [1.7, 1.5, 1.6]
    records = [
        record("dense", s, strategy=DENSE, reference=True, nds=n, map_=m, latency=lat)
        for s, (n, m, lat) in enumerate(zip(dense_nds, dense_map, dense_lat, strict=True))
    ]
    records += [
        record("random", s, strategy=RANDOM, row_index=1, nds=n, map_=m, latency=lat, speedup=x)
        for s, (n, m, lat, x) in enumerate(
            zip(sparse_nds, sparse_map, sparse_lat, speedups, strict=True)
        )
    ]
    return records, (dense_nds, dense_map, sparse_nds, sparse_map, sparse_lat, speedups)


def test_table4_cells_are_sample_mean_std_with_change_of_mean_against_mean():
    records, (dn, dm, sn, sm, lat, x) = three_seed_grid()
    row = table4_rows(records)["random"]
    nds_change = 100 * (statistics.fmean(sn) - statistics.fmean(dn)) / statistics.fmean(dn)
    map_change = 100 * (statistics.fmean(sm) - statistics.fmean(dm)) / statistics.fmean(dm)
    assert row["NDS"] == f"{pm(sn, 4)} ({nds_change:+.1f}%)"
    assert row["mAP"] == f"{pm(sm, 4)} ({map_change:+.1f}%)"
    assert row["NDS_RA"] == pm([v / 2 for v in sn], 4)
    assert row["mAP_RA"] == pm([v / 2 for v in sm], 4)
    assert row["NDS_RM"] == pm([v / 4 for v in sn], 4)
    assert row["latency ms"] == pm(lat, 1)
    assert row["FPS"] == pm([1000 / v for v in lat], 2)
    assert row["speed-up"] == f"{statistics.fmean(x):.2f}x ± {statistics.stdev(x):.2f}"
    assert row["MKR"] == "0.50 ± 0.00"


def test_the_report_says_the_deviation_is_the_sample_one():
    records, _ = three_seed_grid()
    text = markdown_report(records, "g")
    assert "sample standard deviation" in text


def test_one_seed_shows_the_value_alone_not_plus_minus_zero():
    records = [
        record("dense", 0, strategy=DENSE, reference=True, nds=0.41234),
        record("random", 0, strategy=RANDOM, row_index=1, nds=0.3, speedup=2.0),
    ]
    text = markdown_report(records, "g")
    assert "±" not in text
    assert table4_rows(records)["dense"]["NDS"] == "0.4123"


def test_relative_change_refers_to_the_marked_row_not_the_first_dense_one():
    records = [
        record("dense-a", 0, strategy=DENSE, nds=0.50),
        record("dense-b", 0, strategy=DENSE, row_index=1, reference=True, nds=0.40),
        record("random", 0, strategy=RANDOM, row_index=2, nds=0.30, speedup=2.0),
    ]
    rows = table4_rows(records)
    assert rows["random"]["NDS"] == f"0.3000 ({100 * (0.30 - 0.40) / 0.40:+.1f}%)"
    assert rows["dense-a"]["NDS"] == f"0.5000 ({100 * (0.50 - 0.40) / 0.40:+.1f}%)"
    assert rows["dense-b"]["NDS"] == "0.4000"
    assert "Relative changes against `dense-b`." in markdown_report(records, "g")


def test_a_shard_without_the_reference_row_gives_no_relative_changes():
    """The runner marks every run (`reference` true or false): where the reference row has no
    run among the records (a shard's own tables), another dense row is not the reference."""
    records = [
        record("dense-long", 0, strategy=DENSE, row_index=1, nds=0.50),
        record("random", 0, strategy=RANDOM, row_index=2, nds=0.30, speedup=2.0),
    ]
    assert table4_rows(records)["random"]["NDS"] == "0.3000"
    assert "Relative changes against" not in markdown_report(records, "g")


def test_records_without_the_reference_flag_refer_to_the_first_dense_row():
    """Records written before the flag existed: the documented default, the first dense row."""
    records = [
        record("random", 0, strategy=RANDOM, nds=0.30, speedup=2.0),
        record("dense", 0, strategy=DENSE, row_index=1, nds=0.40),
        record("dense-2", 0, strategy=DENSE, row_index=2, nds=0.50),
    ]
    for r in records:
        del r["reference"]
    assert table4_rows(records)["random"]["NDS"] == "0.3000 (-25.0%)"


def test_the_speed_up_is_each_runs_own_against_the_dense_timed_beside_it():
    """Seed 0 ran 500 ms beside a dense of 1,500 (3x), seed 1 400 ms beside 800 (2x): the cell
    is the mean of 3 and 2, not the dense row's latency over the row's mean latency."""
    records = [
        record("dense", 0, strategy=DENSE, reference=True, latency=1000.0),
        record("random", 0, strategy=RANDOM, row_index=1, latency=500.0, speedup=3.0),
        record("random", 1, strategy=RANDOM, row_index=1, latency=400.0, speedup=2.0),
    ]
    assert table4_rows(records)["random"]["speed-up"] == (
        f"{statistics.fmean([3.0, 2.0]):.2f}x ± {statistics.stdev([3.0, 2.0]):.2f}"
    )


def test_rows_follow_the_grid_order_whatever_the_order_of_the_records():
    records = [
        record("z-last", 1, strategy=RANDOM, row_index=2, speedup=2.0),
        record("a-first", 0, strategy=DENSE, row_index=0, reference=True),
        record("m-middle", 0, strategy=STORE, row_index=1, speedup=3.0),
        record("z-last", 0, strategy=RANDOM, row_index=2, speedup=2.0),
    ]
    assert list(table4_rows(records)) == ["a-first", "m-middle", "z-last"]
    rows = list(csv.DictReader(io.StringIO(csv_text(merge_results([("a", records)])))))
    assert [r["run"] for r in rows] == ["a-first-s0", "m-middle-s0", "z-last-s0", "z-last-s1"]


def test_a_nan_metric_reads_as_no_value_not_nan():
    """A metric the evaluation had no data for is NaN in results.jsonl (as the record check
    allows): the cell of a row whose every run has it so is blank, the row's other seeds make
    the mean where some have it, and no relative change is taken from NaN."""
    records, _ = three_seed_grid()
    for r in records[:3]:
        r["metrics"]["NDS_RM"] = math.nan  # dense: none at all
    records[3]["metrics"]["mAP_RA"] = math.nan  # random: seed 0 only
    records[0]["metrics"]["NDS"] = math.nan
    text = markdown_report(records, "g")
    assert "nan" not in text.lower()
    rows = table4_rows(records)
    assert rows["dense"]["NDS_RM"] == "—"
    assert rows["random"]["mAP_RA"] == pm([r["metrics"]["mAP_RA"] for r in records[4:]], 4)
    dense_nds = statistics.fmean([0.43, 0.41])
    random_nds = statistics.fmean([0.35, 0.37, 0.36])
    change = 100 * (random_nds - dense_nds) / dense_nds
    assert rows["random"]["NDS"].endswith(f" ({change:+.1f}%)")
    assert "—" in text and "no value" in text  # the blank is explained


def test_null_and_missing_metrics_leave_blank_cells_without_failing():
    records, _ = three_seed_grid()
    for r in records:
        r["metrics"]["token_recall"] = None
    del records[4]["metrics"]["NDS_RA"]
    for r in records[3:]:
        del r["metrics"]["NDS_RM"]  # an older record
    rows = table4_rows(records)
    assert rows["random"]["token recall"] == "—"
    assert rows["random"]["NDS_RM"] == "—"
    assert rows["random"]["NDS_RA"] == pm([0.35 / 2, 0.36 / 2], 4)


def test_a_shard_of_untimed_runs_says_why_its_speed_cells_are_blank():
    """`[bench] seeds = [0]` with a shard holding only seed-1 runs: no run timed at all."""
    records = [record("dense", 1, strategy=DENSE, reference=True)]
    records.append(record("random", 1, strategy=RANDOM, row_index=1))
    for r in records:
        r["bench"] = None
    text = markdown_report(records, "g")
    row = table4_rows(records)["random"]
    assert (row["latency ms"], row["FPS"], row["speed-up"]) == ("—", "—", "—")
    assert "\nNo run timed (bench.seeds): no speed figures.\n" in text


def test_an_older_bench_without_repeats_threads_or_device_prints_no_none():
    records = [record("dense", 0, strategy=DENSE, reference=True)]
    for key in ("repeats", "threads", "device"):
        del records[0]["bench"][key]
    text = markdown_report(records, "g")
    assert "None" not in text
    assert "Speed on the benchmark preset: batch 1" in text


def test_the_csv_has_every_metric_and_speed_column_even_where_no_run_has_it():
    """A grid whose runs were none timed, on a split without objects (token recall null), still
    gives a CSV with the columns a script reads; NaN and null are empty cells."""
    records = [record("dense", 0, strategy=DENSE, token_recall=None)]
    records.append(record("random", 0, strategy=RANDOM, row_index=1, token_recall=None))
    for r in records:
        r["bench"] = None
    records[1]["metrics"]["mAP_RA"] = math.nan
    reader = csv.DictReader(io.StringIO(csv_text(records)))
    rows = list(reader)
    for column in CSV_COLUMNS:
        assert column in reader.fieldnames, column
    assert [r["token_recall"] for r in rows] == ["", ""]
    assert [r["speedup"] for r in rows] == ["", ""]
    assert rows[1]["mAP_RA"] == ""
    assert rows[1]["strategy.buffer"] == "drop" and rows[0]["strategy.buffer"] == ""


def test_the_csv_quotes_a_note_with_commas_quotes_and_line_breaks():
    records = [record("dense", 0, strategy=DENSE, note='a, "b"\nc')]
    rows = list(csv.DictReader(io.StringIO(csv_text(records))))
    assert rows[0]["note"] == 'a, "b"\nc'
    assert rows[0]["NDS"] == "0.4"


def test_table5_keeps_rows_of_one_strategy_and_ratio_apart_by_their_switches():
    """Two store3d rows at TKR 0.1 differ only in `buffer`: two lines, each its own numbers,
    and every line has as many cells as the header."""
    remove = {**STORE, "buffer": "remove"}
    records = [
        record("full", s, strategy=STORE, row_index=0, map_=m, nds=0.4, speedup=3.0)
        for s, m in ((0, 0.25), (1, 0.27))
    ]
    records += [
        record("v5", s, strategy=remove, row_index=1, map_=m, nds=0.4, speedup=3.2)
        for s, m in ((0, 0.20), (1, 0.21))
    ]
    lines = table5(summarize(records)).splitlines()
    head = cells(lines[2])
    assert head == ["row", "note", "TKR", "buffer", "mAP", "NDS", "mAP_RA", "NDS_RA"]
    body = [cells(line) for line in lines[4:]]
    assert all(len(b) == len(head) for b in body)
    assert [b[:4] for b in body] == [["full", "", "0.1", "store"], ["v5", "", "0.1", "remove"]]
    assert body[0][4] == pm([0.25, 0.27], 4) and body[1][4] == pm([0.20, 0.21], 4)
    assert list(table4_rows(records)) == ["full", "v5"]


@pytest.mark.parametrize(
    "case",
    ["one dense row", "one sparse row", "all rows dense", "a metric missing", "NaN in a seed",
     "no run timed"],
)  # fmt: skip
def test_the_frontier_is_drawn_or_skipped_without_failing(tmp_path, case):
    if case == "one dense row":
        records = [record("dense", 0, strategy=DENSE, reference=True)]
    elif case == "one sparse row":
        records = [record("random", 0, strategy=RANDOM, speedup=2.0)]
    elif case == "all rows dense":
        records = [record("dense", 0, strategy=DENSE), record("d2", 0, strategy=DENSE, row_index=1)]
    elif case == "a metric missing":
        records = [record("dense", 0, strategy=DENSE)]
        records.append(record("random", 0, strategy=RANDOM, row_index=1, speedup=2.0))
        records[1]["metrics"]["NDS"] = math.nan
        del records[0]["metrics"]["mAP"]
    elif case == "NaN in a seed":  # the seed with data makes the point
        records = [record("dense", s, strategy=DENSE) for s in (0, 1)]
        records += [record("random", s, strategy=RANDOM, row_index=1, speedup=2.0) for s in (0, 1)]
        records[3]["metrics"]["mAP"] = math.nan
    else:
        records = [record("dense", 0, strategy=DENSE)]
        records[0]["bench"] = None
    path = tmp_path / "frontier.png"
    got = write_frontier(records, path)
    if case == "no run timed":
        assert got is None and not path.exists()
    else:
        assert got == path and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ([] if got is None else ["frontier.png"])


def test_write_tables_leaves_no_temporary_files(tmp_path):
    records, _ = three_seed_grid()
    write_tables(records, tmp_path, "g")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.csv", "results.md"]


def test_merge_of_overlapping_shards_keeps_one_record_per_run_and_the_tables_one_per_seed(tmp_path):
    """The same run in two shards (a retried shard), same configuration: counted once, so a row
    of two seeds is not tabulated as three."""
    a = [record("dense", 0, strategy=DENSE, reference=True, nds=0.40)]
    a.append(record("dense", 1, strategy=DENSE, reference=True, nds=0.44))
    b = [record("dense", 1, strategy=DENSE, reference=True, nds=0.50, finished_at="2026-02-01")]
    merged = merge_results([("a", a), ("b", b)])
    write_results(tmp_path / "results.jsonl", merged)
    again = read_results(tmp_path / "results.jsonl")
    assert [r["run"] for r in again] == ["dense-s0", "dense-s1"]
    assert table4_rows(again)["dense"]["NDS"] == pm([0.40, 0.44], 4)


def test_merge_of_shards_of_two_grids_is_an_error():
    other = record("random", 0, strategy=RANDOM)
    other["grid"] = "other"
    with pytest.raises(UserError, match="merge the shards of one grid"):
        merge_results([("a", [record("dense", 0)]), ("b", [other])])
