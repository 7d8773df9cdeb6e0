"""The progress bar: redrawn in place on a terminal, plain 10 % lines elsewhere, silent if off."""

from __future__ import annotations

import io

from linebackend.progress import ProgressBar


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_terminal_bar_redraws_one_line_and_ends_it():
    stream = FakeTerminal()
    bar = ProgressBar(4, "refine", stream=stream, min_interval_s=0.0)
    for done in range(1, 5):
        bar(done, 4)
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") == 5 and text.endswith("\n") and text.count("\n") == 1
    assert "refine [" + "#" * 30 + "] 4/4" in text


def test_plain_stream_gets_a_line_per_ten_percent():
    stream = io.StringIO()
    bar = ProgressBar(100, "simulate", stream=stream, enabled=True)
    for done in range(1, 101):
        bar(done, 100)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10 and "\r" not in stream.getvalue()
    assert lines[0].startswith("simulate: frame 10/100 (10%")
    assert lines[-1].startswith("simulate: frame 100/100 (100%")


def test_not_a_terminal_and_not_enabled_writes_nothing():
    stream = io.StringIO()
    bar = ProgressBar(3, "x", stream=stream)
    for done in range(1, 4):
        bar(done, 3)
    bar.close()
    assert stream.getvalue() == ""
