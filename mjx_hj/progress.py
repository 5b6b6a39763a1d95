"""A one-line progress bar for long commands: redrawn in place on a terminal, one line per update in a log."""

from __future__ import annotations

import math
import sys
from typing import TextIO

BAR_WIDTH = 30


def eta_text(seconds: float) -> str:
    """``"1 h 02 min"``, ``"3 min 05 s"``, ``"42 s"``, or ``"?"`` when unknown (no rate yet)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600} h {s % 3600 // 60:02d} min"
    if s >= 60:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s} s"


def bar_line(label: str, done: int, total: int, unit: str, rate: float, eta_s: float) -> str:
    """``label [#########.....]  12/50 unit, 0.25 unit/s, ETA 2 min 32 s``."""
    filled = BAR_WIDTH if total <= 0 else min(BAR_WIDTH, BAR_WIDTH * done // total)
    bar = "#" * filled + "." * (BAR_WIDTH - filled)
    width = len(str(total))
    return f"{label} [{bar}] {done:>{width}}/{total} {unit}, {rate:.2f} {unit}/s, ETA {eta_text(eta_s)}"


class ProgressBar:
    """Shows ``bar_line`` on ``stream`` (stderr by default): on a terminal each update redraws the
    line (``close`` ends it); elsewhere (a log file, CI) each update is a line of its own."""

    def __init__(self, label: str, total: int, unit: str, stream: TextIO | None = None):
        self.label, self.total, self.unit = label, total, unit
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.in_place = bool(isatty and isatty())
        self._drawn = 0  # length of the line on screen (in place)

    def update(self, done: int, rate: float, eta_s: float) -> None:
        line = bar_line(self.label, done, self.total, self.unit, rate, eta_s)
        if self.in_place:
            pad = " " * max(0, self._drawn - len(line))  # wipe the rest of a longer previous line
            self.stream.write("\r" + line + pad)
            self._drawn = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.in_place and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = 0
