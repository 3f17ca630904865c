"""results.jsonl: atomic appends, torn last lines, merging shard outputs."""

from __future__ import annotations

import json

import pytest
from grid_builders import record

from sparsekit.errors import UserError
from sparsekit.grid.results import append_result, merge_results, read_results


def test_each_append_adds_one_complete_line(tmp_path):
    path = tmp_path / "results.jsonl"
    append_result(path, record("a", 0))
    append_result(path, record("b", 0))
    lines = path.read_text().split("\n")
    assert lines[-1] == ""
    assert [json.loads(line)["run"] for line in lines[:-1]] == ["a-s0", "b-s0"]
    assert [r["run"] for r in read_results(path)] == ["a-s0", "b-s0"]


def test_a_torn_last_line_is_ignored_on_reading(tmp_path):
    path = tmp_path / "results.jsonl"
    append_result(path, record("a", 0))
    whole = json.dumps(record("b", 0))
    with open(path, "a") as f:
        f.write(whole[: len(whole) // 2])
    assert [r["run"] for r in read_results(path)] == ["a-s0"]


def test_the_next_append_cuts_a_torn_line_away(tmp_path):
    path = tmp_path / "results.jsonl"
    append_result(path, record("a", 0))
    with open(path, "a") as f:
        f.write('{"run": "b-s0", "met')
    append_result(path, record("c", 0))
    assert [r["run"] for r in read_results(path)] == ["a-s0", "c-s0"]
    assert path.read_text().count("\n") == 2


def test_a_bad_line_before_the_last_is_an_error_naming_it(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text('{"run": "a-s0", "row": "a"}\nnot json\n{"run": "b-s0", "row": "b"}\n')
    with pytest.raises(UserError, match="line 2 is not JSON"):
        read_results(path)


def test_a_missing_results_file_reads_as_no_runs(tmp_path):
    assert read_results(tmp_path / "results.jsonl") == []


def test_merge_keeps_one_record_per_run_in_grid_order():
    a = [record("r2", 0, row_index=1), record("r1", 0, row_index=0)]
    b = [record("r1", 1, row_index=0), record("r2", 0, row_index=1)]
    merged = merge_results([("a", a), ("b", b)])
    assert [r["run"] for r in merged] == ["r1-s0", "r1-s1", "r2-s0"]


def test_merge_of_a_retried_run_keeps_the_earlier_finished_copy():
    early = record("r", 0, nds=0.1, finished_at="2026-01-01T00:00:00+00:00")
    late = record("r", 0, nds=0.2, finished_at="2026-01-02T00:00:00+00:00")
    assert merge_results([("a", [late]), ("b", [early])])[0]["metrics"]["NDS"] == 0.1


def test_merge_of_the_same_run_id_with_another_configuration_is_an_error():
    with pytest.raises(UserError) as info:
        merge_results([("a", [record("r", 0, sha="111")]), ("b", [record("r", 0, sha="222")])])
    assert info.value.line() == (
        "b: r-s0: run 'r-s0' differs between a and b (config 111 vs 222); merge outputs of one "
        "grid, or rename a row"
    )


def test_merge_command_combines_shards_and_writes_tables_and_plot(tmp_path, cli):
    dense = {"name": "dense", "tkr": 1.0}
    rand = {"name": "random", "tkr": 0.5}
    append_result(tmp_path / "s0" / "results.jsonl", record("dense", 0, strategy=dense))
    append_result(
        tmp_path / "s1" / "results.jsonl", record("random", 0, strategy=rand, row_index=1)
    )
    append_result(tmp_path / "s1" / "results.jsonl", record("dense", 0, strategy=dense))
    code, out, _ = cli(
        "grid", "--merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")
    )
    assert code == 0
    assert [r["run"] for r in read_results(tmp_path / "m" / "results.jsonl")] == [
        "dense-s0",
        "random-s0",
    ]
    for name in ("results.csv", "results.md", "frontier.png"):
        assert (tmp_path / "m" / name).is_file()
    assert "| random | random | 0.5 |" in out
    assert f"plot: {tmp_path / 'm' / 'frontier.png'}" in out


def test_merge_of_a_folder_without_results_is_a_user_error(tmp_path, cli):
    (tmp_path / "empty").mkdir()
    code, _, err = cli("grid", "--merge", str(tmp_path / "empty"), "--out", str(tmp_path / "m"))
    assert code == 2
    assert err == (
        f"error: {tmp_path / 'empty'}: results.jsonl is missing; give output folders of "
        "`sparsekit grid`\n"
    )
