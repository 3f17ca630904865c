"""Running a micro grid for real: one line per run, tables, and resuming after a kill."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from grid_builders import micro_grid, write_grid

from sparsekit.cli import main
from sparsekit.grid.results import read_results

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def finished(tmp_path_factory, scene_cache) -> tuple[Path, Path]:
    """A micro grid (dense and random at 0.5, one seed) run to the end: (grid file, out)."""
    folder = tmp_path_factory.mktemp("grid")
    grid = micro_grid(folder, scene_cache)
    assert main(["grid", str(grid), "--out", str(folder / "out"), "--quiet"]) == 0
    return grid, folder / "out"


def test_a_grid_writes_one_line_per_run_with_metrics_speed_and_wall_times(finished):
    _, out = finished
    records = read_results(out / "results.jsonl")
    assert [r["run"] for r in records] == ["dense-s0", "random-0.5-s0"]
    dense, rand = records
    assert set(dense["metrics"]) >= {"mAP", "NDS", "mAP_RA", "NDS_RA", "NDS_RM"}
    assert dense["bench"]["speedup"] == 1.0
    assert rand["bench"]["dense_latency_ms"]["total"] > 0
    assert rand["strategy"]["name"] == "random" and rand["strategy"]["tkr"] == 0.5
    assert set(rand["seconds"]) == {"train", "eval", "bench", "total"}
    assert (out / "pretrain" / "final.pt").is_file()
    for name in ("results.csv", "results.md", "frontier.png", "grid.toml"):
        assert (out / name).is_file()
    assert all((out / "runs" / r["run"] / "final.pt").is_file() for r in records)


def test_every_run_fine_tunes_from_the_shared_pretraining(finished):
    _, out = finished
    for run in ("dense-s0", "random-0.5-s0"):
        text = (out / "runs" / run / "recipe.toml").read_text()
        assert f'init = "{(out / "pretrain" / "final.pt").resolve()}"' in text


def test_resume_after_a_kill_redoes_only_the_unfinished_run(finished, tmp_path):
    grid, done = finished
    out = tmp_path / "out"
    shutil.copytree(done, out)
    # As a kill during the second run's evaluation leaves it: its line half-written, its
    # training checkpoint there but the run folder otherwise unfinished.
    lines = (out / "results.jsonl").read_text().splitlines()
    (out / "results.jsonl").write_text(lines[0] + "\n" + lines[1][:40])
    (out / "runs" / "random-0.5-s0" / "final.pt").unlink()
    shutil.rmtree(out / "runs" / "random-0.5-s0" / "eval")
    assert main(["grid", str(grid), "--out", str(out), "--resume", "--quiet"]) == 0
    text = (out / "results.jsonl").read_text()
    records = read_results(out / "results.jsonl")
    assert [r["run"] for r in records] == ["dense-s0", "random-0.5-s0"]
    assert text.splitlines()[0] == lines[0]
    assert records[1]["resumed"] is True
    assert (out / "runs" / "random-0.5-s0" / "final.pt").is_file()


def test_resume_of_a_finished_grid_runs_nothing_and_keeps_the_results(finished, tmp_path, cli):
    grid, done = finished
    out = tmp_path / "out"
    shutil.copytree(done, out)
    before = (out / "results.jsonl").read_bytes()
    assert main(["grid", str(grid), "--out", str(out), "--resume", "--quiet"]) == 0
    assert (out / "results.jsonl").read_bytes() == before
    # Without --quiet it says what it found before running anything.
    code, _, err = cli("grid", str(grid), "--out", str(out), "--resume")
    assert code == 0
    assert err.splitlines()[0] == (
        f"resuming grid t: 2 of 2 runs finished in {out / 'results.jsonl'}; to run: nothing"
    )


def test_resume_after_a_row_changed_is_refused_naming_the_run(finished, tmp_path, cli):
    grid, done = finished
    out = tmp_path / "out"
    shutil.copytree(done, out)
    changed = write_grid(tmp_path, grid.read_text().replace("tkr = 0.5", "tkr = 0.4"))
    code, _, err = cli("grid", str(changed), "--out", str(out), "--resume")
    assert code == 2
    assert err.startswith(
        f"error: {out / 'results.jsonl'}: random-0.5-s0: run 'random-0.5-s0' "
        "finished with another configuration"
    )


@pytest.mark.slow
def test_a_grid_killed_mid_training_and_resumed_has_every_run_once(tmp_path, scene_cache):
    grid = micro_grid(tmp_path, scene_cache, steps=4)
    out = tmp_path / "out"
    command = [sys.executable, "-m", "sparsekit", "grid", str(grid), "--out", str(out), "--quiet"]
    child = subprocess.Popen(
        command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    partial = out / "runs" / "random-0.5-s0" / "last.pt"
    deadline = time.monotonic() + 600
    while not partial.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert [r["run"] for r in read_results(out / "results.jsonl")] == ["dense-s0"]
    again = subprocess.run([*command, "--resume"], cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-2000:]
    runs = [r["run"] for r in read_results(out / "results.jsonl")]
    assert runs == ["dense-s0", "random-0.5-s0"]


def test_a_grid_does_not_repeat_the_skipped_boxes_warning_for_every_run(scene_cache, tmp_path, cli):
    from sparsekit.eval.filters import SkippedBoxesWarning

    grid = micro_grid(tmp_path, scene_cache)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, _ = cli("grid", str(grid), "--out", str(tmp_path / "out"), "--quiet")
    assert code == 0
    assert not [w for w in caught if issubclass(w.category, SkippedBoxesWarning)]
    # ... which `sparsekit eval` of a run still gives.
    run = tmp_path / "out" / "runs" / "dense-s0"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, _ = cli(
            "eval",
            str(run / "recipe.toml"),
            "--checkpoint",
            str(run / "final.pt"),
            "--out",
            str(tmp_path / "e"),
        )
    assert code == 0
    assert [w for w in caught if issubclass(w.category, SkippedBoxesWarning)]
