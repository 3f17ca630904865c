"""Shared fixtures: running the `sparsekit` command line in-process and as a real process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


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
