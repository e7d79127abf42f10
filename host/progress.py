"""A small progress bar on stderr, shown only when a run lasts more than a few seconds."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """Call with a fraction in [0, 1]; draws after ``delay_s`` when stderr is a terminal."""

    def __init__(self, label: str, delay_s: float = 2.0, width: int = 30) -> None:
        self.label, self.delay_s, self.width = label, delay_s, width
        self.t0 = time.monotonic()
        self.shown = False
        self.enabled = sys.stderr.isatty()

    def __call__(self, frac: float) -> None:
        if not self.enabled:
            return
        el = time.monotonic() - self.t0
        if el < self.delay_s and frac < 1.0:
            return
        if frac >= 1.0 and not self.shown:
            return
        n = int(self.width * frac)
        eta = el / frac - el if frac > 0 else 0.0
        sys.stderr.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] "
                         f"{100 * frac:5.1f}%  eta {eta:4.0f} s")
        self.shown = True
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()
