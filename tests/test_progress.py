"""Progress bars: live on a terminal; in a log, silent for a minute, then whole lines."""

from __future__ import annotations

import io
import sys

import pytest

import sparsekit.progress as progress
from sparsekit.progress import LogLines, progress_bar


def test_log_lines_turns_each_redraw_into_a_line_without_returns_or_cursor_moves():
    log = io.StringIO()
    lines = LogLines(log)
    lines.write("\rtrain:  10%|#         | 1/10")
    lines.write("\n\rgrid:  50%|#####     | 1/2\x1b[A")  # a nested bar, one row down and back
    lines.write("\n")
    assert log.getvalue() == "train:  10%|#         | 1/10\ngrid:  50%|#####     | 1/2\n"


def test_off_a_terminal_work_of_under_a_minute_prints_nothing(capsys):
    with progress_bar(total=3, desc="train", unit="step") as bar:
        for _ in range(3):
            bar.update(1)
    assert capsys.readouterr().err == ""


def test_off_a_terminal_a_bar_past_its_interval_prints_whole_lines(capsys, monkeypatch):
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)  # every redraw is due
    with progress_bar(total=3, desc="train", unit="step") as bar:
        for _ in range(3):
            bar.update(1)
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = err.splitlines()
    assert lines[0].startswith("train:   0%") and " 0/3 " in lines[0]
    assert lines[-1].startswith("train: 100%") and " 3/3 " in lines[-1]
    assert all(len(line) <= 100 for line in lines)
    assert len(lines) == 4  # 0/3 to 3/3: closing does not repeat the last one


def test_off_a_terminal_a_bar_that_moved_since_its_last_line_ends_with_its_count(
    capsys, monkeypatch
):
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)
    with progress_bar(total=3, desc="train", unit="step", miniters=2) as bar:
        for _ in range(3):  # a line at 0/3 and 2/3 only
            bar.update(1)
    counts = [line.split("|")[2].split()[0] for line in capsys.readouterr().err.splitlines()]
    assert counts == ["0/3", "2/3", "3/3"]


def test_on_a_terminal_the_bar_is_redrawn_in_place(capsys, monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    with progress_bar(total=2, desc="eval", unit="frame", mininterval=0) as bar:
        bar.update(2)
    err = capsys.readouterr().err
    assert err.startswith("\r") and "2/2" in err.split("\r")[-1]


@pytest.mark.parametrize("terminal", [True, False])
def test_a_disabled_bar_shows_nothing_anywhere(capsys, monkeypatch, terminal):
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: terminal, raising=False)
    with progress_bar(total=2, desc="train", enabled=False) as bar:
        bar.update(2)
    assert capsys.readouterr().err == ""
