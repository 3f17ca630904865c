"""Progress bars for long work: a live bar on a terminal, a plain line a minute in a log.

tqdm redraws its bar in place with carriage returns and cursor moves. Written into a pipe
or a log file (a SLURM job, `make demo | tee`, CI), that is one ever-growing line with escape
codes in it. Off a terminal the bars here print nothing for work shorter than a minute, and
after that a line of their own each minute (`grid abl1-tiny: 46%|... 6/13 [41:02<47:53]`), so
a log shows how far long work has come without drowning what it prints.
"""

from __future__ import annotations

import re
import sys
from typing import IO, Any

from tqdm import tqdm

LOG_INTERVAL_S = 60.0
"""Off a terminal: seconds before a bar's first line and between its lines."""

_CURSOR_MOVES = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class LogLines:
    """A text stream that turns tqdm's in-place redraws into whole lines: each redraw of a bar
    (of any nesting position) becomes one line, without carriage returns or cursor moves."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, text: str) -> int:
        for line in _CURSOR_MOVES.sub("", text).replace("\r", "\n").split("\n"):
            if line.strip():
                self.stream.write(line.rstrip() + "\n")
        self.stream.flush()
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


class LogBar(tqdm):
    """tqdm writing into `LogLines`. Closing redraws the bar once more only if it has moved
    since its last line: a bar whose last line already says `3/3` does not say it twice."""

    def close(self) -> None:
        if not self.disable and self.last_print_n == self.n:
            self.leave = False  # tqdm then clears the bar instead: an empty line, not written
        super().close()


def on_terminal(stream: IO[str]) -> bool:
    """Whether STREAM is a terminal (a closed or detached stream is not)."""
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def progress_bar(*, enabled: bool = True, **options: Any) -> tqdm:
    """A tqdm bar on standard error (OPTIONS are tqdm's: `total`, `desc`, `unit`, ...): live
    on a terminal; elsewhere silent for the first minute, then a line a minute. ENABLED False
    shows nothing (a worker process of a distributed run, a caller that asked for quiet)."""
    stream = sys.stderr
    if not enabled:
        return tqdm(disable=True, **options)
    if on_terminal(stream):
        return tqdm(file=stream, dynamic_ncols=True, **options)
    settings = {
        "file": LogLines(stream),
        "ncols": 100,
        "ascii": True,
        "delay": LOG_INTERVAL_S,
        "mininterval": LOG_INTERVAL_S,
        "miniters": 1,  # every update checks the clock; no monitor thread redraws in between
    }
    return LogBar(**{**settings, **options})
