"""Kills at chosen moments of a grid or a training, then `--resume`: what the kill-fuzz audit of
the micro grid found. A SIGKILL runs no clean-up, so its leftovers are planted by hand."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from grid_builders import micro_grid

from sparsekit.atomic import remove_stale_temps
from sparsekit.cli import main
from sparsekit.grid import runner
from sparsekit.grid.expand import load_grid
from sparsekit.grid.results import read_results
from sparsekit.train.loop import Trainer

MICRO = Path(__file__).resolve().parent / "micro.toml"


def two_step_grid(folder: Path, cache: Path) -> Path:
    """The micro grid fine-tuning two steps, so a kill can fall between its checkpoints."""
    return micro_grid(folder, cache, steps=2)


@pytest.fixture(scope="module")
def finished(tmp_path_factory, scene_cache) -> tuple[Path, Path]:
    """The micro grid (dense and random at 0.5) run to the end: (grid file, out)."""
    folder = tmp_path_factory.mktemp("grid")
    grid = two_step_grid(folder, scene_cache)
    assert main(["grid", str(grid), "--out", str(folder / "out"), "--quiet"]) == 0
    return grid, folder / "out"


# What SIGKILL leaves mid atomic write: mkstemp's `.NAME.XXXXXXXX.tmp` beside the target.
PLANTED = (
    "runs/dense-s0/.last.pt.ab12cd34.tmp",  # a finished run: never trained again
    "runs/dense-s0/.recipe.toml.r81bix1l.tmp",
    "runs/dense-s0/eval/.eval.json.zz_9y8x7.tmp",
    "runs/random-0.5-s0/.last.pt.y47rncfz.tmp",  # the run killed mid-training
    "pretrain/.final.pt.0a1b2c3d.tmp",
    ".results.md.k9k9k9k9.tmp",
    ".frontier.png.qwertyui.tmp",
)


def plant(out: Path, names: tuple[str, ...] = PLANTED) -> None:
    for name in names:
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(b"")


def temps(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in out.rglob(".*") if p.name.endswith(".tmp"))


def test_resume_removes_what_killed_atomic_writes_left_in_every_folder(finished, tmp_path):
    grid, done = finished
    out = tmp_path / "out"
    shutil.copytree(done, out)
    lines = (out / "results.jsonl").read_text().splitlines()
    (out / "results.jsonl").write_text(lines[0] + "\n")  # killed in the second run's training
    (out / "runs" / "random-0.5-s0" / "final.pt").unlink()
    plant(out)
    (out / "runs" / "dense-s0" / ".keep").write_text("not ours")
    (out / "runs" / "dense-s0" / ".notes.tmp").write_text("not ours either")
    assert temps(out) == sorted([*PLANTED, "runs/dense-s0/.notes.tmp"])
    assert main(["grid", str(grid), "--out", str(out), "--resume", "--quiet"]) == 0
    assert [r["run"] for r in read_results(out / "results.jsonl")] == ["dense-s0", "random-0.5-s0"]
    assert temps(out) == ["runs/dense-s0/.notes.tmp"]
    assert (out / "runs" / "dense-s0" / ".keep").read_text() == "not ours"


def test_resume_of_a_finished_grid_removes_leftovers_and_keeps_every_line(finished, tmp_path):
    grid, done = finished
    out = tmp_path / "out"
    shutil.copytree(done, out)
    plant(out)
    before = (out / "results.jsonl").read_bytes()
    assert main(["grid", str(grid), "--out", str(out), "--resume", "--quiet"]) == 0
    assert (out / "results.jsonl").read_bytes() == before
    assert temps(out) == []


def test_merge_rerun_after_a_kill_removes_its_temporary_results(finished, tmp_path):
    _, done = finished
    out = tmp_path / "merged"
    plant(out, (".results.jsonl.abcdefgh.tmp", ".results.csv.12345678.tmp"))
    assert main(["grid", "--merge", str(done), "--out", str(out)]) == 0
    assert [r["run"] for r in read_results(out / "results.jsonl")] == ["dense-s0", "random-0.5-s0"]
    assert temps(out) == []
    assert (out / "frontier.png").read_bytes().startswith(b"\x89PNG")


def test_remove_stale_temps_takes_only_atomic_write_leftovers_of_that_folder(tmp_path):
    names = [".last.pt.ab12cd34.tmp", ".x.tmp", "last.pt.ab12cd34.tmp", ".last.pt.ab12cd3.tmp"]
    for name in names:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".final.pt.ab12cd34.tmp").write_bytes(b"")
    assert remove_stale_temps(tmp_path) == [tmp_path / ".last.pt.ab12cd34.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*names[1:], "sub"])
    assert remove_stale_temps(tmp_path / "missing") == []


def test_a_run_resumed_after_its_training_is_evaluated_and_timed_under_train_threads(
    tmp_path, monkeypatch, scene_cache
):
    # Killed during evaluation or timing: final.pt is there, so training (which set the
    # threads in the uninterrupted grid) is skipped; the numbers must still come from
    # train.threads, not the machine's default (measured: NDS off in the 9th digit and the
    # latency taken on 2 threads instead of 1).
    grid = load_grid(two_step_grid(tmp_path, scene_cache), ["train.threads=1"], out=tmp_path / "o")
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
    plant(cut, (".last.pt.ab12cd34.tmp", ".metrics.jsonl.ab12cd34.tmp"))
    assert train_micro(cut, scene_cache, "--resume") == 0
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 2, 3]
    assert temps(cut) == []
    a = torch.load(whole / "final.pt", weights_only=True)["model"]
    b = torch.load(cut / "final.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_atomic_writes_give_files_the_umask_s_permissions_not_mkstemp_s(tmp_path):
    import os
    import stat

    from sparsekit.atomic import atomic_write_text
    from sparsekit.train.checkpoint import save_checkpoint

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.toml", "x = 1\n")
        save_checkpoint(tmp_path / "b.pt", {"model": {}})
        (tmp_path / "c.txt").write_text("plain open()")
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == {"a.toml": 0o644, "b.pt": 0o644, "c.txt": 0o644}


def test_an_atomic_write_of_the_longest_name_a_folder_takes_is_swept_as_its_own(tmp_path):
    """A file name may have 255 bytes; the temporary one had added 14 to it, so a name of 242
    or more failed to write ('File name too long'). Two such names sharing their first 200
    characters keep their temporary files apart."""
    from sparsekit.atomic import atomic_target, atomic_write_text

    long_a, long_b = "a" * 250 + ".png", "a" * 250 + ".svg"
    atomic_write_text(tmp_path / long_a, "x")
    assert (tmp_path / long_a).read_text() == "x"
    with atomic_target(tmp_path / long_a) as tmp_a, atomic_target(tmp_path / long_b) as tmp_b:
        tmp_a.write_text("a")
        tmp_b.write_text("b")
        assert len(tmp_a.name) <= 255 and tmp_a.name != tmp_b.name
        # As a kill leaves them: only the target named loses its temporary file.
        assert remove_stale_temps(tmp_path, name=long_b) == [tmp_b]
        assert tmp_a.exists()
        tmp_b.write_text("b")  # for the rename at the block's end
    assert (tmp_path / long_a).read_text() == "a" and (tmp_path / long_b).read_text() == "b"
