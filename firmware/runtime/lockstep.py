"""Lockstep with the HIL bench: the service and the bench advance one inner tick at a time
on a shared simulated clock (the approach of PX4's lockstep SITL).

Wire format (Unix datagram socket; the service binds ``service.lockstep_socket``, the
bench sends from its own bound address), little-endian, version 1:

    TICK  b"TMLS" u8 version u8 type=1  u32 k  f64 t  u32 enc_samples  u32 gnss_epochs
    ACK   b"TMLS" u8 version u8 type=2  u32 k
    STOP  b"TMLS" u8 version u8 type=3

``t`` is the simulated time of tick ``k``. Before it sends TICK k the bench has published
that tick's sensor data; ``enc_samples`` and ``gnss_epochs`` say how many encoder cycles
and GNSS epochs it has delivered so far, and the service's read stage waits until its
adapters have taken that many (``RobotIO._barrier``), so each tick reads exactly the data
of its time. The service answers ACK k after its write stage; the bench then reads the
PLC command block and advances the plant. STOP (or a closed bench) ends the loop.
"""

from __future__ import annotations

import os
import socket
import stat
import struct

from tmrctl.firmware.runtime.timing import LoopClock, Tick

MAGIC = b"TMLS"
VERSION = 1
T_TICK, T_ACK, T_STOP = 1, 2, 3
HEADER = struct.Struct("<4sBB")
TICK_MSG = struct.Struct("<4sBBIdII")
ACK_MSG = struct.Struct("<4sBBI")


class LockstepError(RuntimeError):
    """The lockstep peer sent something this side does not understand."""


def pack_tick(k: int, t: float, enc_samples: int, gnss_epochs: int) -> bytes:
    return TICK_MSG.pack(MAGIC, VERSION, T_TICK, k, t, enc_samples, gnss_epochs)


def pack_ack(k: int) -> bytes:
    return ACK_MSG.pack(MAGIC, VERSION, T_ACK, k)


def pack_stop() -> bytes:
    return HEADER.pack(MAGIC, VERSION, T_STOP)


def parse(data: bytes) -> tuple[int, tuple]:
    """(type, fields) of one datagram; LockstepError when malformed."""
    if len(data) < HEADER.size:
        raise LockstepError(f"short lockstep datagram ({len(data)} bytes)")
    magic, version, kind = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise LockstepError(f"not a lockstep v{VERSION} datagram: {data[:6]!r}")
    if kind == T_TICK and len(data) == TICK_MSG.size:
        return kind, TICK_MSG.unpack(data)[3:]
    if kind == T_ACK and len(data) == ACK_MSG.size:
        return kind, ACK_MSG.unpack(data)[3:]
    if kind == T_STOP:
        return kind, ()
    raise LockstepError(f"bad lockstep datagram type {kind} / length {len(data)}")


def stale_socket_problem(path: str, what: str) -> str | None:
    """Why ``path`` cannot be bound as a lockstep socket, or None. Only a socket left by
    an earlier run is ever removed: any other file there is refused, never deleted."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        return f"{what} {path!r}: {e.strerror}"
    if not stat.S_ISSOCK(st.st_mode):
        return f"{what} {path!r}: exists and is not a socket; refusing to replace it"
    return None


def remove_stale_socket(path: str, what: str) -> None:
    problem = stale_socket_problem(path, what)
    if problem:
        raise LockstepError(problem)
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


class SocketLockstepClock(LoopClock):
    """The service's clock in lockstep: each wait() acknowledges the previous tick, then
    blocks until the bench sends the next one. ``now`` is simulated time."""

    def __init__(self, path: str, period_s: float, timeout_s: float = 30.0) -> None:
        super().__init__(period_s)
        remove_stale_socket(path, "service.lockstep_socket")
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(timeout_s)
        self._peer: str | None = None
        self._k = -1
        self._acked = True
        self._tick = Tick(period_s)
        self.enc_samples = 0
        self.gnss_epochs = 0
        self.timeouts = 0

    def ack(self) -> None:
        """Tell the bench the current tick is done (wait() does it if not yet done)."""
        if not self._acked and self._peer is not None:
            try:
                self.sock.sendto(pack_ack(self._k), self._peer)
            except OSError:
                pass
            self._acked = True

    def wait(self) -> Tick | None:
        if self._closed:
            return None
        self.ack()
        while True:
            try:
                data, peer = self.sock.recvfrom(64)
            except TimeoutError:
                self.timeouts += 1
                return None
            except OSError:
                return None
            try:
                kind, f = parse(data)
            except LockstepError:
                continue
            if kind == T_STOP:
                return None
            if kind == T_TICK:
                break
        self._peer = peer
        k, t, self.enc_samples, self.gnss_epochs = f
        tk = self._tick
        tk.skipped = max(0, k - self._k - 1) if self._k >= 0 else 0
        self.skipped_total += tk.skipped
        tk.index, tk.deadline, tk.now, tk.lateness = k, t, t, 0.0
        tk.dt = self.period_s
        self._k = k
        self._acked = False
        self.ticks += 1
        return tk

    def close(self) -> None:
        if not self._closed:
            self.ack()
        super().close()
        self.sock.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass
