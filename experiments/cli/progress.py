"""The command line's progress bar (shown only for runs that take a while)."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO


class ProgressBar:
    """A one-line progress bar on ``stream``, shown only once a run takes longer than ``delay`` seconds.

    Called as ``bar(done, total)`` (the runner's progress callback).
    """

    def __init__(self, label: str, stream: TextIO | None = None, delay: float = 1.5, width: int = 30) -> None:
        self.label, self.stream, self.delay, self.width = label, stream or sys.stderr, delay, width
        self._start = time.perf_counter()
        self._last = -math.inf
        self.shown = False
        self.open = False  # a line is on the stream without its newline

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        elapsed = now - self._start
        finished = done >= total
        if elapsed < self.delay and not self.shown:
            return
        if not finished and now - self._last < 0.1:
            return
        self._last = now
        filled = int(self.width * done / max(total, 1))
        bar = "#" * filled + "-" * (self.width - filled)
        self.stream.write(f"\r{self.label:<24} [{bar}] {done:>5}/{total} {elapsed:6.1f} s")
        if finished:
            self.stream.write("\n")
        self.stream.flush()
        self.shown, self.open = True, not finished
