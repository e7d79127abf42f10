"""The recorder's disk limits: a free-space floor, dashcam retention, a reserve.

- ``min_free_bytes`` (``record.min_free_mb``): the recorder never fills the disk. It
  checks the free space (``statvfs``: the blocks an unprivileged writer may use) at start,
  about once a second, and whenever half the room left above the floor has arrived;
  below the floor it first makes room by retention (if set), and if that is not enough
  it closes the log cleanly, summary written, and stops.
- ``keep_bytes`` (``record.keep_mb``): the logs in the directory (``tmrctl_*.mcap``, and
  the segments of the current log) are kept to this total by deleting the oldest
  segments first (down to three quarters of it, so that the segment being written has
  room), never one being written. The recorder rotates at a quarter of it at
  most, so that there is an old segment to delete.
- a reserve file (``.tmrctl-reserve``, ``reserve_bytes``) is allocated next to the logs:
  when a write is refused anyway (ENOSPC, the disk filled by something else), the
  recorder deletes it, which gives the summary and footer room to be written.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

MIB = 1024 * 1024
RESERVE_NAME = ".tmrctl-reserve"


def free_bytes(directory: str | os.PathLike) -> int:
    """Bytes an unprivileged writer can still write on the filesystem of ``directory``."""
    st = os.statvfs(directory)
    return st.f_bavail * st.f_frsize


class StorageGuard:
    """Free-space floor and retention for the logs in ``directory`` (see the module)."""

    def __init__(self, directory: str | os.PathLike, min_free_bytes: int = 0,
                 keep_bytes: int = 0, reserve_bytes: int = 256 * 1024) -> None:
        self.directory = Path(directory)
        self.min_free_bytes = max(0, int(min_free_bytes))
        self.keep_bytes = max(0, int(keep_bytes))
        self.reserve_bytes = max(0, int(reserve_bytes))
        self.deleted: list[str] = []  # names of the segments retention removed
        self.deleted_bytes = 0
        self._reserve: Path | None = None

    # ------------------------------------------------------------------ reserve
    def reserve(self) -> None:
        """Allocate the reserve file (quietly nothing if the disk cannot hold it)."""
        if self.reserve_bytes <= 0 or self._reserve is not None:
            return
        path = self.directory / RESERVE_NAME
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
        except OSError:
            return
        try:
            try:
                os.posix_fallocate(fd, 0, self.reserve_bytes)
            except OSError:  # no fallocate on this filesystem: write the blocks
                os.ftruncate(fd, 0)
                os.write(fd, bytes(self.reserve_bytes))
            self._reserve = path
        except OSError:
            with contextlib.suppress(OSError):
                path.unlink()
        finally:
            os.close(fd)

    def release(self) -> bool:
        """Delete the reserve file (room for a summary); True if there was one."""
        path, self._reserve = self._reserve, None
        if path is None:
            return False
        with contextlib.suppress(OSError):
            path.unlink()
        return True

    # ---------------------------------------------------------------- retention
    def logs(self, current: list[Path]) -> list[Path]:
        """The log files retention may count, oldest first (by mtime, then name)."""
        names = {p.name for p in current}
        base = current[0].stem + "_" if current else None  # segments: <base>_NNN.mcap
        found = []
        for p in self.directory.glob("*.mcap"):
            if p.name.startswith("tmrctl_") or p.name in names or \
                    (base is not None and p.name.startswith(base)):
                try:
                    found.append((p.stat().st_mtime, p.name, p))
                except OSError:
                    continue
        return [p for _, _, p in sorted(found)]

    def _delete_oldest(self, current: list[Path]) -> int:
        """Delete the oldest log not being written; its size (0: nothing to delete)."""
        open_now = current[-1] if current else None
        for p in self.logs(current):
            if p == open_now:
                continue
            try:
                size = p.stat().st_size
                p.unlink()
            except OSError:
                continue
            self.deleted.append(p.name)
            self.deleted_bytes += size
            return max(size, 1)
        return 0

    def check_budget(self) -> float:
        """Bytes that may arrive before the limits must be checked again: half the room
        left above the floor, an eighth of the retention budget (a log writes no more than
        it receives, uncompressed), so that a fast stream cannot overrun either between
        two once-a-second checks."""
        budget = float("inf")
        if self.keep_bytes:  # retention: within an eighth of the budget (segments: a quarter)
            budget = self.keep_bytes / 8
        if self.min_free_bytes:
            try:
                room = free_bytes(self.directory) - self.min_free_bytes
            except OSError:
                return 0.0
            budget = min(budget, room / 2)
        return max(16 * 1024, budget)

    def enforce(self, current: list[Path]) -> str:
        """Apply retention, then the free-space floor. Returns "" if recording may go on,
        else why not (one line)."""
        if self.keep_bytes:
            while True:
                total = 0
                for p in self.logs(current):
                    with contextlib.suppress(OSError):
                        total += p.stat().st_size
                # down to three quarters: room for the segment being written (a quarter
                # of the budget at most) to grow until the next check
                if total <= 0.75 * self.keep_bytes or not self._delete_oldest(current):
                    break
        if not self.min_free_bytes:
            return ""
        free = free_bytes(self.directory)
        while free < self.min_free_bytes and self.keep_bytes and self._delete_oldest(current):
            free = free_bytes(self.directory)  # dashcam: make room from the oldest
        if free < self.min_free_bytes:
            return (f"disk nearly full: {free / MIB:.1f} MiB free in {self.directory}, "
                    f"below record.min_free_mb {self.min_free_bytes / MIB:g}")
        return ""
