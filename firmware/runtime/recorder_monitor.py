"""Is anything recording? The service's view of its companion recorder.

The recorder (``tmrctl record``) writes JSON status lines on a pipe the service gave it
(``--status-fd``): ``recording`` once its log is open, ``stopped`` with the reason when
it stops on its own (disk nearly full, a write error), ``done`` on a normal stop. The
service calls :meth:`RecorderMonitor.poll` from the loop thread every few ticks; it does
no blocking I/O (a non-blocking read of the pipe and a ``waitpid(WNOHANG)``), and it
returns the reason once when recording stops for any reason: the recorder's own word,
or its exit (status, signal) or the pipe's end when it died without a word.

It also watches the telemetry itself. When the publisher got no record through for
``stall_s`` (wall clock) while the loop published, the recorder is hung or its socket
is gone, and that is reported the same way; and again, as resumed, when records get
through once more.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from typing import Any

STALL_S = 3.0  # no record delivered for this long while publishing: the recorder is stuck


class RecorderMonitor:
    """State of the companion recorder: ``recording`` (bool) and ``reason`` (why not)."""

    def __init__(self, reason: str = "no recorder started", stall_s: float = STALL_S) -> None:
        self.recording = False
        self.reason = reason
        self.path = ""
        self.summary_written: bool | None = None
        self.stopped_t: float | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._fd: int | None = None
        self._buf = b""
        self._said = ""  # the recorder's own reason, if it gave one
        self.stall_s = stall_s
        self.stalled = False
        self._sent = -1  # the publisher's delivered count at the last poll
        self._published = -1
        self._stuck_since: float | None = None  # wall time records began not to get through

    def attach(self, proc: subprocess.Popen[bytes], status_fd: int) -> None:
        """Watch ``proc``; ``status_fd`` is the read end of its status pipe."""
        os.set_blocking(status_fd, False)
        self._proc, self._fd = proc, status_fd
        self.recording = True  # from its start: it binds the socket before opening the log
        self.reason = ""

    def elsewhere(self, where: str) -> None:
        """Telemetry goes to a recorder this service cannot watch (UDP forwarding)."""
        self.recording = True
        self.reason = f"forwarded to {where} (not monitored)"

    def poll(self, t: float, sent: int | None = None, published: int | None = None) -> str:
        """Read what the recorder said and whether it still runs (never blocks); ``sent``
        / ``published``: the publisher's delivered and published record counts. Returns
        "recorder stopped: why" if recording stopped since the last call, "recorder
        receives again: ..." if a stalled one recovered, else ""."""
        if self._proc is None:
            return ""
        eof = self._read()
        code = self._proc.poll()
        if code is None and not eof:
            return self._watch_delivery(t, sent, published)
        if code is None:  # the pipe closed but the process is still there: wait a tick
            code = self._proc.poll()
        reason = self._said or _exit_reason(code)
        self._proc = None  # reported once; the service reaps it at shutdown
        self._close()
        self.recording = False
        self.reason = f"recorder stopped: {reason}"
        self.stopped_t = t
        return self.reason

    def _watch_delivery(self, t: float, sent: int | None, published: int | None) -> str:
        if sent is None or published is None:
            return ""
        grew = sent > self._sent >= 0
        stuck = not grew and published > self._published >= 0
        self._sent, self._published = sent, published
        if not stuck:  # delivered, or nothing to deliver (or the counters restarted)
            self._stuck_since = None
            if grew and self.stalled:
                self.stalled = False
                self.recording = True
                self.reason = ""
                return "recorder receives again: telemetry gets through"
            return ""
        now = time.monotonic()
        if self._stuck_since is None:
            self._stuck_since = now
        elif not self.stalled and now - self._stuck_since >= self.stall_s:
            self.stalled = True
            self.recording = False
            self.reason = (f"recorder stopped: no telemetry reached it for {self.stall_s:g} s "
                           "(hung, or its socket is gone)")
            self.stopped_t = t
            return self.reason
        return ""

    def status(self) -> dict[str, Any]:
        """For the service's ``status`` answer."""
        out: dict[str, Any] = {"recording": self.recording, "reason": self.reason}
        if self.path:
            out["path"] = self.path
        if self.stopped_t is not None:
            out["stopped_t"] = self.stopped_t
            out["summary_written"] = self.summary_written
        return out

    def close(self) -> None:
        """Stop watching (the service shuts the recorder down itself)."""
        self._proc = None
        self._close()

    def _read(self) -> bool:
        """Take in complete status lines; True at the pipe's end."""
        eof = False
        while self._fd is not None:
            try:
                chunk = os.read(self._fd, 4096)
            except BlockingIOError:
                break
            except OSError:
                eof = True
                break
            if not chunk:
                eof = True
                break
            self._buf = (self._buf + chunk)[-65536:]
        *lines, self._buf = self._buf.split(b"\n")
        for line in lines:
            self._take(line)
        return eof

    def _take(self, line: bytes) -> None:
        try:
            msg = json.loads(line)
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        state = msg.get("state")
        if state == "recording":
            self.path = str(msg.get("path", ""))
        elif state in ("stopped", "done"):
            self._said = str(msg.get("reason") or "it finished")
            summary = msg.get("summary")
            self.summary_written = bool(summary) if summary is not None else None

    def _close(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "its status pipe closed"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with status {code}"
