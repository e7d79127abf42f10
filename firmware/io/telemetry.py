"""The control loop's telemetry stream: compact binary records over a datagram socket.

The loop must never wait for its logger (a busy serialiser in the same process costs the
loop milliseconds through the GIL), so the loop only packs fixed-layout records with
precompiled ``struct.Struct`` objects into a reused buffer and hands them to the kernel
with a non-blocking ``send``. A separate recorder process (``tmrctl record``) receives,
decodes and writes MCAP.

Wire format (version 2, all little-endian; see docs/telemetry.md): every record starts
with a 16-byte header ``magic b"TMRT", version u8, type u8, length u16, seq u32,
dropped u32`` followed by the record's fields. ``length`` is the whole record's size, so
several records can travel in one datagram (batching). ``seq`` counts the records the
publisher has handed to the kernel before this one: a jump at the receiver is a record
lost in transit. ``dropped`` counts the records the publisher itself had to drop so far
(receiver absent, queue full).

Batching: Linux queues at most ``net.unix.max_dgram_qlen`` (10 by default) datagrams on a
Unix datagram socket whatever its buffer size, which is only ~20 ms of a 500 Hz stream
sent one record per datagram. The publisher therefore collects records into one datagram
of up to ``batch_bytes`` and sends it when full, when its oldest record is
``max_delay_s`` old, on an event, or on ``flush()``. ``batch_bytes=0`` sends every record
on its own.

Everything here is per-tick code: plain floats, struct, no allocation in the hot path;
``publish_*`` never blocks and never raises (failures are counted).
"""

from __future__ import annotations

import errno
import math
import os
import select
import socket
import stat
import struct
import time
from collections.abc import Iterator
from typing import Any

from tmrctl.firmware.devices.base import DeviceError
from tmrctl.firmware.safety.supervisor import State

MAGIC = b"TMRT"
VERSION = 4  # 2: TIMING has the wire/own split (cost_wire_us, cost_own_*); 3: INPUT theta_dt;
# 4: INPUT fix_std

# Record types.
TICK = 1
TIMING = 2
EVENT = 3
RAW = 4
INPUT = 5
RECORD_TYPES = {TICK: "TICK", TIMING: "TIMING", EVENT: "EVENT", RAW: "RAW", INPUT: "INPUT"}

# RAW channels (which device's traffic a RAW record carries).
RAW_PLC = 1
RAW_CAN = 2
RAW_NMEA = 3
RAW_CHANNELS = {RAW_PLC: "plc", RAW_CAN: "can", RAW_NMEA: "nmea"}

# RAW flag bits.
RAW_TX = 0x01  # traffic sent to the device (clear: received from it)
RAW_TRUNCATED = 0x02  # the payload was cut to RAW_MAX bytes

# EVENT / log levels (the same numbers as foxglove.LogLevel).
DEBUG, INFO, WARNING, ERROR, FATAL = 1, 2, 3, 4, 5

RAW_MAX = 1024  # payload bytes of one RAW record
EVENT_TEXT_MAX = 480  # UTF-8 bytes of one EVENT record's text
EVENT_SEP = "\x1f"  # separates kind, from, to and reason in the EVENT text

NAN = math.nan

HEADER_FORMAT = "<4sBBHII"  # magic, version, type, length, seq, dropped
HEADER = struct.Struct(HEADER_FORMAT)
HEADER_FIELDS = ("magic", "version", "rtype", "length", "seq", "dropped")

# One tuple per record type: (field name, struct code). The same tuple builds the Struct
# used by the publisher and by decode(), so there is one definition of each layout.
TICK_LAYOUT: tuple[tuple[str, str], ...] = (
    ("t", "d"),  # loop time, s
    ("x", "d"),  # pose estimate in the world frame, m, m, rad
    ("y", "d"),
    ("phi", "d"),
    ("x_d", "d"),  # reference pose and velocities, m, m, rad, m/s, rad/s
    ("y_d", "d"),
    ("phi_d", "d"),
    ("v_d", "d"),
    ("w_d", "d"),
    ("e_x", "d"),  # tracking errors, m, m, rad
    ("e_y", "d"),
    ("e_phi", "d"),
    ("w_l", "d"),  # measured sprocket speeds, rad/s
    ("w_r", "d"),
    ("w_l_ref", "d"),  # sprocket speed references, rad/s
    ("w_r_ref", "d"),
    ("T_l", "d"),  # torque commands, N m
    ("T_r", "d"),
    ("s_l_hat", "d"),  # estimated slip ratios
    ("s_r_hat", "d"),
    ("s_l", "d"),  # true slip ratios (simulator only; NaN otherwise)
    ("s_r", "d"),
    ("x_true", "d"),  # true pose (simulator only; NaN otherwise)
    ("y_true", "d"),
    ("phi_true", "d"),
    ("supervisor", "B"),  # supervisor state code
    ("flags", "I"),  # loop flag bits
)
TICK_FIELDS: tuple[str, ...] = tuple(name for name, _ in TICK_LAYOUT)
TICK_OPTIONAL: tuple[str, ...] = ("s_l", "s_r", "x_true", "y_true", "phi_true")

# TICK ``flags`` bits (docs/telemetry.md)
FLAG_SATURATED = 1  # a torque command saturated
FLAG_RUNNING = 2  # a trajectory is being tracked
FLAG_GNSS_FIX = 4  # a GNSS fix arrived this tick
FLAG_SPEED_LIMITED = 8  # the upper command was at the wheel-speed limit

STATE_CODE: dict[State, int] = {s: i for i, s in enumerate(State)}
"""Supervisor state -> TICK ``supervisor`` code (docs/telemetry.md)."""
STATE_NAME: dict[int, str] = {i: s.value for s, i in STATE_CODE.items()}

TIMING_LAYOUT: tuple[tuple[str, str], ...] = (
    ("t", "d"),  # loop time of the snapshot, s
    ("period_s", "d"),  # configured tick period, s
    ("ticks", "I"),  # ticks since start
    ("overruns", "I"),  # ticks that missed their deadline since start
    ("late_p50_us", "d"),  # wake-up lateness since start, us
    ("late_p99_us", "d"),
    ("late_max_us", "d"),
    ("cost_read_us", "d"),  # median cost of each stage since start, us (incl. the wire)
    ("cost_update_us", "d"),
    ("cost_write_us", "d"),
    ("cost_wire_us", "d"),  # median time a tick waited on the PLC link, us
    ("cost_own_p50_us", "d"),  # the tick's own work: read + update + write - wire, us
    ("cost_own_p99_us", "d"),
    ("cost_total_p50_us", "d"),  # read + update + write, us
    ("cost_total_p99_us", "d"),
)
TIMING_FIELDS: tuple[str, ...] = tuple(name for name, _ in TIMING_LAYOUT)

EVENT_LAYOUT: tuple[tuple[str, str], ...] = (
    ("t", "d"),
    ("level", "B"),
    ("text_len", "H"),  # followed by text_len bytes of UTF-8 text
)
EVENT_FIELDS: tuple[str, ...] = ("t", "level", "kind", "from", "to", "reason")

RAW_LAYOUT: tuple[tuple[str, str], ...] = (
    ("t", "d"),
    ("channel", "B"),  # RAW_PLC, RAW_CAN, RAW_NMEA
    ("flags", "B"),  # RAW_TX, RAW_TRUNCATED
    ("aux", "I"),  # CAN id, PLC address, ... (channel specific)
    ("data_len", "H"),  # followed by data_len payload bytes
)
RAW_FIELDS: tuple[str, ...] = ("t", "channel", "flags", "aux", "data")


def _struct(layout: tuple[tuple[str, str], ...]) -> struct.Struct:
    return struct.Struct(HEADER_FORMAT + "".join(code for _, code in layout))


TICK_STRUCT = _struct(TICK_LAYOUT)
TIMING_STRUCT = _struct(TIMING_LAYOUT)
EVENT_STRUCT = _struct(EVENT_LAYOUT)
RAW_STRUCT = _struct(RAW_LAYOUT)

# INPUT: everything one firmware control step read (tmrctl.firmware.control.step.StepInput),
# what it did with its controller, and the controller's own torque output, so that the
# replay tool can recompute the step exactly. None values travel as NaN.
INPUT_LAYOUT: tuple[tuple[str, str], ...] = (
    ("t", "d"), ("dt", "d"), ("theta_l", "d"), ("theta_r", "d"), ("gyro", "d"),
    ("fix", "B"), ("fix_t", "d"), ("fix_e", "d"), ("fix_n", "d"), ("fix_ve", "d"),
    ("fix_vn", "d"), ("fix_heading", "d"),
    ("running", "B"),  # the controller was stepped this tick
    ("start", "B"),  # a trajectory was started at this tick (name: the "start" event)
    ("heading0", "d"),  # heading set at the start (NaN: the estimate was kept)
    ("T_ctl_l", "d"), ("T_ctl_r", "d"),  # the controller's torques, before the supervisor
    ("theta_dt", "d"),  # card-clock step of the angles' sample (0: none new; NaN: unknown)
    ("fix_std", "d"),  # the fix's own 1-sigma horizontal error, m (NaN: not given)
)  # fmt: skip
INPUT_FIELDS: tuple[str, ...] = tuple(name for name, _ in INPUT_LAYOUT)
INPUT_STRUCT = _struct(INPUT_LAYOUT)
MAX_RECORD = max(RAW_STRUCT.size + RAW_MAX, EVENT_STRUCT.size + EVENT_TEXT_MAX)
_TICK_SIZE, _INPUT_SIZE = TICK_STRUCT.size, INPUT_STRUCT.size
_STEP_SIZE = _TICK_SIZE + _INPUT_SIZE  # publish_step: one tick's TICK + INPUT

_DISCONNECT_ERRNOS = frozenset(
    (errno.ENOENT, errno.ECONNREFUSED, errno.ENOTCONN, errno.ECONNRESET, errno.EPIPE)
)


class DecodeError(ValueError):
    """A datagram is not a valid telemetry record of a known version and type."""


class TelemetryPublisher:
    """Non-blocking sender of the loop's telemetry records.

    ``path``: the recorder's Unix datagram socket; ``udp``: (host, port) to forward the
    stream to a laptop. Neither: a disabled publisher that counts every record as dropped.
    ``batch_bytes``: the largest datagram (None: 8192 for Unix, 1400 for UDP so that a
    datagram is not fragmented; 0: one record per datagram). ``max_delay_s``: the longest a
    record waits in an unsent batch. ``reconnect_s``: how often a publisher whose receiver
    is absent tries to connect again.

    Counters: ``records`` (publish calls), ``sent`` (records handed to the kernel),
    ``dropped`` (records lost here), ``errors`` (dropped for a reason other than an absent
    or full receiver, e.g. a bad argument), ``datagrams``.
    """

    def __init__(
        self,
        path: str | None = None,
        udp: tuple[str, int] | None = None,
        *,
        batch_bytes: int | None = None,
        max_delay_s: float = 0.02,
        reconnect_s: float = 0.5,
        block_s: float = 0.0,
    ) -> None:
        if path is not None and udp is not None:
            raise DeviceError("telemetry: give either a socket path or a UDP address, not both")
        if batch_bytes is None:
            batch_bytes = 1400 if udp is not None else 8192
        if batch_bytes < 0 or batch_bytes > 65000:
            raise DeviceError(f"telemetry: batch_bytes {batch_bytes} not in 0..65000")
        self.path = path
        self.udp = udp
        self.batch_bytes = batch_bytes
        self.max_delay_s = float(max_delay_s)
        self.reconnect_s = float(reconnect_s)
        self.block_s = float(block_s)  # > 0 only in lockstep: wait this long for space
        self.records = 0
        self.sent = 0
        self.dropped = 0
        self.errors = 0
        self.datagrams = 0
        self._seq = 0  # sequence number of the next record that reaches the kernel
        self._buf = bytearray(max(batch_bytes, MAX_RECORD))
        self._view = memoryview(self._buf)
        self._fill = 0  # bytes in the pending batch
        self._pending = 0  # records in the pending batch
        self._batch_t0 = 0.0
        self._connected = False
        self._last_try = -math.inf
        self._sock: socket.socket | None = None
        if path is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        elif udp is not None:
            try:
                host, port = udp[0], int(udp[1])
            except (TypeError, ValueError, IndexError):
                raise DeviceError(f"telemetry: bad UDP address {udp!r}") from None
            self.udp = (host, port)
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self._sock is not None:
            self._sock.setblocking(False)
            self._connect()

    # ----------------------------------------------------------------- publishing

    def publish_tick(
        self,
        t: float,
        x: float,
        y: float,
        phi: float,
        x_d: float,
        y_d: float,
        phi_d: float,
        v_d: float,
        w_d: float,
        e_x: float,
        e_y: float,
        e_phi: float,
        w_l: float,
        w_r: float,
        w_l_ref: float,
        w_r_ref: float,
        T_l: float,
        T_r: float,
        s_l_hat: float,
        s_r_hat: float,
        s_l: float = NAN,
        s_r: float = NAN,
        x_true: float = NAN,
        y_true: float = NAN,
        phi_true: float = NAN,
        supervisor: int = 0,
        flags: int = 0,
    ) -> None:
        """Publish one TICK record (parameters in TICK_FIELDS order; sim-only ones NaN)."""
        self.records += 1
        try:
            off = self._reserve(TICK_STRUCT.size)
            TICK_STRUCT.pack_into(
                self._buf, off, MAGIC, VERSION, TICK, TICK_STRUCT.size,
                self._seq + self._pending, self.dropped,
                t, x, y, phi, x_d, y_d, phi_d, v_d, w_d, e_x, e_y, e_phi,
                w_l, w_r, w_l_ref, w_r_ref, T_l, T_r, s_l_hat, s_r_hat,
                s_l, s_r, x_true, y_true, phi_true, supervisor, flags,
            )  # fmt: skip
            self._commit(TICK_STRUCT.size)
        except Exception:  # noqa: BLE001 - never raise into the loop
            self.dropped += 1
            self.errors += 1

    def publish_step(self, t: float, inp: Any, out: Any, supervisor: int, flags: int) -> None:
        """Publish one tick's TICK and INPUT records, back to back in the batch, from the
        control step's input and output records (tmrctl.firmware.control.step.StepInput and
        StepOutput): one reservation and two ``pack_into`` calls."""
        self.records += 2
        try:
            size = _STEP_SIZE
            if self._pending and self._fill + size > self.batch_bytes:
                self._send_batch()
            if not self._pending:
                self._batch_t0 = time.monotonic()
            buf, off = self._buf, self._fill
            seq, dropped = self._seq + self._pending, self.dropped
            gy, ve, vn, hd = inp.gyro, inp.fix_ve, inp.fix_vn, inp.fix_heading
            TICK_STRUCT.pack_into(
                buf, off, MAGIC, VERSION, TICK, _TICK_SIZE, seq, dropped,
                t, out.est_x, out.est_y, out.est_phi, out.x_d, out.y_d, out.phi_d, out.v_d,
                out.w_d, out.e_x, out.e_y, out.e_phi, out.w_l, out.w_r, out.w_l_ref,
                out.w_r_ref, out.T_l, out.T_r, out.s_l_hat, out.s_r_hat,
                NAN, NAN, NAN, NAN, NAN, supervisor, flags,
            )  # fmt: skip
            INPUT_STRUCT.pack_into(
                buf, off + _TICK_SIZE, MAGIC, VERSION, INPUT, _INPUT_SIZE, seq + 1, dropped,
                t, inp.dt, inp.theta_l, inp.theta_r, NAN if gy is None else gy, inp.fix,
                inp.fix_t, inp.fix_e, inp.fix_n, NAN if ve is None else ve,
                NAN if vn is None else vn, NAN if hd is None else hd, out.running,
                out.started, out.heading0, out.T_ctl_l, out.T_ctl_r, inp.theta_dt, inp.fix_std,
            )  # fmt: skip
        except Exception:  # noqa: BLE001 - never raise into the loop
            self.dropped += 2
            self.errors += 2
            return
        self._fill += size
        self._pending += 2
        if self._fill >= self.batch_bytes or time.monotonic() - self._batch_t0 >= self.max_delay_s:
            self._send_batch()

    def publish_device_traffic(self, t: float, command: bytes, status: bytes,
                               can_frames: list[tuple[int, bytes]]) -> None:
        """Publish one tick's raw PLC blocks (the command sent, the status received) and
        CAN frames as RAW records (as :meth:`publish_raw`), with one time check."""
        buf = self._buf
        pack = RAW_STRUCT.pack_into
        head = RAW_STRUCT.size
        for channel, flags, aux, data in ((RAW_PLC, RAW_TX, 0, command), (RAW_PLC, 0, 0, status),
                                          *((RAW_CAN, 0, fid, d) for fid, d in can_frames)):
            self.records += 1
            try:
                n = len(data)
                if n > RAW_MAX:
                    n = RAW_MAX
                    flags |= RAW_TRUNCATED
                size = head + n
                if self._pending and self._fill + size > self.batch_bytes:
                    self._send_batch()
                if not self._pending:
                    self._batch_t0 = time.monotonic()
                off = self._fill
                pack(buf, off, MAGIC, VERSION, RAW, size, self._seq + self._pending,
                     self.dropped, t, channel, flags, aux, n)
                buf[off + head : off + size] = data[:n]
                self._fill += size
                self._pending += 1
            except Exception:  # noqa: BLE001 - never raise into the loop
                self.dropped += 1
                self.errors += 1
        if self._pending and (self._fill >= self.batch_bytes
                              or time.monotonic() - self._batch_t0 >= self.max_delay_s):
            self._send_batch()

    def publish_timing(self, *values: float) -> None:
        """Publish one TIMING record: the numbers of TIMING_FIELDS, in that order."""
        self.records += 1
        try:
            off = self._reserve(TIMING_STRUCT.size)
            TIMING_STRUCT.pack_into(
                self._buf, off, MAGIC, VERSION, TIMING, TIMING_STRUCT.size,
                self._seq + self._pending, self.dropped, *values,
            )  # fmt: skip
            self._commit(TIMING_STRUCT.size)
        except Exception:  # noqa: BLE001 - never raise into the loop
            self.dropped += 1
            self.errors += 1

    def publish_event(
        self,
        t: float,
        kind: str,
        reason: str = "",
        from_state: str = "",
        to_state: str = "",
        level: int = INFO,
    ) -> None:
        """Publish one EVENT record (text truncated to EVENT_TEXT_MAX bytes) and send now."""
        self.records += 1
        try:
            text = EVENT_SEP.join((kind, from_state, to_state, reason)).encode()
            if len(text) > EVENT_TEXT_MAX:  # cut on a character boundary
                text = text[:EVENT_TEXT_MAX].decode("utf-8", "ignore").encode()
            size = EVENT_STRUCT.size + len(text)
            off = self._reserve(size)
            EVENT_STRUCT.pack_into(
                self._buf, off, MAGIC, VERSION, EVENT, size,
                self._seq + self._pending, self.dropped, t, level, len(text),
            )  # fmt: skip
            self._buf[off + EVENT_STRUCT.size : off + size] = text
            self._commit(size)
            self.flush()
        except Exception:  # noqa: BLE001 - never raise into the loop
            self.dropped += 1
            self.errors += 1

    def publish_raw(
        self, t: float, channel: int, data: bytes, tx: bool = False, aux: int = 0
    ) -> None:
        """Publish one RAW record of device traffic (payload cut to RAW_MAX bytes)."""
        self.records += 1
        try:
            n = len(data)
            flags = RAW_TX if tx else 0
            if n > RAW_MAX:
                n = RAW_MAX
                flags |= RAW_TRUNCATED
            size = RAW_STRUCT.size + n
            off = self._reserve(size)
            RAW_STRUCT.pack_into(
                self._buf, off, MAGIC, VERSION, RAW, size,
                self._seq + self._pending, self.dropped, t, channel, flags, aux, n,
            )  # fmt: skip
            self._buf[off + RAW_STRUCT.size : off + size] = data[:n]
            self._commit(size)
        except Exception:  # noqa: BLE001 - never raise into the loop
            self.dropped += 1
            self.errors += 1

    def flush(self) -> None:
        """Send the pending batch now (call at the end of a tick for lowest latency)."""
        if self._pending:
            self._send_batch()

    def close(self) -> None:
        """Send what is pending and close the socket. Safe to call more than once."""
        if self._sock is not None:
            self.flush()
            self._sock.close()
            self._sock = None
        elif self._pending:
            self._drop_batch()

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while the publisher has a receiver to send to."""
        return self._connected

    # ------------------------------------------------------------------ internals

    def _reserve(self, size: int) -> int:
        """Offset for a record of ``size`` bytes; sends the batch first if it is full."""
        if self._pending and self._fill + size > self.batch_bytes:
            self._send_batch()
        if not self._pending:
            self._batch_t0 = time.monotonic()
        return self._fill

    def _commit(self, size: int) -> None:
        self._fill += size
        self._pending += 1
        if (
            self._fill >= self.batch_bytes
            or time.monotonic() - self._batch_t0 >= self.max_delay_s
        ):
            self._send_batch()

    def _drop_batch(self) -> None:
        self.dropped += self._pending
        self._fill = 0
        self._pending = 0

    def _send_batch(self) -> None:
        sock = self._sock
        if sock is None or (not self._connected and not self._connect()):
            self._drop_batch()
            return
        try:
            try:
                sock.send(self._view[: self._fill])
            except BlockingIOError:
                # lockstep (simulated time): waiting for the recorder costs no deadline,
                # so wait a bounded time for queue space instead of dropping
                if self.block_s <= 0.0 or not select.select([], [sock], [], self.block_s)[1]:
                    raise
                sock.send(self._view[: self._fill])
        except OSError as exc:
            if self.path is not None and exc.errno in _DISCONNECT_ERRNOS:
                self._connected = False
            elif exc.errno not in (errno.EAGAIN, errno.ENOBUFS, errno.ECONNREFUSED):
                self.errors += self._pending
            self._drop_batch()
            return
        self.sent += self._pending
        self._seq = (self._seq + self._pending) & 0xFFFFFFFF
        self.datagrams += 1
        self._fill = 0
        self._pending = 0

    def _connect(self) -> bool:
        now = time.monotonic()
        if now - self._last_try < self.reconnect_s or self._sock is None:
            return False
        self._last_try = now
        try:
            self._sock.connect(self.path if self.path is not None else self.udp)
        except OSError:
            self._connected = False
            return False
        self._connected = True
        return True


# ---------------------------------------------------------------------- decoding


def _unpack(st: struct.Struct, names: tuple[str, ...], data: Any, offset: int) -> dict:
    values = st.unpack_from(data, offset)
    return dict(zip(names, values[len(HEADER_FIELDS) :], strict=True))


def decode(data: bytes | bytearray | memoryview, offset: int = 0) -> tuple[int, int, dict]:
    """Decode the record at ``offset`` of a datagram into ``(rtype, seq, fields)``.

    ``fields`` maps the record type's field names (TICK_FIELDS, TIMING_FIELDS,
    EVENT_FIELDS, RAW_FIELDS) to values and always holds ``sender_dropped`` (the
    publisher's drop counter when it packed the record) and ``length`` (the record's
    size, to find the next record of a batch). Raises DecodeError.
    """
    if len(data) - offset < HEADER.size:
        raise DecodeError(f"record of {len(data) - offset} bytes is shorter than a header")
    magic, version, rtype, length, seq, dropped = HEADER.unpack_from(data, offset)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {bytes(magic)!r}")
    if version != VERSION:
        raise DecodeError(f"telemetry version {version} not supported (this is {VERSION})")
    if length < HEADER.size or offset + length > len(data):
        raise DecodeError(f"record length {length} does not fit the datagram")
    try:
        if rtype == TICK:
            _check_length(length, TICK_STRUCT.size)
            fields = _unpack(TICK_STRUCT, TICK_FIELDS, data, offset)
        elif rtype == INPUT:
            _check_length(length, INPUT_STRUCT.size)
            fields = _unpack(INPUT_STRUCT, INPUT_FIELDS, data, offset)
        elif rtype == TIMING:
            _check_length(length, TIMING_STRUCT.size)
            fields = _unpack(TIMING_STRUCT, TIMING_FIELDS, data, offset)
        elif rtype == EVENT:
            head = EVENT_STRUCT.unpack_from(data, offset)
            t, level, n = head[len(HEADER_FIELDS) :]
            _check_length(length, EVENT_STRUCT.size + n)
            start = offset + EVENT_STRUCT.size
            text = bytes(data[start : start + n]).decode("utf-8", "replace")
            parts = (text.split(EVENT_SEP, 3) + ["", "", ""])[:4]
            fields = {"t": t, "level": level, "kind": parts[0], "from": parts[1],
                      "to": parts[2], "reason": parts[3]}  # fmt: skip
        elif rtype == RAW:
            head = RAW_STRUCT.unpack_from(data, offset)
            t, channel, flags, aux, n = head[len(HEADER_FIELDS) :]
            _check_length(length, RAW_STRUCT.size + n)
            start = offset + RAW_STRUCT.size
            fields = {"t": t, "channel": channel, "flags": flags, "aux": aux,
                      "data": bytes(data[start : start + n])}  # fmt: skip
        else:
            raise DecodeError(f"unknown record type {rtype}")
    except struct.error as exc:
        raise DecodeError(f"record type {rtype}: {exc}") from None
    fields["sender_dropped"] = dropped
    fields["length"] = length
    return rtype, seq, fields


def _check_length(length: int, expected: int) -> None:
    if length != expected:
        raise DecodeError(f"record length {length}, expected {expected}")


def decode_all(datagram: bytes | bytearray | memoryview) -> Iterator[tuple[int, int, dict]]:
    """Decode every record of a (possibly batched) datagram. Raises DecodeError."""
    offset = 0
    while offset < len(datagram):
        rtype, seq, fields = decode(datagram, offset)
        offset += fields["length"]
        yield rtype, seq, fields


# ---------------------------------------------------------------------- receiving


class TelemetryReceiver:
    """The recorder's end: binds a Unix datagram socket path or a UDP address.

    A stale socket file at ``path`` (left by a killed recorder) is replaced; any other
    existing file is refused. ``rcvbuf`` is the requested receive buffer in bytes (for
    Unix sockets the kernel also caps the queue at net.unix.max_dgram_qlen datagrams).
    """

    def __init__(
        self,
        path: str | None = None,
        udp: tuple[str, int] | None = None,
        *,
        rcvbuf: int = 4 * 1024 * 1024,
    ) -> None:
        if (path is None) == (udp is None):
            raise DeviceError("telemetry receiver: give exactly one of a socket path or UDP")
        self.path = path
        if path is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            try:
                if stat.S_ISSOCK(os.stat(path).st_mode):
                    os.unlink(path)
            except FileNotFoundError:
                pass
            address: Any = path
        else:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            address = (udp[0], int(udp[1]))
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
            self._sock.bind(address)
        except OSError as exc:
            self._sock.close()
            raise DeviceError(f"telemetry receiver: cannot bind {address!r}: {exc}") from None
        self.address = self._sock.getsockname()

    def fileno(self) -> int:
        """The socket's file descriptor (for select)."""
        return self._sock.fileno()

    def recv(self, timeout: float | None = None) -> bytes | None:
        """One datagram, or None when none arrives within ``timeout`` seconds."""
        if timeout is not None:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
            if not ready:
                return None
        try:
            return self._sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return None

    def recv_from(self, timeout: float | None = None) -> tuple[bytes, Any] | None:
        """One datagram and its sender's address, or None (as :meth:`recv`)."""
        if timeout is not None:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
            if not ready:
                return None
        try:
            return self._sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError):
            return None

    def close(self) -> None:
        """Close the socket and remove its path. Safe to call more than once."""
        if self._sock.fileno() >= 0:
            self._sock.close()
            if self.path is not None:
                try:
                    os.unlink(self.path)
                except FileNotFoundError:
                    pass

    def __enter__(self) -> TelemetryReceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
