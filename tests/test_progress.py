"""The progress line of `print` and `simulate` (cli/progress.py) on a fake terminal and in a pipe; the real
terminal (a pty) is in test_print.py."""

from __future__ import annotations

import io
import re

import pytest
from machines import make_machine

from cdpr_printer.cli.progress import Progress
from cdpr_printer.host.heaters import heaters_for


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def segments(text: str) -> list[str]:
    return [s for s in re.split(r"[\r\n]", re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)) if s.strip()]


@pytest.mark.parametrize("columns", [80, 52])
def test_on_a_terminal_every_redraw_fits_its_width_and_a_message_has_its_own_line(monkeypatch, columns):
    monkeypatch.setenv("COLUMNS", str(columns))
    heaters = heaters_for(make_machine())
    heaters["extruder"].set_target(215.0, 0.0)
    out = FakeTerminal()
    bar = Progress(out, print_time_s=4000.0, heaters=heaters)
    bar.bar.mininterval = 0  # every call redraws (the 0.2 s rate limit is wall-clock)
    bar.waiting(65.0)
    for k in range(1, 6):
        bar(k * 1000, 10_000, 123456 + k, 1234, 3600.0 + k)
    bar.write("echo: a message from M118")
    bar(9_000, 10_000, 999_999, 9999, 3700.0)
    bar.done()
    segs = segments(out.getvalue())
    assert max(len(s) for s in segs) <= columns
    assert any(s.startswith("heating E 25/215°C 1:05") for s in segs)
    assert any(s.startswith("line 123461 layer 1234 1:00:05 6:35 left") and "50%|" in s for s in segs)
    assert "echo: a message from M118" in segs  # whole: cleared bar before it, redrawn after
    assert out.getvalue().endswith("\n")  # done(): the cursor on a line of its own for the summary


def test_in_a_pipe_the_progress_is_plain_lines_at_most_every_5_s():
    out = io.StringIO()
    bar = Progress(out, print_time_s=None)
    bar(500, 1000, 42, None, 12.0)
    bar(600, 1000, 43, None, 13.0)  # within 5 s of the first: not printed
    bar.write("a message")
    assert out.getvalue().splitlines() == [" 50.0 % line 42 layer - 0:12", "a message"]
    bar.done()
