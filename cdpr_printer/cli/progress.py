"""The progress line of `print` and `simulate`: at most 80 columns, heating waits shown, messages above it.

    Progress(stream, print_time_s=None, heaters=None)
        (offset, size, line_no, layer, motion_s)   the host's progress_fn: a new position in the file
        .waiting(waited_s)                         the host's wait_fn: the drives hold for the heaters
        .write(message)                            a message on its own line, above the bar
        .done()                                    the bar's last state stays, the cursor on a new line

On a terminal the line is a tqdm bar (it clears itself to print a message above and redraws); in a pipe or
a log, one plain line every PLAIN_EVERY_S seconds. Both fit WIDTH columns (or the terminal, if narrower).
"""

from __future__ import annotations

import shutil
import time

from tqdm import tqdm

WIDTH = 80
PLAIN_EVERY_S = 5.0
TEXT_COLUMNS = 42  # the text before the bar, padded so that the bar does not wander


def _clock(seconds: float) -> str:
    s = int(max(seconds, 0.0) + 0.5)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """See the module docstring."""

    def __init__(self, stream, print_time_s: float | None = None, heaters=None):
        self.stream = stream
        self.total_s = print_time_s
        self.heaters = heaters
        size = shutil.get_terminal_size((WIDTH, 24))  # the fallback where a terminal reports 0 × 0
        self.width = min(WIDTH, size.columns)
        self.tty = stream.isatty()
        self.bar = None
        self._pct = 0.0
        self._last_plain = -PLAIN_EVERY_S
        if self.tty:
            # nrows given: tqdm hides a bar below a terminal's height, and a bare pty says 0
            self.bar = tqdm(total=1000, file=stream, ncols=self.width, nrows=size.lines, mininterval=0.2, leave=True,
                            bar_format="{desc}{percentage:3.0f}%|{bar}|", desc=f"{'starting':<{TEXT_COLUMNS}}")

    def __call__(self, offset: int, size: int, line_no: int, layer, motion_s: float) -> None:
        self._pct = min(max(offset / max(size, 1), 0.0), 1.0)
        left = f" {_clock(self.total_s - motion_s)} left" if self.total_s else ""
        self._show(f"line {line_no} layer {layer if layer not in (None, '') else '-'} {_clock(motion_s)}{left}")

    def waiting(self, waited_s: float) -> None:
        """The drives hold while the heaters come to temperature: which, where they are and how long."""
        hot = []
        for name, h in (self.heaters.by_name.items() if self.heaters is not None else ()):
            if h.target_c > 0 and not h.at_target():
                hot.append(f"{'E' if name == 'extruder' else name[0].upper()} {h.temperature_c:.0f}/{h.target_c:.0f}°C")
        self._show(f"heating {' '.join(hot) if hot else 'done'} {_clock(waited_s)}")

    def _show(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_description_str(f"{text[:TEXT_COLUMNS]:<{TEXT_COLUMNS}}", refresh=False)
            self.bar.n = int(round(self._pct * 1000))
            self.bar.update(0)  # redraws at most every mininterval
            return
        now = time.monotonic()
        if now - self._last_plain >= PLAIN_EVERY_S:
            self._last_plain = now
            self.stream.write(f"{100 * self._pct:5.1f} % {text}"[: self.width] + "\n")
            self.stream.flush()

    def write(self, message: str) -> None:
        if self.bar is not None:
            self.bar.write(message, file=self.stream)
        else:
            self.stream.write(message + "\n")
            self.stream.flush()

    def done(self) -> None:
        if self.bar is not None:
            self.bar.refresh()
            self.bar.close()
            self.bar = None
