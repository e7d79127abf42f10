"""systemd readiness, status and watchdog notifications (the sd_notify protocol).

One AF_UNIX datagram per notification to ``$NOTIFY_SOCKET`` (a leading ``@`` names an
abstract-namespace socket), each a few ``KEY=value`` lines: ``READY=1``, ``STATUS=...``,
``WATCHDOG=1``, ``STOPPING=1``. Without ``$NOTIFY_SOCKET`` (not started by systemd)
every method is a no-op. Nothing here raises or blocks: the socket is non-blocking and
failures are counted in :attr:`SdNotifier.errors`.

Call :meth:`SdNotifier.watchdog` from the control loop itself, every tick the loop runs
on time, never from a side thread: that way a wedged loop stops the pings and systemd
restarts the service (``WatchdogSec=``). The watchdog is the loop's health, not the
robot's: a latched SAFE_STOP or FAULT keeps pinging (a restart would lose the latch and
its reason). When not due the call is one float comparison.
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable, MutableMapping

__all__ = ["SdNotifier"]


class SdNotifier:
    """Sends sd_notify messages; configured from ``environ`` (default ``os.environ``).

    ``clock`` is the monotonic time source used for watchdog rate limiting.
    ``unset_environment`` removes ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and
    ``WATCHDOG_PID`` from ``environ`` so child processes (the MCAP recorder) do not
    inherit them.

    Watchdog pings are sent at most every ``WATCHDOG_USEC / 2``; they are disabled when
    ``WATCHDOG_USEC`` is unset or invalid, or when ``WATCHDOG_PID`` names another
    process.
    """

    def __init__(
        self,
        environ: MutableMapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        unset_environment: bool = False,
    ) -> None:
        env = os.environ if environ is None else environ
        self._clock = clock
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self.problems: list[str] = []
        self.address: str | bytes | None = None
        self.watchdog_interval_s: float | None = None
        self._next_watchdog = math.inf  # inf: the watchdog compare is never true
        self._sock: socket.socket | None = None

        raw = env.get("NOTIFY_SOCKET", "")
        if raw:
            if raw.startswith("@"):
                self.address = "\0" + raw[1:]
            elif raw.startswith("/"):
                self.address = raw
            else:
                self.problems.append(f"NOTIFY_SOCKET {raw!r} is neither a path nor @abstract")
        self._configure_watchdog(env)
        if unset_environment:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                env.pop(key, None)
        if self.address is not None:
            try:
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC
                )
                self._sock.setblocking(False)
            except OSError as exc:
                self._fail(exc)
                self._sock = None
        if self._sock is None:
            self._next_watchdog = math.inf

    def _configure_watchdog(self, env: MutableMapping[str, str]) -> None:
        """Read WATCHDOG_USEC / WATCHDOG_PID into the ping interval."""
        usec = env.get("WATCHDOG_USEC", "")
        if not usec:
            return
        try:
            value = int(usec)
        except ValueError:
            self.problems.append(f"WATCHDOG_USEC {usec!r} is not an integer")
            return
        if value <= 0:
            self.problems.append(f"WATCHDOG_USEC {value} is not positive")
            return
        pid = env.get("WATCHDOG_PID", "")
        if pid:
            try:
                if int(pid) != os.getpid():
                    return  # the watchdog belongs to another process
            except ValueError:
                self.problems.append(f"WATCHDOG_PID {pid!r} is not an integer")
                return
        self.watchdog_interval_s = value / 2e6
        self._next_watchdog = -math.inf  # first call pings

    @property
    def enabled(self) -> bool:
        """True when notifications go somewhere (started by systemd, socket usable)."""
        return self._sock is not None

    @property
    def watchdog_enabled(self) -> bool:
        """True when :meth:`watchdog` will send pings."""
        return self._sock is not None and self.watchdog_interval_s is not None

    def _fail(self, exc: OSError) -> None:
        """Count a failure; keep its text for status reports."""
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"

    def notify(self, message: str) -> bool:
        """Send one raw sd_notify message (``KEY=value`` lines). True when sent."""
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto(message.encode("utf-8", "replace"), self.address)
        except OSError as exc:  # BlockingIOError (queue full), ECONNREFUSED, ENOENT...
            self._fail(exc)
            return False
        self.sent += 1
        return True

    @staticmethod
    def _status_line(text: str) -> str:
        """``STATUS=...`` with newlines flattened (one line per key)."""
        return "STATUS=" + str(text).replace("\r", " ").replace("\n", " ")

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd start-up is complete (``READY=1``, optionally with a status)."""
        msg = "READY=1" if status is None else "READY=1\n" + self._status_line(status)
        return self.notify(msg)

    def status(self, text: str) -> bool:
        """Set the one-line status shown by ``systemctl status``."""
        return self.notify(self._status_line(text))

    def watchdog(self) -> bool:
        """Ping the watchdog if due (every WATCHDOG_USEC/2); True when a ping was sent.

        Cheap enough for every tick: when not due it is one clock read and one float
        comparison.
        """
        now = self._clock()
        if now < self._next_watchdog:
            return False
        self._next_watchdog = now + self.watchdog_interval_s
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """Tell systemd the service is shutting down (``STOPPING=1``).

        Watchdog pings keep working, so a loop that drains for a while stays alive.
        """
        msg = "STOPPING=1" if status is None else "STOPPING=1\n" + self._status_line(status)
        return self.notify(msg)

    def close(self) -> None:
        """Close the socket; later calls are no-ops. Safe to call more than once."""
        sock, self._sock = self._sock, None
        self._next_watchdog = math.inf
        if sock is not None:
            try:
                sock.close()
            except OSError as exc:
                self._fail(exc)
