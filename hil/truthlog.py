"""The bench's true plant state, streamed to disk as the run goes.

Rows of float64 (``FIELDS``) are appended to ``<truth>.part`` through a 64 KiB buffer, so
the bench's memory stays flat however long it runs (an in-memory history grew 14 MB a
minute). ``finish()`` turns the rows into the ``.npz`` the demo and the tests read (one
array per field, and ``t0_monotonic``), column by column from a memory map, and removes
the ``.part``. A bench killed mid-run leaves the ``.part``: :func:`load_part` reads it.
A write the OS refuses (a full disk) stops the stream; ``error`` says why.
"""

from __future__ import annotations

import math
import os
from array import array
from pathlib import Path

import numpy as np

FIELDS = ("t", "x_true", "y_true", "phi_true", "w_l_true", "w_r_true", "s_l", "s_r", "T_l",
          "T_r", "theta_l", "theta_r")
"""The pose by the names of tmrctl.firmware.signals (``*_true``: the plant's true pose)."""
_FLUSH_VALUES = 8192  # 64 KiB of float64


class TruthWriter:
    """Appends truth rows to ``<path>.part``; ``finish()`` writes ``path`` (.npz)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self._f = open(self.part, "wb")  # noqa: SIM115 - closed in finish()
        self._buf = array("d")
        self.rows = 0
        self.error = ""

    def append(self, row: tuple[float, ...]) -> None:
        """One row of ``FIELDS``, in that order."""
        if self._f is None:
            return
        self._buf.extend(row)
        self.rows += 1
        if len(self._buf) >= _FLUSH_VALUES:
            self._flush()

    @property
    def buffered(self) -> int:
        """Values held in memory (bounded by the flush size)."""
        return len(self._buf)

    def _flush(self) -> None:
        try:
            self._f.write(self._buf.tobytes())
            self._f.flush()
        except OSError as e:
            self.error = f"truth stream stopped at {self.rows} rows: {e}"
            self._close()
        del self._buf[:]

    def _close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
            self._f = None

    def finish(self, t0_monotonic: float = math.nan) -> bool:
        """Write the .npz and remove the .part; False (``error`` says why) if it cannot."""
        if self._f is not None:
            self._flush()
            self._close()
        if self.error:
            return False
        try:
            cols = load_part(self.part)
            np.savez(self.path, **cols, t0_monotonic=t0_monotonic)
            self.part.unlink()
        except OSError as e:
            self.error = f"cannot write {self.path}: {e}"
            try:
                self.path.unlink()
            except OSError:
                pass
            return False
        return True


def load_part(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of a ``.part`` stream (memory-mapped; a cut last row is ignored)."""
    n = os.path.getsize(path) // (8 * len(FIELDS))
    if n == 0:
        return {k: np.zeros(0) for k in FIELDS}
    mm = np.memmap(path, dtype="<f8", mode="r", shape=(n, len(FIELDS)))
    return {k: mm[:, i] for i, k in enumerate(FIELDS)}
