"""Shared fixtures: running the `sparsekit` command line in-process and as a real process,
torch's thread count restored after every test, and a random-routing micro recipe."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


# torch's thread count when the tests began (a fresh process's, as the subprocesses get).
THREADS = torch.get_num_threads()


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """A command run in-process with `train.threads` (or `--threads`) sets torch's thread count
    for the whole process, in a test or in a fixture it uses: put it back after every test, so
    that no later one runs on another count (float sums then round differently, and exact
    comparisons with a run in a subprocess fail)."""
    yield
    if torch.get_num_threads() != THREADS:
        torch.set_num_threads(THREADS)


@pytest.fixture
def cli(capsys):
    """Run `sparsekit ARGS...` in-process; returns (exit code, stdout, stderr)."""
    from sparsekit.cli import main

    def run(*args: str) -> tuple[int, str, str]:
        code = main(list(args))
        out = capsys.readouterr()
        return code, out.out, out.err

    return run


@pytest.fixture
def cli_process():
    """Run `python -m sparsekit ARGS...` as a child process, with extra paths on PYTHONPATH."""

    def run(*args: str, pythonpath: list[Path] = (), cwd: Path | None = None):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([*map(str, pythonpath), env.get("PYTHONPATH", "")])
        return subprocess.run(
            [sys.executable, "-m", "sparsekit", *args],
            capture_output=True,
            text=True,
            env=env,
            cwd=cwd or ROOT,
            timeout=300,
        )

    return run


@pytest.fixture
def random_recipe(tmp_path: Path) -> Path:
    """The grid tests' micro recipe with random routing to half the tokens before block 1."""
    micro = ROOT / "tests" / "grid" / "micro.toml"
    path = tmp_path / "random.toml"
    path.write_text(
        f'base = "{micro.as_posix()}"\nname = "micro-random"\n\n'
        '[strategy]\nname = "random"\ntkr = 0.5\n\n[strategy.tokens]\nlayers = [1]\n'
    )
    return path
