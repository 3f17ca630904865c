"""Long work, audit 3: a disk that refuses a write mid-run, a scene worker killed, a resume
that says it resumes, and a bf16 distilling run killed between checkpoints.

Kills are deterministic, as in the earlier audits: a call that raises, or a child that
SIGKILLs itself at a chosen call. None of these tests sleeps to time a kill.
"""

from __future__ import annotations

import errno
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest
import torch
from long_work import micro_cache, sets, weights
from malformed import MICRO, one_error_line

from sparsekit.cli import main
from sparsekit.data import synthetic
from sparsekit.data.config import DataConfig
from sparsekit.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
FULL = "No space left on device"


def killed_at_step(argv: list[str], n: int) -> int:
    """Run `sparsekit ARGV` in a child that SIGKILLs itself as its n-th training step begins;
    returns the child's status."""
    child = textwrap.dedent(
        f"""
        import os, signal, sys
        from sparsekit.cli import main
        from sparsekit.train.loop import Trainer
        step, calls = Trainer.step, [0]
        def killed(self, batch):
            calls[0] += 1
            if calls[0] == {n}:
                os.kill(os.getpid(), signal.SIGKILL)
            return step(self, batch)
        Trainer.step = killed
        sys.exit(main({argv!r}))
        """
    )
    # No pipes: orphaned DataLoader workers would hold them open.
    return subprocess.run(
        [sys.executable, "-c", child],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    ).returncode


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return micro_cache(tmp_path_factory, "audit3-cache")


@pytest.fixture(scope="module")
def dense(cache, tmp_path_factory) -> Path:
    """A one-step dense micro run: a teacher for distillation, weights for an evaluation."""
    out = tmp_path_factory.mktemp("audit3-dense") / "run"
    assert main(["train", str(MICRO), "--out", str(out), *sets(cache)]) == 0
    return out / "final.pt"


# --- a disk that refuses a write --------------------------------------------------------------


def full_disk_at_save(monkeypatch, n: int) -> list[bytes]:
    """torch.save writes half a file and fails with ENOSPC at its n-th call; returns the
    bytes of the checkpoints written before."""
    save, written = torch.save, []

    def full(payload, target, *args, **kwargs):
        if len(written) + 1 == n:
            Path(target).write_bytes(b"half a checkpoint")
            raise OSError(errno.ENOSPC, FULL)
        save(payload, target, *args, **kwargs)
        written.append(Path(target).read_bytes())

    monkeypatch.setattr(torch, "save", full)
    return written


def test_a_disk_full_at_a_checkpoint_is_one_line_and_keeps_the_last_good_one(
    cli, cache, tmp_path, monkeypatch
):
    """Before: an OSError traceback (status 1), saying neither what was kept nor how to go on."""
    run = tmp_path / "run"
    argv = ["train", str(MICRO), "--out", str(run), *sets(cache, "train.steps=3")]
    written = full_disk_at_save(monkeypatch, 2)  # the checkpoint of step 2
    code, _, err = cli(*argv)
    assert code == 2
    assert one_error_line(err) == (
        f"error: {run / 'last.pt'}: cannot be written ({FULL}) after step 2; the last good "
        f"checkpoint is {run / 'last.pt'}; free some space (or make the folder writable) and "
        "continue with --resume"
    )
    assert (run / "last.pt").read_bytes() == written[0]  # step 1's, whole
    assert sorted(p.name for p in run.iterdir()) == ["last.pt", "metrics.jsonl", "recipe.toml"]
    monkeypatch.undo()  # space freed
    code, _, err = cli(*argv, "--resume")
    assert code == 0
    assert f"resuming micro at step 1 of 3 from {run / 'last.pt'}" in err.splitlines()
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


def test_a_disk_full_at_the_first_checkpoint_says_to_run_again_not_to_resume(
    cli, cache, tmp_path, monkeypatch
):
    run = tmp_path / "run"
    full_disk_at_save(monkeypatch, 1)
    code, _, err = cli("train", str(MICRO), "--out", str(run), *sets(cache))
    assert code == 2
    assert one_error_line(err).endswith(
        "after step 1; no checkpoint was written before; free some space (or make the folder "
        "writable) and run it again"
    )
    assert not (run / "last.pt").exists()


def test_a_disk_full_while_the_training_log_is_appended_is_one_line(
    cli, cache, tmp_path, monkeypatch
):
    """Before: an OSError traceback from the log's write (a folder made read-only)."""
    real_open = open
    run = tmp_path / "run"

    def refusing(file, mode="r", *args, **kwargs):
        if str(file) == str(run / "metrics.jsonl") and "a" in mode:
            raise OSError(errno.EROFS, "Read-only file system")
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr("builtins.open", refusing)
    code, _, err = cli("train", str(MICRO), "--out", str(run), *sets(cache))
    assert code == 2
    assert one_error_line(err).startswith(
        f"error: {run / 'metrics.jsonl'}: cannot be written (Read-only file system) after step 1"
    )


@pytest.mark.parametrize(
    ("refuse", "code", "reason"),
    [("fsync", errno.ENOSPC, FULL), ("mkstemp", errno.EROFS, "Read-only file system")],
)
def test_relevance_whose_disk_refuses_a_write_is_one_line_and_keeps_the_earlier_file(
    cli, cache, tmp_path, monkeypatch, refuse, code, reason
):
    """Before: the OSError as a traceback. A full disk often shows only at fsync; a folder
    made read-only, when the temporary file is made."""
    out = tmp_path / "rel"
    out.mkdir()
    (out / "labels.json").write_text("{}", encoding="utf-8")

    def refused(*args, **kwargs):
        raise OSError(code, reason)

    monkeypatch.setattr(os if refuse == "fsync" else tempfile, refuse, refused)
    status, _, err = cli("relevance", str(MICRO), "--out", str(out), *sets(cache))
    assert status == 2
    assert one_error_line(err) == (
        f"error: {out / 'labels.json'}: cannot be written ({reason}); the file there, if any, is "
        "as it was: free some space (or make the folder writable) and run the command again"
    )
    assert (out / "labels.json").read_text(encoding="utf-8") == "{}"
    assert sorted(p.name for p in out.iterdir()) == ["labels.json"]


def test_an_eval_whose_disk_fills_is_one_line(cli, cache, dense, tmp_path, monkeypatch):
    """Before: a traceback from the submission's write. A full disk often shows only when the
    written data is flushed to it, at fsync."""
    out = tmp_path / "eval"

    def full(fd):
        raise OSError(errno.ENOSPC, FULL)

    monkeypatch.setattr(os, "fsync", full)
    code, _, err = cli("eval", str(MICRO), "--checkpoint", str(dense), "--out", str(out),
                       *sets(cache))  # fmt: skip
    assert code == 2
    assert one_error_line(err).startswith(f"error: {out / 'predictions.json'}: cannot be written")
    assert sorted(p.name for p in out.iterdir()) == []


def test_a_full_disk_at_a_grid_s_results_line_is_one_line_and_keeps_the_earlier_lines(tmp_path):
    from sparsekit.grid.results import append_result

    path = tmp_path / "results.jsonl"
    append_result(path, {"run": "a"})
    fd_write = os.write

    def full(fd, data):
        fd_write(fd, data[:5])
        raise OSError(errno.ENOSPC, FULL)

    os.write = full
    try:
        with pytest.raises(UserError) as refusal:
            append_result(path, {"run": "b"})
    finally:
        os.write = fd_write
    assert str(refusal.value) == (
        f"{path}: cannot be written ({FULL}); the runs finished before are kept in it: free "
        "some space (or make the folder writable) and continue with --resume"
    )
    assert path.read_bytes().startswith(b'{"run": "a"}\n')
    append_result(path, {"run": "c"})  # space freed: the torn half line is cut away
    assert [json.loads(x) for x in path.read_text().splitlines()] == [{"run": "a"}, {"run": "c"}]


# --- a scene worker killed ----------------------------------------------------------------------


def test_a_scene_worker_killed_mid_generation_is_one_line_and_keeps_the_whole_scenes(
    tmp_path, monkeypatch
):
    """Before: a BrokenProcessPool traceback. The workers are forked here (not spawned), so
    that they inherit the scene generator that kills its worker at scene 1."""
    cfg = DataConfig(
        train_scenes=8, frames_per_scene=1, image_height=32, image_width=96, cache_dir=str(tmp_path)
    )
    generate = synthetic.generate_scene

    def killing(cfg, split, index, folder):
        if index == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        return generate(cfg, split, index, folder)

    fork = multiprocessing.get_context("fork")
    monkeypatch.setattr(synthetic, "generate_scene", killing)
    monkeypatch.setattr(synthetic.multiprocessing, "get_context", lambda _: fork)
    with pytest.raises(UserError) as refusal:
        synthetic.synthetic_split(cfg, "train", workers=2)
    folder = synthetic.split_folder(cfg, "train")
    whole = sorted(p.parent.name for p in folder.glob("scene-*/annotations.npz"))
    assert "scene-0001" not in whole
    assert str(refusal.value) == (
        f"{folder.parent}: a process generating the train scenes ended abruptly (killed, or out "
        f"of memory); {len(whole)} of 8 scenes are cached whole and a rerun generates only the "
        "others: run the command again, or first `sparsekit data prepare RECIPE --workers 1` "
        "(one process)"
    )
    for name in whole:
        assert synthetic.load_scene(folder / name / "annotations.npz").sample_tokens


# --- a resume says it resumes -------------------------------------------------------------------


def test_a_grid_killed_before_its_first_run_finished_says_it_resumes_and_from_which_step(
    cache, tmp_path
):
    """Before: the rerun (a demo's, or `--resume` of a grid none of whose runs had finished)
    printed only the table, piped: nothing said it took up the killed attempt's training."""
    grid = tmp_path / "grid.toml"
    override = f"'data.cache_dir=\"{cache}\"'"
    grid.write_text(
        f'name = "t"\nrecipe = "{MICRO}"\nseeds = [0]\nset = [{override}, "train.threads=1"]\n'
        f'[pretrain]\nrecipe = "{MICRO}"\n'
        f'[bench]\nrecipe = "{MICRO}"\nrepeats = 1\nwarmup = 0\n'
        "[finetune]\nsteps = 2\ncheckpoint_every = 1\n"
        '[[rows]]\nname = "dense"\nstrategy = { name = "dense" }\n',
        encoding="utf-8",
    )
    out = tmp_path / "out"
    # Step 1 pre-trains; step 3 is the fine-tuning's second, after its checkpoint of step 1.
    assert killed_at_step(["demo", "--grid", str(grid), "--out", str(out)], 3) == -signal.SIGKILL
    rerun = subprocess.run(
        [sys.executable, "-m", "sparsekit", "demo", "--grid", str(grid), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert rerun.returncode == 0, rerun.stderr
    assert rerun.stderr.splitlines() == [
        f"resuming grid t: 0 of 1 runs finished in {out / 'results.jsonl'}; to run: dense-s0",
        f"resuming dense-s0 at step 1 of 2 from {(out / 'runs/dense-s0/last.pt').resolve()}",
    ]
    assert rerun.stdout.splitlines()[0].startswith("dense-s0: NDS ")  # the row's summary


# --- exact resume ---------------------------------------------------------------------------------


def test_a_bf16_distilling_run_with_workers_killed_between_checkpoints_resumes_bit_exactly(
    cache, dense, tmp_path
):
    """DynamicViT's teacher, bf16 autocast, augmentation drawn in a DataLoader worker, and a
    kill at step 3 of 4 (last.pt holds step 2): the resumed weights are an uninterrupted
    run's, bit for bit."""
    common = sets(
        cache,
        "train.steps=4",
        "train.checkpoint_every=2",
        "train.bf16=true",
        "train.workers=1",
        "data.augment.enabled=true",
        "strategy.name=dynamicvit",
        "strategy.tkr=0.5",
        f"train.init={dense}",
    )
    straight = tmp_path / "straight"
    assert main(["train", str(MICRO), "--out", str(straight), *common]) == 0
    run = tmp_path / "run"
    argv = ["train", str(MICRO), "--out", str(run), *common]
    assert killed_at_step(argv, 3) == -signal.SIGKILL
    assert torch.load(run / "last.pt", weights_only=True)["position"]["step"] == 2
    assert main([*argv, "--resume"]) == 0
    a, b = weights(straight / "final.pt"), weights(run / "final.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
