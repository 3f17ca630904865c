"""Long work, audit 2: real processes killed at chosen moments, rerun with --resume.

Kills are deterministic, as in test_long_work_audit.py: a call that raises, or a child that
SIGKILLs itself at a chosen call; a second process is started from inside the first at a
chosen call. None of these tests sleeps to time a kill.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from long_work import sets, weights
from malformed import MICRO

from sparsekit.cli import main
from sparsekit.grid.results import read_results
from sparsekit.train.loop import Trainer

ROOT = Path(__file__).resolve().parents[1]
# tests/train's micro recipe: two train scenes of three frames in two streams, so an epoch is
# three batches of two and a checkpoint every two steps falls mid-epoch; augmentation on.
STREAMS = ROOT / "tests" / "train" / "micro.toml"


class Killed(BaseException):
    """A kill, as far as the code under test can tell: nothing after it runs."""


def same_weights(a: Path, b: Path) -> bool:
    x, y = weights(a), weights(b)
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


def logged(run: Path) -> list[dict]:
    """metrics.jsonl without its wall-clock field."""
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k != "seconds"} for x in lines]


def sparsekit(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sparsekit", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


def killed_at_step(monkeypatch, n: int, then=None) -> None:
    """Trainer.step raises Killed at its n-th call (after `then()`, where given)."""
    step = Trainer.step
    calls = [0]

    def counted(self, batch):
        calls[0] += 1
        if calls[0] == n:
            if then is not None:
                then()
            else:
                raise Killed
        return step(self, batch)

    monkeypatch.setattr(Trainer, "step", counted)


def killed_at_third_step(argv: list[str]) -> str:
    """A Python program that runs `sparsekit ARGV` and SIGKILLs itself at the third step."""
    return textwrap.dedent(
        f"""
        import os, signal, sys
        from sparsekit.cli import main
        from sparsekit.train.loop import Trainer
        step, calls = Trainer.step, [0]
        def killed_at_third(self, batch):
            calls[0] += 1
            if calls[0] == 3:
                os.kill(os.getpid(), signal.SIGKILL)
            return step(self, batch)
        Trainer.step = killed_at_third
        sys.exit(main({argv!r}))
        """
    )


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("audit2-cache")
    for recipe in (MICRO, STREAMS):
        assert main(["data", "prepare", str(recipe), "--set", f"data.cache_dir={folder}"]) == 0
    return folder


@pytest.fixture(scope="module")
def straight(cache, tmp_path_factory) -> Path:
    """An uninterrupted four-step run of the grid micro recipe."""
    out = tmp_path_factory.mktemp("audit2-straight") / "run"
    assert main(["train", str(MICRO), "--out", str(out), *sets(cache, "train.steps=4")]) == 0
    return out


# --- two processes on one folder ------------------------------------------------------------


def test_a_second_resume_of_a_run_being_trained_is_refused_and_the_run_stays_exact(
    cache, straight, tmp_path, monkeypatch, capsys
):
    """Before, nothing stopped a second `train --resume` of a folder another process was
    training: both ran to the end, every step's line was in metrics.jsonl twice, interleaved,
    and last.pt and final.pt were whichever process wrote last."""
    run = tmp_path / "run"
    args = ["train", str(MICRO), "--out", str(run), *sets(cache, "train.steps=4")]
    killed_at_step(monkeypatch, 3)
    with pytest.raises(Killed):
        main(args)
    second: list[subprocess.CompletedProcess] = []
    # At the resumed run's first step, a second process resumes the same folder.
    killed_at_step(monkeypatch, 1, then=lambda: second.append(sparsekit(*args, "--resume")))
    assert main([*args, "--resume"]) == 0
    capsys.readouterr()
    (refused,) = second
    assert refused.returncode == 2, refused.stderr[-2000:]
    assert refused.stderr == (
        f"error: {run}: another process is running a training in this folder now; two at "
        "once would interleave their writes: wait for it to end (or stop it) and run again, "
        "or give a new --out\n"
    )
    assert [r["step"] for r in logged(run)] == [1, 2, 3, 4]
    assert logged(run) == logged(straight)
    assert same_weights(run / "final.pt", straight / "final.pt")


GRID = """\
name = "a2"
recipe = "{micro}"
seeds = [0]
set = ['data.cache_dir="{cache}"', "train.threads=1"]

[pretrain]
recipe = "{micro}"

[finetune]
steps = 1

[bench]
recipe = "{micro}"
repeats = 1
warmup = 0

[[rows]]
name = "dense"
strategy = {{ name = "dense" }}

[[rows]]
name = "random-0.5"
strategy = {{ name = "random", tkr = 0.5 }}
"""


def test_a_second_grid_resume_into_a_running_grid_is_refused_and_each_run_is_there_once(
    cache, tmp_path, monkeypatch, capsys
):
    """Before, two `grid --resume` of one OUT both ran every pending run and appended it: each
    run twice in results.jsonl (a seed counted twice in the tables' means), and each swept the
    temporary files the other was writing. A merge into it is refused alike."""
    from sparsekit.grid import runner

    grid = tmp_path / "grid.toml"
    grid.write_text(GRID.format(micro=MICRO, cache=cache))
    out = tmp_path / "out"
    args = ["grid", str(grid), "--out", str(out), "--quiet"]
    execute = runner.execute_run
    seen: list[subprocess.CompletedProcess] = []

    def first_run_then_others(run, *rest):
        if not seen:  # the grid is running: OUT exists, the pre-training is done
            seen.append(sparsekit(*args, "--resume"))
            seen.append(sparsekit("grid", "--merge", str(tmp_path / "shard"), "--out", str(out)))
        return execute(run, *rest)

    (tmp_path / "shard").mkdir()
    (tmp_path / "shard" / "results.jsonl").write_text("")
    monkeypatch.setattr(runner, "execute_run", first_run_then_others)
    assert main(args) == 0
    capsys.readouterr()
    for refused, what in zip(seen, ("a grid", "a grid or merge"), strict=True):
        assert refused.returncode == 2, refused.stderr[-2000:]
        assert refused.stderr.startswith(
            f"error: {out}: another process is running {what} in this folder now"
        ), refused.stderr[-2000:]
    assert [r["run"] for r in read_results(out / "results.jsonl")] == ["dense-s0", "random-0.5-s0"]


def test_a_folder_is_held_by_the_process_alone_not_by_its_forked_workers(tmp_path):
    """DataLoader workers are forked: had they kept the lock, a resume right after a SIGKILL
    would be refused until the orphaned workers noticed and ended."""
    from sparsekit.train.lock import hold_folder

    child = textwrap.dedent(
        f"""
        import os, signal, sys
        from pathlib import Path
        from sparsekit.train.lock import hold_folder
        with hold_folder(Path({str(tmp_path)!r}), "a test"):
            if os.fork() == 0:  # a worker that lingers after its parent
                sys.stdin.read()
                os._exit(0)
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    with subprocess.Popen([sys.executable, "-c", child], stdin=subprocess.PIPE, cwd=ROOT) as p:
        assert p.wait(timeout=60) == -signal.SIGKILL
        try:
            with hold_folder(tmp_path, "a test"):  # the worker still runs, reading stdin
                pass
        finally:
            p.stdin.close()  # the worker ends


# --- exact resume ---------------------------------------------------------------------------


def test_a_run_with_worker_processes_killed_mid_epoch_resumes_exactly(cache, tmp_path):
    """Before, workers drew the augmentation from generators seeded when they started, and
    took the batches in turn: a run resumed mid-epoch gave each later sample another worker's
    draws, and its weights and losses differed from an uninterrupted run's."""
    common = sets(cache, "train.workers=2")
    straight = tmp_path / "straight"
    assert main(["train", str(STREAMS), "--out", str(straight), *common]) == 0
    run = tmp_path / "run"
    argv = ["train", str(STREAMS), "--out", str(run), *common]
    child = killed_at_third_step(argv)  # last.pt holds step 2, within the first epoch
    # No pipes: the orphaned workers would hold them open.
    code = subprocess.run(
        [sys.executable, "-c", child],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    ).returncode
    assert code == -signal.SIGKILL
    assert torch.load(run / "last.pt", weights_only=True)["position"]["batch"] == 2
    assert main([*argv, "--resume"]) == 0  # at once: the orphaned workers hold no lock
    assert logged(run) == logged(straight)
    assert same_weights(run / "final.pt", straight / "final.pt")


def test_a_resumed_max_minutes_run_killed_before_its_end_leaves_no_earlier_final_pt(
    cache, straight, tmp_path, monkeypatch
):
    """Before, a run stopped by train.max_minutes, resumed and killed kept the stop's final.pt
    beside a later last.pt and log: it read as the run's result (and a grid took the run for
    trained, never resuming it)."""
    run = tmp_path / "run"
    args = ["train", str(MICRO), "--out", str(run), *sets(cache, "train.steps=4")]
    assert main([*args, "--set", "train.max_minutes=1e-9"]) == 0  # stops after one step
    assert (run / "final.pt").is_file() and [r["step"] for r in logged(run)] == [1]
    killed_at_step(monkeypatch, 2)
    with pytest.raises(Killed):
        main([*args, "--resume"])
    assert not (run / "final.pt").exists()
    monkeypatch.undo()  # the kill
    assert main([*args, "--resume"]) == 0
    assert logged(run) == logged(straight)
    assert same_weights(run / "final.pt", straight / "final.pt")


# --- relevance ------------------------------------------------------------------------------


def test_a_relevance_rerun_killed_before_its_summary_leaves_no_earlier_summary(
    cache, tmp_path, monkeypatch, cli
):
    """Before, a rerun with another --margin killed after labels.json kept the earlier
    summary.json beside the new labels: it gave the old margin for them."""
    import sparsekit.commands.relevance as relevance

    out = tmp_path / "rel"
    args = ["relevance", str(MICRO), "--out", str(out), "--set", f"data.cache_dir={cache}"]
    assert cli(*args)[0] == 0
    write = relevance.atomic_write_text

    def killed_at_summary(path: Path, text: str) -> None:
        if path.name == "summary.json":
            raise Killed
        write(path, text)

    monkeypatch.setattr(relevance, "atomic_write_text", killed_at_summary)
    with pytest.raises(Killed):
        cli(*args, "--margin", "3")
    assert not (out / "summary.json").exists()
    monkeypatch.setattr(relevance, "atomic_write_text", write)
    assert cli(*args, "--margin", "3")[0] == 0
    assert json.loads((out / "summary.json").read_text())["margin"] == 3.0
    assert sorted(p.name for p in out.iterdir()) == [
        "cdf.png",
        "distances.npy",
        "labels.json",
        "summary.json",
    ]


def test_sigkill_leaves_no_lock_behind(cache, tmp_path):
    """The lock is the kernel's and ends with its process: a SIGKILLed training's folder
    resumes at once, and the lock leaves no file in it."""
    run = tmp_path / "run"
    argv = ["train", str(MICRO), "--out", str(run), *sets(cache, "train.steps=3")]
    child = killed_at_third_step(argv)
    done = subprocess.run([sys.executable, "-c", child], cwd=ROOT, capture_output=True)
    assert done.returncode == -signal.SIGKILL, done.stderr.decode()[-2000:]
    assert sorted(os.listdir(run)) == ["last.pt", "metrics.jsonl", "recipe.toml"]
    assert main([*argv, "--resume"]) == 0
    assert sorted(os.listdir(run)) == ["final.pt", "last.pt", "metrics.jsonl", "recipe.toml"]
