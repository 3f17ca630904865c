"""Two processes under torchrun (gloo on the CPU): an exact resume, the logged loss, a NaN on
one process, a clock that runs out on one process, and a split too small for the processes.

Each run is `torch.distributed.run --nproc_per_node 2 --standalone` in a new session, killed
as a group where it outlives its timeout (a hang fails the test rather than the suite). The
runs that need to reach into one process go through a driver script that wraps the detector's
losses (to record them, or to make them NaN on rank 1) or the loop's clock, then runs the CLI.
"""

import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sparsekit.train.loop import LAST

MICRO = Path(__file__).with_name("micro.toml")
# One sample a process; whole scenes, so that each process's stream memory carries from one
# step to the next (a cut at step 1 lands inside both processes' scenes).
SETS = ["--set", "train.batch_size=1", "--set", "data.clip_frames=0"]

DRIVER = """
import json, os, time
from pathlib import Path

import sparsekit.train.loop as loop
from sparsekit.cli import entry
from sparsekit.model.detector import Detector

RANK, MODE = int(os.environ["RANK"]), os.environ.get("AUDIT_MODE", "")
real_losses, calls, jump = Detector.losses, [0], [0.0]


def losses(self, *args):
    terms = real_losses(self, *args)
    if MODE == "nan" and RANK == 1 and calls[0] == 2:  # rank 1's third step only
        terms = {k: v * float("nan") for k, v in terms.items()}
    if MODE == "record":
        with open(Path(os.environ["AUDIT_DIR"]) / f"rank{RANK}.jsonl", "a") as f:
            f.write(json.dumps({k: float(v) for k, v in terms.items()}) + "\\n")
    calls[0] += 1
    if MODE == "clock" and RANK == 0 and calls[0] == 2:  # an hour passes on rank 0 only
        jump[0] = 3600.0
    return terms


class Clock:
    def monotonic(self):
        return time.monotonic() + jump[0]


Detector.losses = losses
loop.time = Clock()
entry()
"""


def torchrun(target: list[str], env: dict[str, str], timeout: float = 120):
    """`torchrun --nproc_per_node 2 TARGET`; (exit status, stdout, stderr)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"]
    proc = subprocess.Popen(
        [*cmd, "--standalone", *target],
        env={**os.environ, "OMP_NUM_THREADS": "1", **env},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"torchrun hung for {timeout} s: {' '.join(target)}")
    return proc.returncode, out, err


def train_2(cache: Path, out: Path, *args: str, mode: str = "", driver: Path | None = None):
    """`sparsekit train MICRO --out OUT` on two processes (through `driver` in `mode`)."""
    target = [str(driver)] if driver is not None else ["-m", "sparsekit"]
    env = {"SPARSEKIT_CACHE": str(cache), "AUDIT_MODE": mode, "AUDIT_DIR": str(out.parent)}
    return torchrun([*target, "train", str(MICRO), "--out", str(out), *SETS, *args], env)


def metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def only_error(err: str, want: str) -> bool:
    """Whether `want` is printed (by one process or both: their lines may interleave) and no
    other `error:` line is."""
    return err.count(want) >= 1 and err.count("error: ") == err.count(want)


def exits(err: str) -> set[str]:
    """The exit statuses torchrun reports for its failed processes: 2 for a user error; once
    one has failed it stops the other (SIGTERM, -15), which may also abort (-6) tearing down
    its connection to the process that is gone."""
    return set(re.findall(r"exitcode  : (-?\d+)", err))


@pytest.fixture(scope="module")
def driver(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("driver") / "driver.py"
    path.write_text(DRIVER)
    return path


@pytest.fixture(scope="module")
def straight(cache, driver, tmp_path_factory) -> Path:
    """An uninterrupted two-process run of 4 steps, each rank's loss terms recorded."""
    run = tmp_path_factory.mktemp("straight") / "run"
    code, _, err = train_2(cache, run, mode="record", driver=driver)
    assert code == 0, err[-3000:]
    return run


def test_the_logged_loss_is_the_mean_of_the_two_processes_losses(straight):
    ranks = [
        [json.loads(x) for x in (straight.parent / f"rank{r}.jsonl").read_text().splitlines()]
        for r in (0, 1)
    ]
    logged = metrics(straight)
    assert [x["step"] for x in logged] == [1, 2, 3, 4]
    assert len(ranks[0]) == len(ranks[1]) == 4
    for record, mine, theirs in zip(logged, *ranks, strict=True):
        assert abs(mine["loss"] - theirs["loss"]) > 1e-3  # two different samples
        for key in ("loss", "cls", "l1"):  # every term is the plain mean of the two ranks'
            assert record[key] == pytest.approx((mine[key] + theirs[key]) / 2, rel=1e-6)


def test_a_resume_under_torchrun_continues_as_the_uninterrupted_run(cache, straight, tmp_path):
    run = tmp_path / "cut"
    # A stop after the first step (any step outlasts 1e-9 minutes), then --resume without it.
    code, _, err = train_2(cache, run, "--set", "train.max_minutes=1e-9")
    assert code == 0, err[-3000:]
    assert [x["step"] for x in metrics(run)] == [1]
    code, _, err = train_2(cache, run, "--resume")
    assert code == 0, err[-3000:]
    # Rank 1 resumed with its own stream memory and generators, not rank 0's: every later
    # loss and the final weights are the uninterrupted run's.
    assert [x["loss"] for x in metrics(run)] == [x["loss"] for x in metrics(straight)]
    a = torch.load(run / "final.pt", weights_only=True)["model"]
    b = torch.load(straight / "final.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_nan_loss_on_one_process_stops_both_with_the_mean_loss(cache, driver, tmp_path):
    run = tmp_path / "run"
    code, out, err = train_2(cache, run, mode="nan", driver=driver)
    assert code != 0 and "trained micro" not in out
    want = (
        f"error: {run}: loss: loss is nan at step 2 (its term layer0.cls is nan); the last "
        f"good checkpoint is {run / LAST}; lower train.lr or enable train.grad_clip"
    )
    # Every process that printed says the same (rank 0's own loss was finite).
    assert only_error(err, want), err[-3000:]
    assert "2" in exits(err) and exits(err) <= {"2", "-15", "-6"}, err[-3000:]
    assert [x["step"] for x in metrics(run)] == [1, 2] and not (run / "final.pt").exists()
    kept = torch.load(run / LAST, weights_only=True)
    assert kept["position"]["step"] == 2
    assert all(math.isfinite(float(v.abs().max())) for v in kept["model"].values() if v.numel())


def test_a_time_limit_reached_on_one_process_stops_both_at_the_same_step(cache, driver, tmp_path):
    run = tmp_path / "run"
    # Rank 0's clock is an hour ahead from its second step on; rank 1's is not.
    code, out, err = train_2(
        cache, run, "--set", "train.max_minutes=1", mode="clock", driver=driver
    )
    assert code == 0, err[-3000:]
    # Said once for the run, by the main process (each process had said it).
    assert out.count("trained micro") == 1
    assert f"trained micro (strategy dense): {run / 'final.pt'}" in out
    assert [x["step"] for x in metrics(run)] == [1, 2]
    assert torch.load(run / LAST, weights_only=True)["position"]["step"] == 2


def test_a_split_with_fewer_scenes_than_processes_is_one_line_on_each(cache, tmp_path):
    run = tmp_path / "run"
    code, _, err = train_2(cache, run, "--set", "data.train_scenes=1")
    assert code != 0
    want = (
        f"error: {MICRO}: data.train_scenes: an epoch of the train split holds no full batch; "
        "give data.train_scenes at least train.batch_size x processes (1 x 2) scenes"
    )
    assert only_error(err, want), err[-3000:]
    assert "[rank0]: Traceback" not in err and "[rank1]: Traceback" not in err
    assert "2" in exits(err) and exits(err) <= {"2", "-15", "-6"}, err[-3000:]
    assert not run.exists()  # refused before the run folder is made
