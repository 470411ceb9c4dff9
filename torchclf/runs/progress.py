"""One progress line on a stream: a tqdm bar on a terminal, a plain line per update in a log file (CI)."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """``bar(done, total, text, prefix)``: a tqdm bar ``prefix`` with ``text`` beside it on a terminal; elsewhere each
    call the caller lets through is one plain line ``prefix done/total text``, so callers thin their updates there
    (``interactive``). ``elapsed`` is the seconds since it was made."""

    def __init__(self, stream=None):
        self.stream, self.start = stream or sys.stderr, time.perf_counter()
        self._bar = None

    @property
    def interactive(self) -> bool:
        """Whether the stream is a terminal."""
        return getattr(self.stream, "isatty", lambda: False)()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def __call__(self, done: int, total: int, text: str, prefix: str = "") -> None:
        if not self.interactive:
            self.stream.write(f"{prefix}{done}/{total} {text}\n")
            self.stream.flush()
            return
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=prefix.rstrip(), file=self.stream, leave=True, dynamic_ncols=True,
                             bar_format="{desc} {bar} {n_fmt}/{total_fmt} {postfix}")
        self._bar.n = done
        self._bar.set_postfix_str(text, refresh=False)
        self._bar.refresh()
        if done >= total:
            self._bar.close()
            self._bar = None
