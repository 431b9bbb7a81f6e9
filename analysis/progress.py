"""A progress bar on stderr for long work (big logs, many frames); silent when stderr is not a terminal."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int, every: float = 0.2) -> None:
        self.label, self.total, self.every = label, max(total, 1), every
        self.count = 0
        self.shown = 0.0
        self.enabled = sys.stderr.isatty()

    def advance(self, n: int = 1) -> None:
        self.count += n
        if self.enabled and time.monotonic() - self.shown >= self.every:
            self.shown = time.monotonic()
            self._draw()

    def _draw(self) -> None:
        frac = min(self.count / self.total, 1.0)
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r{self.label:<10} [{bar:<30}] {100 * frac:5.1f} %")
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            self.count = self.total
            self._draw()
            sys.stderr.write("\n")
