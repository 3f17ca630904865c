"""Kills at chosen moments of a grid or a training, then `--resume`: what the kill-fuzz audit of
the micro grid found. A SIGKILL runs no clean-up, so its leftovers are planted by hand."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from grid_builders import HEADER, ROWS, write_grid

from sparsekit.cli import main
from sparsekit.grid import runner
from sparsekit.grid.expand import load_grid
from sparsekit.train.loop import Trainer

MICRO = Path(__file__).resolve().parent / "micro.toml"


def micro_grid(folder: Path, cache: Path) -> Path:
    override = f"'data.cache_dir=\"{cache}\"'"
    text = HEADER.replace("seeds = [0]", f"seeds = [0]\nset = [{override}]")
    return write_grid(folder, text + "\n[finetune]\nsteps = 2\ncheckpoint_every = 1\n" + ROWS)


def test_a_run_resumed_after_its_training_is_evaluated_and_timed_under_train_threads(
    tmp_path, monkeypatch, scene_cache
):
    # Killed during evaluation or timing: final.pt is there, so training (which set the
    # threads in the uninterrupted grid) is skipped; the numbers must still come from
    # train.threads, not the machine's default (measured: NDS off in the 9th digit and the
    # latency taken on 2 threads instead of 1).
    grid = load_grid(micro_grid(tmp_path, scene_cache), ["train.threads=1"], out=tmp_path / "o")
    run = grid.runs[0]
    folder = tmp_path / "o" / "runs" / run.id
    folder.mkdir(parents=True)
    (folder / "final.pt").write_bytes(b"")
    seen: dict[str, int] = {}

    def evaluate(*args: Any, **kwargs: Any) -> dict[str, float]:
        seen["eval"] = torch.get_num_threads()
        return dict.fromkeys(runner.METRICS, 0.5)

    def bench(*args: Any) -> None:
        seen["bench"] = torch.get_num_threads()

    monkeypatch.setattr("sparsekit.train.evaluate.evaluate", evaluate)
    monkeypatch.setattr(runner, "bench_run", bench)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        record = runner.execute_run(run, grid, tmp_path / "o", None, 1, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert seen == {"eval": 1, "bench": 1}
    assert record["metrics"]["NDS"] == 0.5


def train_micro(out: Path, cache: Path, *extra: str) -> int:
    sets = [f"data.cache_dir={json.dumps(str(cache))}", "train.steps=3", "train.log_every=1"]
    args = [a for s in sets for a in ("--set", s)]
    return main(["train", str(MICRO), "--out", str(out), *args, *extra])


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs (but `finally` does; the leftovers of a real
    kill are planted by hand)."""


def test_train_resume_over_a_torn_metrics_line_continues_exactly(
    tmp_path, scene_cache, monkeypatch
):
    # A kill (or a full disk) while appending a log line leaves it torn; --resume used to fail
    # with a JSONDecodeError traceback in trim_log, leaving the run unresumable.
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert train_micro(whole, scene_cache) == 0
    step = Trainer.step

    def dies_at_the_third_step(self: Trainer, batch: dict[str, Any]) -> dict[str, float]:
        if self.position.step == 2:  # steps 1 and 2 done and checkpointed
            raise Killed
        return step(self, batch)

    monkeypatch.setattr(Trainer, "step", dies_at_the_third_step)
    with pytest.raises(Killed):
        train_micro(cut, scene_cache)
    monkeypatch.undo()
    log = cut / "metrics.jsonl"
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 2]
    log.write_text(log.read_text() + '{"step": 3, "lo')
    assert train_micro(cut, scene_cache, "--resume") == 0
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 2, 3]
    a = torch.load(whole / "final.pt", weights_only=True)["model"]
    b = torch.load(cut / "final.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
