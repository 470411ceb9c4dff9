"""One progress line on a stream: redrawn in place on a terminal, a plain line per update in a log file."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """``bar(done, total, text, prefix)`` draws ``prefix[####....] text``; ``elapsed`` is the seconds since it was made.

    On a terminal the line is redrawn in place (and ended at ``done == total``); elsewhere (a log file, CI) each
    call the caller lets through is one line, so callers thin their updates there (``interactive``)."""

    def __init__(self, stream=None, width: int = 30):
        self.stream, self.width, self.start = stream or sys.stderr, width, time.perf_counter()

    @property
    def interactive(self) -> bool:
        """Whether the stream is a terminal."""
        return getattr(self.stream, "isatty", lambda: False)()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def __call__(self, done: int, total: int, text: str, prefix: str = "") -> None:
        filled = int(self.width * done / max(total, 1))
        line = f"{prefix}[{'#' * filled}{'.' * (self.width - filled)}] {text}"
        if self.interactive:
            self.stream.write(f"\r{line}" + ("\n" if done == total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
