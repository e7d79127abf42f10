"""Track encoder counter card on the robot's CAN bus (python-can).

The card counts both track encoders (Heidenhain 2048 lines, x4 quadrature = 8192 counts
per sprocket revolution) and a yaw-rate gyro. The frames are documented in
``firmware/data/tmr_can.dbc``; in short, each card cycle sends

* ``ENCODER_COUNTS`` (0x181): CountLeft int32 LE, CountRight int32 LE (wrapping);
* ``ENCODER_STATUS`` (0x182): Timestamp uint32 LE in us (wrapping), Seq uint8, status
  bits, CountsCrc (CRC-8 SAE J1850 of the COUNTS payload), CardTemperature int8;
* ``GYRO`` (0x183, optional): YawRate int32 LE in urad/s, low 24 bits of the card clock
  in us, GyroSeq uint8.

COUNTS wins arbitration over STATUS, so it always precedes the STATUS of its cycle; the
reader pairs a STATUS with the COUNTS received just before it and accepts the pair only
when the CRC matches. Counters are absolute, so a duplicated frame can never add motion;
duplicated cycles (same Seq and Timestamp) are counted and ignored.

Plausibility (defence in depth, on any bus: a CRC is no authentication). A CRC-valid
sample is still refused, counted as a bad frame by reason (``bad_by_reason``), and
leaves the counters and the card clock where they were, when

* ``speed``: a count step implies a sprocket speed beyond ``speed_margin`` times the
  robot's physical limit ``max_wheel_speed`` over the card-clock step; or the counts
  moved more than that speed allows in *host* time: a budget of counts refilled at
  that speed, holding at most ``BUDGET_S`` of it (so a stall of the loop or the card
  of up to about ``speed_margin * BUDGET_S`` at full speed is caught up), so that a
  forged timestamp cannot buy the time a huge count step would need;
* ``time_backwards``: the card clock steps back without the card's CardReset edge;
* ``malformed``: a datagram that is no frame, or a frame of ours without 8 bytes.

Forged samples can therefore move the odometry no faster than the robot can move. A
burst (``bad_burst`` bad frames within ``bad_window_s``) makes the card DEGRADED for
``bad_window_s``, as stale data does; when only refused samples arrive, the data goes
stale and the supervisor stops as for a silent card. After ``lost_after_s`` without an
accepted sample, the next CRC-valid sample re-anchors the counters (``resyncs``)
without adding motion, so a real card that restarted unnoticed is followed again.

Everything on the per-tick path (``read``) is plain ints/floats and ``struct``; the
frames come from a ``FrameReader`` (``can_frames.py``), which for socketcan and
udp_multicast reads python-can's socket directly instead of building ``can.Message``s.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can

from tmrctl.firmware.devices.base import DeviceError, HardwareComponent, Health, register
from tmrctl.firmware.devices.encoder.frames import (
    BAD_FRAME,
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    FrameReader,
    frame_reader,
    open_bus,
)

DBC_PATH = Path(__file__).resolve().parents[2] / "data" / "tmr_can.dbc"

# Wire layout (must match the DBC; tests check it with cantools).
COUNTS_FRAME = struct.Struct("<ii")  # CountLeft, CountRight
STATUS_FRAME = struct.Struct("<IBBBb")  # Timestamp us, Seq, status bits, CountsCrc, temp degC
GYRO_FRAME = struct.Struct("<iI")  # YawRate urad/s, (GyroSeq << 24) | timestamp low 24 bits

# ENCODER_STATUS status bits (byte 5).
LEFT_FAULT = 0x01
RIGHT_FAULT = 0x02
LEFT_QUAD_ERROR = 0x04
RIGHT_QUAD_ERROR = 0x08
TX_OVERFLOW = 0x10
GYRO_FAULT = 0x20
CARD_RESET = 0x40
ENCODER_FAULTS = LEFT_FAULT | RIGHT_FAULT

YAW_RATE_SCALE = 1e-6  # rad/s per LSB
TIMESTAMP_SCALE = 1e-6  # s per LSB

BUDGET_S = 0.5  # host-time count budget: at most this long at the plausible speed
BAD_REASONS = ("malformed", "speed", "time_backwards")

_DBC_NAMES = {"counts": "ENCODER_COUNTS", "status": "ENCODER_STATUS", "gyro": "GYRO"}
_M32 = 0xFFFFFFFF
_M24 = 0xFFFFFF
_QUAD_ERRORS = LEFT_QUAD_ERROR | RIGHT_QUAD_ERROR
_TAU = math.tau
_OK, _DEGRADED, _LOST = Health.OK, Health.DEGRADED, Health.LOST


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF); "123456789" gives 0x4B."""
    crc = 0xFF
    table = _CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


@functools.lru_cache(maxsize=4)
def dbc_ids(path: str | None = None) -> dict[str, int]:
    """Frame ids {"counts", "status", "gyro"} read from the card's DBC file."""
    import cantools  # configure-time only

    file = path or str(DBC_PATH)
    try:
        db = cantools.database.load_file(file)
        return {key: db.get_message_by_name(name).frame_id for key, name in _DBC_NAMES.items()}
    except Exception as exc:  # noqa: BLE001 - report any DBC problem the same way
        raise DeviceError(f"encoder card: cannot read frame ids from DBC {file}: {exc}") from exc


@register("encoder", "can_card")
class EncoderCard(HardwareComponent):
    """Reader for the CAN encoder counter card.

    Per-tick attributes (plain ints/floats): ``count_l``/``count_r`` (unwrapped counts),
    ``theta_l``/``theta_r`` (wheel angles, rad, positive = forward), ``card_time`` (s) and
    ``card_time_us`` (unwrapped card clock of the counts; ``take_sample`` gives the step the
    speed trackers differentiate by), ``arrival`` (host time of the last sample),
    ``status``, ``seq``, ``temperature_c``, ``yaw_rate`` (rad/s, NaN until a GYRO frame
    arrives), ``gyro_time`` (s, card clock), ``gyro_arrival``, and the counters ``frames``,
    ``samples``, ``lost``, ``duplicates``, ``unpaired``, ``bad_frames``, ``foreign_frames``,
    ``error_frames``, ``gyro_frames``, ``gyro_lost``, ``gyro_duplicates``, ``card_resets``,
    ``quad_errors``, ``bus_errors``, ``reopens``, ``reopen_failures``, ``drain_limited``,
    ``resyncs``, ``bad_bursts`` and ``bad_by_reason`` (``BAD_REASONS`` -> count; their sum
    is ``bad_frames``).

    ``max_wheel_speed`` (rad/s, the robot's physical sprocket limit; None: no speed
    rule) and ``speed_margin`` set the plausibility limit of a count step (module doc).

    Health: OK with fresh samples; DEGRADED when the last sample is older than
    ``stale_after_s`` or the card flags an encoder fault; LOST before the first sample,
    after ``lost_after_s`` without samples, or while the bus is in error (the reader then
    reopens it with exponential backoff from inside ``read``). DEGRADED also for
    ``bad_window_s`` after a burst of ``bad_burst`` bad frames.
    """

    name = "encoder_can_card"

    @classmethod
    def from_config(cls, *, interface: str, channel: str, port: int, stale_after: float,
                    direct_socket: bool, left_direction: str, right_direction: str,
                    gyro_direction: str, counts_per_rev: int, max_wheel_speed: float,
                    **_other: Any) -> EncoderCard:
        """From the ``[encoder]`` section as keyword arguments, with the robot's
        ``counts_per_rev`` and ``max_wheel_speed``."""
        return cls(interface=interface, channel=channel, counts_per_rev=counts_per_rev,
                   bus_kwargs={"port": port} if interface == "udp_multicast" else {},
                   stale_after_s=stale_after, direct_socket=direct_socket,
                   sign_l=-1 if left_direction == "reversed" else 1,
                   sign_r=-1 if right_direction == "reversed" else 1,
                   gyro_sign=-1 if gyro_direction == "reversed" else 1,
                   max_wheel_speed=max_wheel_speed)

    def __init__(
        self,
        interface: str = "socketcan",
        channel: str | int = "can0",
        counts_per_rev: int = 8192,
        bus_kwargs: Mapping[str, Any] | None = None,
        ids: Mapping[str, int] | None = None,
        stale_after_s: float = 0.01,
        lost_after_s: float = 0.5,
        sign_l: int = 1,
        sign_r: int = 1,
        gyro_sign: int = 1,
        max_frames_per_read: int = 64,
        reopen_backoff_s: float = 0.05,
        reopen_backoff_max_s: float = 2.0,
        bus: can.BusABC | None = None,
        direct_socket: bool = True,
        max_wheel_speed: float | None = None,
        speed_margin: float = 2.0,
        bad_burst: int = 8,
        bad_window_s: float = 0.1,
    ) -> None:
        super().__init__()
        if max_wheel_speed is not None and not (0 < max_wheel_speed < math.inf):
            raise DeviceError(f"encoder card: max_wheel_speed must be > 0 rad/s, got "
                              f"{max_wheel_speed!r}")
        if not (1.0 <= speed_margin < math.inf):
            raise DeviceError(f"encoder card: speed_margin must be >= 1, got {speed_margin!r}")
        if not (isinstance(bad_burst, int) and bad_burst >= 1 and 0 < bad_window_s < math.inf):
            raise DeviceError("encoder card: need bad_burst >= 1 and bad_window_s > 0")
        if not isinstance(counts_per_rev, int) or isinstance(counts_per_rev, bool):
            raise DeviceError(
                f"encoder card: counts_per_rev must be an int, got {counts_per_rev!r}"
            )
        if counts_per_rev <= 0:
            raise DeviceError(f"encoder card: counts_per_rev must be > 0, got {counts_per_rev}")
        if sign_l not in (1, -1) or sign_r not in (1, -1) or gyro_sign not in (1, -1):
            raise DeviceError(
                f"encoder card: sign_l/sign_r/gyro_sign must be +1 or -1, got {sign_l}, "
                f"{sign_r}, {gyro_sign}"
            )
        if not (stale_after_s > 0 and lost_after_s >= stale_after_s):
            raise DeviceError(
                "encoder card: need 0 < stale_after_s <= lost_after_s, got "
                f"{stale_after_s!r}, {lost_after_s!r}"
            )
        if max_frames_per_read < 1:
            raise DeviceError("encoder card: max_frames_per_read must be >= 1")
        if not (0 < reopen_backoff_s <= reopen_backoff_max_s):
            raise DeviceError("encoder card: need 0 < reopen_backoff_s <= reopen_backoff_max_s")
        merged = dict(dbc_ids()) if ids is None or set(_DBC_NAMES) - set(ids) else {}
        merged.update(ids or {})
        unknown = set(merged) - set(_DBC_NAMES)
        if unknown:
            raise DeviceError(f"encoder card: unknown frame id keys {sorted(unknown)}")
        for key, fid in merged.items():
            if not isinstance(fid, int) or not 0 <= fid <= 0x7FF:
                raise DeviceError(f"encoder card: {key} id must be an 11-bit int, got {fid!r}")
        if len(set(merged.values())) != len(merged):
            raise DeviceError(f"encoder card: frame ids must be distinct, got {merged}")

        self.interface = interface
        self.channel = channel
        self.counts_per_rev = counts_per_rev
        self.bus_kwargs = dict(bus_kwargs or {})
        self.ids = merged
        self.stale_after_s = float(stale_after_s)
        self.lost_after_s = float(lost_after_s)
        self.sign_l = sign_l
        self.sign_r = sign_r
        self.gyro_sign = gyro_sign
        self.max_frames_per_read = int(max_frames_per_read)
        self.reopen_backoff_s = float(reopen_backoff_s)
        self.reopen_backoff_max_s = float(reopen_backoff_max_s)
        self._id_counts = merged["counts"]
        self._id_status = merged["status"]
        self._id_gyro = merged["gyro"]
        self._bus: can.BusABC | None = bus
        self._owns_bus = bus is None
        self.direct_socket = bool(direct_socket)
        self.max_wheel_speed = max_wheel_speed
        self.speed_margin = float(speed_margin)
        # counts per us of card clock at the plausibility limit (None: not checked)
        self._max_counts_per_us = (None if max_wheel_speed is None else
                                   max_wheel_speed * speed_margin * counts_per_rev
                                   / math.tau * 1e-6)
        k = self._max_counts_per_us  # the budget's refill rate and cap (see _implausible)
        self._count_rate = None if k is None else k * 1e6
        self._budget_cap = None if k is None else k * 1e6 * BUDGET_S
        self.bad_burst = bad_burst
        self.bad_window_s = float(bad_window_s)
        self._reader: FrameReader | None = None
        self._retry_at: float | None = None  # set while the bus is in error
        self._backoff = self.reopen_backoff_s
        self.last_error = ""
        self.raw_tap: list[tuple[int, bytes]] | None = None
        self._reset_state()

    # ----------------------------------------------------------------- lifecycle
    def _reset_state(self) -> None:
        self.count_l = 0
        self.count_r = 0
        self.raw_l = 0
        self.raw_r = 0
        self.theta_l = 0.0
        self.theta_r = 0.0
        self.card_time_us = 0
        self.card_time = 0.0
        self._taken_n = 0  # samples, and card_time_us, when the loop last took one
        self._taken_us: int | None = None
        self.arrival = -math.inf
        self.seq = -1
        self.status = 0
        self.temperature_c = 0
        self.yaw_rate = math.nan
        self.gyro_time_us = 0
        self.gyro_time = math.nan
        self.gyro_arrival = -math.inf
        self.gyro_seq = -1
        self.frames = 0
        self.samples = 0
        self.lost = 0
        self.duplicates = 0
        self.unpaired = 0
        self.bad_frames = 0
        self.foreign_frames = 0
        self.error_frames = 0
        self.gyro_frames = 0
        self.gyro_lost = 0
        self.gyro_duplicates = 0
        self.card_resets = 0
        self.quad_errors = 0
        self.bus_errors = 0
        self.reopens = 0
        self.reopen_failures = 0
        self.drain_limited = 0
        self.resyncs = 0
        self.bad_bursts = 0
        self.bad_by_reason = dict.fromkeys(BAD_REASONS, 0)
        self._bad_window_t = -math.inf
        self._bad_window_n = 0
        self._distrust_until = -math.inf
        self._budget = 0.0  # counts the host-time budget allows now (see _implausible)
        self._budget_t = 0.0
        self._pending: bytes | None = None
        self._have_sample = False
        self._have_status = False
        self._raw_ts = 0
        self._last_status_ts = -1
        self._reset_flag = False
        self._gyro_last_word = -1

    @property
    def bus(self) -> can.BusABC | None:
        """The python-can bus in use (None while closed)."""
        return self._bus

    def _open_bus(self) -> can.BusABC:
        if self.interface not in can.VALID_INTERFACES:
            raise DeviceError(
                f"encoder card: unknown python-can interface {self.interface!r} "
                f"(channel {self.channel!r}); valid: {', '.join(sorted(can.VALID_INTERFACES))}"
            )
        try:
            # udp_multicast: no FD, confined to this machine (can_frames.open_bus)
            return open_bus(self.interface, self.channel, self.bus_kwargs)
        except Exception as exc:  # noqa: BLE001 - any driver failure is a configure error
            raise DeviceError(
                f"encoder card: cannot open CAN interface {self.interface!r} channel "
                f"{self.channel!r}: {type(exc).__name__}: {exc}"
            ) from exc

    @property
    def reader(self) -> FrameReader | None:
        """Where the frames come from (None while closed)."""
        return self._reader

    @property
    def reader_kind(self) -> str:
        """How frames are read: python-can's recv or its socket directly."""
        return self._reader.kind if self._reader is not None else "closed"

    def _attach(self, bus: can.BusABC) -> None:
        self._close_reader()
        self._bus = bus
        self._reader = frame_reader(bus, self.direct_socket)

    def _close_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def configure(self) -> None:
        """Open the CAN bus (unless one was given). Raises DeviceError naming the bus."""
        try:
            if self._bus is None:
                self._attach(self._open_bus())
                self._owns_bus = True
            else:
                self._attach(self._bus)
        except OSError as exc:  # the socket of the bus is already unusable
            raise DeviceError(f"encoder card: cannot read CAN interface {self.interface!r} "
                              f"channel {self.channel!r}: {exc}") from exc
        self._retry_at = None
        self._backoff = self.reopen_backoff_s

    def retry_in_background(self, error: str) -> None:
        """configure() failed (no such interface yet): start anyway, LOST, and let read()
        reopen the bus with back-off until it appears (degraded start)."""
        self.last_error = error
        self._owns_bus = True
        self._retry_at = -math.inf
        self.activate()

    def activate(self) -> None:
        """Start from a clean state: the first sample re-initialises the counters."""
        self._reset_state()
        self.health = Health.LOST

    def deactivate(self) -> None:
        """Nothing to make safe: the card only transmits."""

    def cleanup(self) -> None:
        """Shut down the bus if this reader opened it. Safe to call more than once."""
        self._close_reader()
        bus, self._bus = self._bus, None
        if bus is not None and self._owns_bus:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - best effort on release
                pass
        self.health = Health.LOST

    def write(self, now: float) -> None:
        """The card takes no commands."""

    # ----------------------------------------------------------------- queries
    def age(self, now: float) -> float:
        """Seconds since the last accepted sample arrived (inf before the first)."""
        return now - self.arrival

    def fresh(self, now: float) -> bool:
        """True when the last sample is at most ``stale_after_s`` old."""
        return now - self.arrival <= self.stale_after_s

    def distrusted(self, now: float) -> bool:
        """True for ``bad_window_s`` after a burst of implausible frames."""
        return now < self._distrust_until

    def gyro_age(self, now: float) -> float:
        """Seconds since the last gyro frame arrived (inf before the first)."""
        return now - self.gyro_arrival

    def gyro_fresh(self, now: float) -> bool:
        """True when the last gyro frame is at most ``stale_after_s`` old."""
        return now - self.gyro_arrival <= self.stale_after_s

    # ----------------------------------------------------------------- per tick
    def take_sample(self) -> float:
        """The loop takes this tick's angles: the card-clock time (s) from the sample it
        took last to the latest one, 0.0 when no new sample came since (in real time the
        card's cycles and the loop's ticks run on two clocks, so a tick finds none or two
        now and then), NaN before a first step. Call once per tick, after the reads."""
        us, prev = self.card_time_us, self._taken_us
        if self.samples == self._taken_n:
            return 0.0 if prev is not None else math.nan
        self._taken_n = self.samples
        self._taken_us = us
        return math.nan if prev is None else (us - prev) * TIMESTAMP_SCALE

    def read(self, now: float) -> None:
        """Drain pending frames without blocking (at most ``max_frames_per_read``)."""
        if self._retry_at is not None:
            if now < self._retry_at or not self._recover(now):
                self.health = Health.LOST
                return
        reader = self._reader
        if reader is None:
            self.health = Health.LOST
            return
        recv, on_frame = reader.recv, self._on_frame
        try:
            for _ in range(self.max_frames_per_read):
                frame = recv()
                if frame is None:
                    break
                can_id, data = frame
                on_frame(can_id, data, now)
            else:
                self.drain_limited += 1
        except Exception as exc:  # noqa: BLE001 - never raise into the loop
            self._on_bus_error(exc, now)
            self.health = _LOST
            return
        self._update_health(now)

    def _update_health(self, now: float) -> None:
        age = now - self.arrival
        if age > self.lost_after_s:
            self.health = _LOST
        elif (age > self.stale_after_s or self.status & ENCODER_FAULTS
              or now < self._distrust_until):
            self.health = _DEGRADED
        else:
            self.health = _OK

    def _on_bus_error(self, exc: Exception, now: float) -> None:
        self.bus_errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self._close_reader()
        if self._owns_bus and self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:  # noqa: BLE001 - the bus is already broken
                pass
            self._bus = None
        self._pending = None
        self._retry_at = now + self._backoff
        self._backoff = min(self._backoff * 2.0, self.reopen_backoff_max_s)

    def _recover(self, now: float) -> bool:
        """Reopen an owned bus (or retry a given one); False if it is still down."""
        if self._owns_bus:
            try:
                bus = self._open_bus()
            except DeviceError as exc:
                self.reopen_failures += 1
                self.last_error = str(exc)
                self._retry_at = now + self._backoff
                self._backoff = min(self._backoff * 2.0, self.reopen_backoff_max_s)
                return False
            self.reopens += 1
        elif self._bus is None:
            return False
        else:
            bus = self._bus
        try:
            self._attach(bus)
        except OSError as exc:
            self._on_bus_error(exc, now)
            return False
        self._retry_at = None
        self._backoff = self.reopen_backoff_s
        return True

    def _on_frame(self, can_id: int, data: bytes, now: float) -> None:
        """One frame: ``can_id`` in SocketCAN form (id | EFF/RTR/ERR flags)."""
        tap = self.raw_tap
        if tap is not None:  # raw traffic for the log (the loop drains it)
            tap.append((can_id & CAN_EFF_MASK, data))
        # our ids first: they are 11-bit, so a match has no flag bits and is no BAD_FRAME
        # (the same outcome as checking those first, in fewer comparisons a frame)
        if can_id == self._id_counts:
            kind = 0
        elif can_id == self._id_status:
            kind = 1
        elif can_id == self._id_gyro:
            kind = 2
        elif can_id == BAD_FRAME:
            self._bad("malformed", now)
            return
        elif can_id & CAN_ERR_FLAG:
            self.error_frames += 1
            return
        else:  # extended, remote, or an id not ours
            self.foreign_frames += 1
            return
        if len(data) != 8:  # what makes the payload unpacks below safe
            self._bad("malformed", now)
            return
        self.frames += 1
        if kind == 0:
            self._on_counts(data)
        elif kind == 1:
            self._on_status(data, now)
        else:
            self._on_gyro(data, now)

    def _on_counts(self, payload: bytes) -> None:
        pending = self._pending
        if pending is not None:
            if pending == payload:
                self.duplicates += 1  # the same frame twice before its STATUS
            else:
                self.unpaired += 1  # the STATUS of the previous COUNTS never came
        self._pending = payload

    def _on_status(self, data: bytes, now: float) -> None:
        ts, seq, status, crc, temp = STATUS_FRAME.unpack(data)
        if not self._have_status:
            self._have_status = True
        else:
            gap = (seq - self.seq) & 0xFF
            if gap != 1:  # (the usual next cycle: nothing lost, no duplicate)
                if gap == 0 and ts == self._last_status_ts:
                    self.duplicates += 1  # a repeated cycle: no new information
                    self._pending = None
                    return
                self.lost += (gap - 1) & 0xFF
        self.seq = seq
        self._last_status_ts = ts
        self.status = status
        self.temperature_c = temp
        if status & _QUAD_ERRORS:
            self.quad_errors += 1
        pending = self._pending
        self._pending = None
        if pending is None:
            self.unpaired += 1  # this cycle's COUNTS was lost: no motion from it
            return
        # crc8_j1850 of the 8-byte COUNTS payload (_on_counts takes no other size), unrolled
        t = _CRC8_TABLE
        b0, b1, b2, b3, b4, b5, b6, b7 = pending
        if t[t[t[t[t[t[t[t[0xFF ^ b0] ^ b1] ^ b2] ^ b3] ^ b4] ^ b5] ^ b6] ^ b7] ^ 0xFF != crc:
            self.unpaired += 1  # a COUNTS not of this cycle: no motion from it
            return
        raw_l, raw_r = COUNTS_FRAME.unpack(pending)
        reset_now = (status & CARD_RESET) != 0
        if not self._have_sample:
            self.count_l = self.sign_l * raw_l
            self.count_r = self.sign_r * raw_r
            self.card_time_us = ts
            self._have_sample = True
            self._budget_t = now
            self._budget = math.inf  # capped at the first step
        else:
            d = (ts - self._raw_ts) & _M32  # as a signed 32-bit step (three a frame)
            dts = d - 0x100000000 if d & 0x80000000 else d
            if reset_now and not self._reset_flag:
                # The card restarted: keep the counts continuous, bridge the clock with
                # the host's arrival times.
                self.card_resets += 1
                self.card_time_us += max(1, round((now - self.arrival) * 1e6))
            else:
                d = (raw_l - self.raw_l) & _M32
                dl = d - 0x100000000 if d & 0x80000000 else d
                d = (raw_r - self.raw_r) & _M32
                dr = d - 0x100000000 if d & 0x80000000 else d
                why = self._implausible(dts, dl, dr, now)
                if why is None:
                    self.count_l += self.sign_l * dl
                    self.count_r += self.sign_r * dr
                    self.card_time_us += dts
                elif now - self.arrival > self.lost_after_s:
                    # nothing accepted for lost_after_s: follow this stream from here on,
                    # without motion from the step, bridging the clock with host time
                    self.resyncs += 1
                    self.card_time_us += max(1, round((now - self.arrival) * 1e6))
                else:
                    self._bad(why, now)  # nothing of this sample is taken
                    return
        self._reset_flag = reset_now
        self.raw_l = raw_l
        self.raw_r = raw_r
        self._raw_ts = ts
        cpr = self.counts_per_rev
        self.theta_l = _TAU * self.count_l / cpr
        self.theta_r = _TAU * self.count_r / cpr
        self.card_time = self.card_time_us * TIMESTAMP_SCALE
        self.arrival = now
        self.samples += 1

    def _implausible(self, dts: int, dl: int, dr: int, now: float) -> str | None:
        """Why a CRC-valid sample cannot be true (module doc), or None."""
        if dts < 0:
            return "time_backwards"
        k = self._max_counts_per_us
        if k is None:
            return None
        a = dl if dl >= 0 else -dl
        b = dr if dr >= 0 else -dr
        step = a if a >= b else b  # max(|dl|, |dr|)
        if step > k * dts + 2.0:  # +2: quantisation of both ends of the step
            return "speed"
        # refilled at the limit's counts per second of host time, holding BUDGET_S of it:
        # min(cap, refilled)
        budget = self._budget + (now - self._budget_t) * self._count_rate
        cap = self._budget_cap
        if not budget < cap:
            budget = cap
        self._budget_t = now
        if step > budget + 2.0:
            self._budget = budget
            return "speed"
        self._budget = budget - step
        return None

    def _bad(self, reason: str, now: float) -> None:
        """Count one bad frame by reason; a burst distrusts the card for a while."""
        self.bad_frames += 1
        self.bad_by_reason[reason] += 1
        if now - self._bad_window_t > self.bad_window_s:
            self._bad_window_t = now
            self._bad_window_n = 0
        self._bad_window_n += 1
        if self._bad_window_n >= self.bad_burst:
            if now >= self._distrust_until:
                self.bad_bursts += 1
            self._distrust_until = now + self.bad_window_s
            self._bad_window_t = now
            self._bad_window_n = 0

    def _on_gyro(self, data: bytes, now: float) -> None:
        rate, word = GYRO_FRAME.unpack(data)
        seq = word >> 24
        lo = word & _M24
        had_gyro = self.gyro_seq >= 0
        if had_gyro:
            if word == self._gyro_last_word:
                self.gyro_duplicates += 1
                return
            self.gyro_lost += (((seq - self.gyro_seq) & 0xFF) - 1) & 0xFF
        self._gyro_last_word = word
        self.gyro_seq = seq
        self.gyro_frames += 1
        # Place the 24-bit stamp next to the unwrapped card clock (or the last gyro stamp).
        if self._have_sample:
            base = self.card_time_us
        elif had_gyro:
            base = self.gyro_time_us
        else:
            base = lo
        d = (lo - base) & _M24
        if d & 0x800000:
            d -= 0x1000000
        self.gyro_time_us = base + d
        self.gyro_time = self.gyro_time_us * TIMESTAMP_SCALE
        self.yaw_rate = self.gyro_sign * rate * YAW_RATE_SCALE
        self.gyro_arrival = now
