"""A tiny progress bar on stderr (no dependency).

``ProgressBar(total, label)`` draws ``label [#####.....] 50/100 12.3/s`` on one line of a
terminal, redrawn at most every ``min_interval_s``. On a stream that is not a terminal it draws
nothing unless ``enabled=True``; then it writes a plain line at every 10 % instead
(``label: frame 30/100 (30%, 1.2 s)``), so logs of long runs show progress without carriage
returns.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """A one-line progress bar: :meth:`update` with the count done, :meth:`close` at the end."""

    def __init__(
        self,
        total: int,
        label: str = "",
        stream: TextIO | None = None,
        enabled: bool | None = None,
        width: int = 30,
        min_interval_s: float = 0.1,
        unit: str = "frame",
    ) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.unit = unit
        self._last_percent = -1
        self.width = width
        self.min_interval_s = min_interval_s
        self._start = time.perf_counter()
        self._last_draw = -float("inf")
        self.done = 0

    def update(self, done: int, total: int | None = None) -> None:
        """Set the count done (and optionally the total) and redraw if due."""
        self.done = int(done)
        if total is not None:
            self.total = int(total)
        if not self.enabled:
            return
        now = time.perf_counter()
        if not self.tty:
            percent = 100 * self.done // self.total if self.total else 100
            if percent != self._last_percent and (percent % 10 == 0 or self.done >= self.total):
                self._last_percent = percent
                self.stream.write(f"{self.label}: {self.unit} {self.done}/{self.total} "
                                  f"({percent}%, {now - self._start:.1f} s)\n")
                self.stream.flush()
            return
        if now - self._last_draw >= self.min_interval_s or done >= self.total:
            self._last_draw = now
            self._draw(now)

    def __call__(self, done: int, total: int) -> None:
        """Progress-callback form: ``bar(done, total)``."""
        self.update(done, total)

    def _draw(self, now: float) -> None:
        fraction = self.done / self.total if self.total else 1.0
        filled = int(round(self.width * min(max(fraction, 0.0), 1.0)))
        rate = self.done / max(now - self._start, 1e-9)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {rate:.1f}/s")
        self.stream.flush()

    def close(self) -> None:
        """Finish the line."""
        if self.enabled and self.tty:
            self._draw(time.perf_counter())
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
