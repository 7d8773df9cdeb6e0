"""A tiny progress bar on stderr (no dependency).

``ProgressBar(total, label)`` draws ``label [#####.....] 50/100 12.3 fps`` on one line, redrawn
at most every ``min_interval_s``; it draws nothing when the stream is not a terminal (unless
``enabled=True``), so logs and pipes stay clean.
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
    ) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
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
        now = time.perf_counter()
        if self.enabled and (now - self._last_draw >= self.min_interval_s or done >= self.total):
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
        if self.enabled:
            self._draw(time.perf_counter())
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
