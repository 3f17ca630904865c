"""Tables: mean ± std over seeds, relative changes against dense, the ablation's switches."""

from __future__ import annotations

import csv
import io

from grid_builders import record

from sparsekit.grid.report import (
    csv_text,
    markdown_report,
    mean_std,
    relative_change,
    summarize,
    table4,
    table5,
)

DENSE = {"name": "dense", "tkr": 1.0}
RANDOM = {"name": "random", "tkr": 0.5, "buffer": "drop"}


def test_mean_std_uses_the_sample_deviation_over_seeds():
    assert mean_std([0.40, 0.42]) == "0.4100 ± 0.0141"
    assert mean_std([1.0, 2.0, 3.0], 2) == "2.00 ± 1.00"


def test_mean_std_of_one_seed_is_the_value_alone():
    assert mean_std([0.41234]) == "0.4123"
    assert mean_std([]) == "—"


def test_relative_change_is_signed_percent_of_the_reference():
    assert relative_change(0.37, 0.41) == "-9.8%"
    assert relative_change(0.45, 0.40) == "+12.5%"
    assert relative_change(0.1, 0.0) == "n/a"


def grid_records():
    return [
        record("dense", 0, strategy=DENSE, reference=True, nds=0.40, map_=0.30, latency=1000.0),
        record("dense", 1, strategy=DENSE, reference=True, nds=0.42, map_=0.32, latency=1000.0),
        record(
            "random",
            0,
            strategy=RANDOM,
            row_index=1,
            nds=0.36,
            map_=0.25,
            latency=500.0,
            speedup=1.5,
            token_recall=0.6,
        ),  # fmt: skip
        record(
            "random",
            1,
            strategy=RANDOM,
            row_index=1,
            nds=0.38,
            map_=0.27,
            latency=520.0,
            speedup=1.7,
            token_recall=0.7,
        ),  # fmt: skip
    ]


def test_table4_gives_mean_std_relative_change_and_speed_up_per_row():
    lines = table4(summarize(grid_records())).splitlines()
    assert lines[0] == (
        "| row | strategy | TKR | MKR | token recall | NDS | mAP | NDS_RM | mAP_RA | NDS_RA "
        "| latency ms | FPS | speed-up |"
    )
    # NDS: (0.37 - 0.41) / 0.41 = -9.76 %; mAP: (0.26 - 0.31) / 0.31 = -16.13 %.
    # FPS: 1000/500 = 2.000 and 1000/520 = 1.923: mean 1.96, std 0.05.
    assert lines[3] == (
        "| random | random | 0.5 | 0.50 ± 0.00 | 0.65 ± 0.07 | 0.3700 ± 0.0141 (-9.8%) "
        "| 0.2600 ± 0.0141 (-16.1%) | 0.0925 ± 0.0035 | 0.1300 ± 0.0071 | 0.1850 ± 0.0071 "
        "| 510.0 ± 14.1 | 1.96 ± 0.05 | 1.60x ± 0.14 |"
    )
    assert lines[2].startswith(
        "| dense | dense | 1 | 1.00 ± 0.00 | 1.00 ± 0.00 | 0.4100 ± 0.0141 |"
    )


def test_table4_leaves_token_recall_blank_for_runs_that_have_none():
    """Records written before token recall was measured, or of a split without objects."""
    records = [record("dense", 0, token_recall=None), record("dense", 1, token_recall=None)]
    assert (
        table4(summarize(records))
        .splitlines()[2]
        .startswith("| dense | dense | 1 | 1.00 ± 0.00 | — |")
    )


def test_table5_has_a_column_per_switch_that_differs_between_a_strategys_rows():
    full = {"name": "store3d", "tkr": 0.1, "buffer": "store", "prune": "both"}
    v5 = {"name": "store3d", "tkr": 0.1, "buffer": "remove", "prune": "both"}
    records = [
        record("v5", 0, strategy=v5, row_index=0, map_=0.20, note="remove instead of store"),
        record("full", 0, strategy=full, row_index=1, map_=0.25),
    ]
    assert table5(summarize(records)).splitlines() == [
        "**store3d**",
        "",
        "| row | note | TKR | buffer | mAP | NDS | mAP_RA | NDS_RA |",
        "|---|---|---|---|---|---|---|---|",
        "| v5 | remove instead of store | 0.1 | remove | 0.2000 | 0.4000 | 0.1000 | 0.2000 |",
        "| full |  | 0.1 | store | 0.2500 | 0.4000 | 0.1250 | 0.2000 |",
    ]


def test_table5_is_led_by_the_reference_row_as_the_papers_none_line():
    full = {"name": "store3d", "tkr": 0.1, "buffer": "store"}
    v5 = {"name": "store3d", "tkr": 0.1, "buffer": "remove"}
    records = [
        record("dense", 0, row_index=0, reference=True, map_=0.30),
        record("v5", 0, strategy=v5, row_index=1, map_=0.20),
        record("full", 0, strategy=full, row_index=2, map_=0.25),
    ]
    assert table5(summarize(records)).splitlines()[4:] == [
        "| dense |  | 1 | — | 0.3000 | 0.4000 | 0.1500 | 0.2000 |",
        "| v5 |  | 0.1 | remove | 0.2000 | 0.4000 | 0.1000 | 0.2000 |",
        "| full |  | 0.1 | store | 0.2500 | 0.4000 | 0.1250 | 0.2000 |",
    ]


def test_a_note_with_a_pipe_or_a_line_break_stays_in_its_cell():
    full = {"name": "store3d", "tkr": 0.1, "buffer": "store"}
    v5 = {"name": "store3d", "tkr": 0.1, "buffer": "remove"}
    records = [
        record("v5", 0, strategy=v5, row_index=0, map_=0.20, note="store | remove\n(v5)"),
        record("full", 0, strategy=full, row_index=1, map_=0.25),
    ]
    lines = table5(summarize(records)).splitlines()
    assert lines[4] == (
        "| v5 | store \\| remove (v5) | 0.1 | remove | 0.2000 | 0.4000 | 0.1000 | 0.2000 |"
    )
    assert len(lines) == 6


def test_table5_is_empty_when_rows_differ_only_in_keep_ratio():
    records = grid_records() + [
        record("random-0.3", 0, strategy={**RANDOM, "tkr": 0.3}, row_index=2)
    ]
    assert table5(summarize(records)) == ""


def test_markdown_report_says_what_the_plus_minus_means_and_against_what():
    text = markdown_report(grid_records(), "abl")
    assert text.startswith("# abl\n\n4 runs, 2 rows, seeds [0, 1]; every number is mean ± std")
    assert "Relative changes against `dense`." in text
    assert "## Design ablation" not in text


def test_csv_has_one_line_per_run_with_the_rows_keys_metrics_and_wall_times():
    rows = list(csv.DictReader(io.StringIO(csv_text(grid_records()))))
    assert [r["run"] for r in rows] == ["dense-s0", "dense-s1", "random-s0", "random-s1"]
    third = rows[2]
    assert (third["strategy"], third["tkr"], third["strategy.buffer"]) == ("random", "0.5", "drop")
    assert (third["NDS"], third["latency_ms"], third["speedup"]) == ("0.36", "500.0", "1.5")
    assert third["seconds.train"] == "1.0"


def test_runs_not_timed_leave_speed_cells_to_the_timed_seeds():
    records = grid_records()
    records[3]["bench"] = None  # bench.seeds = [0]
    line = table4(summarize(records)).splitlines()[3]
    assert line.endswith("| 500.0 | 2.00 | 1.50x |")
    assert "1 runs not timed (bench.seeds)." in markdown_report(records, "abl")


def test_the_frontier_puts_each_run_at_the_mean_dense_latency_over_its_speed_up():
    """Each run is timed beside dense in a bench call of its own. Seed 0 of a row ran at
    750 ms beside a dense of 1,500 (2x), seed 1 at 125 ms beside 500 (4x), dense's own call at
    1,000: raw latencies would mix the calls' loads; the common axis is the mean dense latency
    (1,000 ms) over each speed-up."""
    from sparsekit.grid.frontier import dense_latency, latencies
    from sparsekit.grid.report import summarize

    rows = summarize(
        [
            record("dense", 0, latency=1000.0, speedup=1.0, reference=True),
            record(
                "r",
                0,
                strategy={"name": "random", "tkr": 0.5},
                row_index=1,
                latency=750.0,
                speedup=2.0,
            ),
            record(
                "r",
                1,
                strategy={"name": "random", "tkr": 0.5},
                row_index=1,
                latency=125.0,
                speedup=4.0,
            ),
        ]
    )
    reference = dense_latency(rows)
    assert reference == (1000.0 + 1500.0 + 500.0) / 3
    assert latencies(rows[1], reference) == [500.0, 250.0]
    assert latencies(rows[0], reference) == [1000.0]
