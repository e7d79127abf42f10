"""Taps on a running recorder: more subscribers than the one socket the loop sends to.

The loop service sends its telemetry to one Unix datagram socket, bound by its companion
recorder. A second tool (``tmrctl record --socket PATH --live``, a laptop over UDP) must
not take that socket from it (binding it would unlink the recorder's socket and leave the
service's log empty). Instead the companion recorder forwards what it receives, as it is:

* to subscribers: a tool binds its own socket (Linux abstract namespace: no file, no
  permissions to arrange) and sends ``SUBSCRIBE`` to the recorder's socket, renewed every
  ``RENEW_S``; the recorder forwards every datagram to it until ``SUBSCRIPTION_TTL_S``
  without renewal or a send error;
* over UDP to ``--forward HOST:PORT`` (``service.telemetry_udp``): the local log is
  written as well.

Both also get the run's config every ``META_EVERY_S`` as one ``META`` datagram (JSON of
the ``config.<section>`` metadata records), which a recorder on the other end stores as
its log's metadata. Forwarding never blocks: a datagram that does not fit is dropped and
counted (``forward_dropped``), as the loop's own publisher does.
"""

from __future__ import annotations

import json
import math
import os
import socket
import stat
import time
from typing import Any

SUBSCRIBE = b"TMRSUB1\n"
META = b"TMRMETA1\n"
RENEW_S = 2.0
SUBSCRIPTION_TTL_S = 10.0
META_EVERY_S = 5.0
MAX_META_BYTES = 60000
MAX_SUBSCRIBERS = 8


def is_live_socket(path: str) -> bool:
    """True if ``path`` is a Unix datagram socket that something is bound to now."""
    try:
        if not stat.S_ISSOCK(os.stat(path).st_mode):
            return False
    except OSError:
        return False
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        probe.connect(path)
        return True
    except OSError:  # ECONNREFUSED: a stale socket file nobody listens on
        return False
    finally:
        probe.close()


def meta_datagram(metadata: dict[str, dict[str, Any]] | None) -> bytes:
    """The config records of ``metadata`` as one META datagram (b"" if none or too big)."""
    cfg = {k: v for k, v in (metadata or {}).items() if k.startswith("config.")}
    if not cfg:
        return b""
    data = META + json.dumps(cfg, separators=(",", ":")).encode()
    return data if len(data) <= MAX_META_BYTES else b""


def parse_meta(data: bytes) -> dict[str, dict[str, str]]:
    """A META datagram's config records; {} for anything malformed (hostile input)."""
    if not data.startswith(META) or len(data) > MAX_META_BYTES:
        return {}
    try:
        obj = json.loads(data[len(META):])
    except (ValueError, UnicodeDecodeError):
        return {}
    if not isinstance(obj, dict):
        return {}
    out: dict[str, dict[str, str]] = {}
    for name, rec in obj.items():
        if (isinstance(name, str) and name.startswith("config.") and len(name) < 64
                and isinstance(rec, dict)):
            out[name] = {str(k)[:64]: str(v)[:4096] for k, v in rec.items()}
    return out


class Taps:
    """The forwarding side (in the recorder that owns the loop's socket)."""

    def __init__(self, forward: tuple[str, int] | None = None,
                 metadata: dict[str, dict[str, Any]] | None = None) -> None:
        self.subscribers: dict[Any, float] = {}  # address -> expiry (monotonic)
        self._unix = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._unix.setblocking(False)
        self._udp: socket.socket | None = None
        self.forward = forward
        if forward is not None:
            self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._udp.setblocking(False)
        self._meta = meta_datagram(metadata)
        self._meta_t = -math.inf
        self.forwarded = 0
        self.forward_dropped = 0

    def control(self, data: bytes, addr: Any, now: float | None = None) -> bool:
        """Handle a SUBSCRIBE datagram (True) or say it is telemetry (False)."""
        if not data.startswith(SUBSCRIBE):
            return False
        now = time.monotonic() if now is None else now
        if addr and (addr in self.subscribers or len(self.subscribers) < MAX_SUBSCRIBERS):
            new = addr not in self.subscribers
            self.subscribers[addr] = now + SUBSCRIPTION_TTL_S
            if new and self._meta:
                self._send(self._unix, self._meta, addr)
        return True

    def _send(self, sock: socket.socket, data: bytes, addr: Any) -> bool:
        try:
            sock.sendto(data, addr)
            return True
        except (BlockingIOError, InterruptedError):
            self.forward_dropped += 1
            return True
        except OSError:  # the subscriber is gone (ECONNREFUSED, ENOENT)
            return False

    def send(self, data: bytes, now: float | None = None) -> None:
        """Forward one telemetry datagram to every subscriber and the UDP address."""
        now = time.monotonic() if now is None else now
        for addr, until in list(self.subscribers.items()):
            if until < now or not self._send(self._unix, data, addr):
                del self.subscribers[addr]
        if self._udp is not None:
            self._send(self._udp, data, self.forward)
        self.forwarded += 1
        if self._meta and now - self._meta_t >= META_EVERY_S:
            self._meta_t = now
            if self._udp is not None:
                self._send(self._udp, self._meta, self.forward)

    def close(self) -> None:
        self._unix.close()
        if self._udp is not None:
            self._udp.close()


class Subscription:
    """The subscribing side: a receiver (duck-typed as TelemetryReceiver) fed by the
    recorder that owns ``path``."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self._sock.bind(f"\0tmrctl-live-{os.getpid()}-{time.monotonic_ns()}")
        self.address = f"{path} (second subscriber)"
        self._renew_t = -math.inf
        self.renew()

    def renew(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now - self._renew_t >= RENEW_S:
            self._renew_t = now
            try:
                self._sock.sendto(SUBSCRIBE, self.path)
            except OSError:  # the recorder is restarting: try again at the next renewal
                pass

    def recv_from(self, timeout: float | None = None) -> tuple[bytes, Any] | None:
        import select

        self.renew()
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout or 0.0))
        if not ready:
            return None
        try:
            return self._sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError):
            return None

    def recv(self, timeout: float | None = None) -> bytes | None:
        got = self.recv_from(timeout)
        return None if got is None else got[0]

    def close(self) -> None:
        self._sock.close()
