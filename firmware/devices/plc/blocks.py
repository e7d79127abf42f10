"""The robot PC <-> PLC data contract: one definition shared by both protocols.

Two fixed-size big-endian blocks (S7 byte order) are exchanged every inner tick:

* the COMMAND block (S7: DB100, 16 bytes), written whole by the PC;
* the STATUS block (S7: DB101, 36 bytes), read whole by the PC.

Over Modbus TCP the very same bytes are carried as 16-bit holding registers
(big-endian inside a register, the register holding the lower byte offset first,
so a FLOAT32/UDINT occupies two registers in big word order). A block's register
``n`` is its bytes ``2n, 2n+1``; the register map is derived from the same field
table (:func:`modbus_register_map`). Flags are whole WORDs, never single bits
(snap7's server corrupts bit writes; a real PLC gets whole-word semantics too).

This module also holds :class:`PlcAdapterBase`, the link behaviour shared by the
S7 and Modbus adapters (counters, health, life-counter and sequence checks, and a
background connector thread), so the contract is implemented exactly once.
"""

from __future__ import annotations

import enum
import math
import struct
import threading
import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any

from tmrctl.firmware.devices.base import DeviceError, HardwareComponent, Health

_perf_counter = time.perf_counter
_OK, _DEGRADED = Health.OK, Health.DEGRADED

# --------------------------------------------------------------------------- layout


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a block: byte offset, S7 type, struct code, unit and meaning."""

    name: str
    offset: int
    s7_type: str
    code: str
    unit: str
    meaning: str

    @property
    def size(self) -> int:
        """Size of the field in bytes."""
        return struct.calcsize(">" + self.code)


COMMAND_FIELDS: tuple[Field, ...] = (
    Field("flags", 0, "WORD", "H", "-",
          "bit0 enable, bit1 brake release, bit2 reset faults (rising edge); rest 0"),
    Field("pc_life", 2, "UINT", "H", "-",
          "PC life counter, +1 on every write (wraps 65535 -> 0); the PLC watchdog"),
    Field("torque_l", 4, "REAL", "f", "N m", "left track torque setpoint at the sprocket"),
    Field("torque_r", 8, "REAL", "f", "N m", "right track torque setpoint at the sprocket"),
    Field("seq", 12, "UDINT", "I", "-",
          "command sequence number, +1 on every write (wraps 2^32 -> 0)"),
)

STATUS_FIELDS: tuple[Field, ...] = (
    Field("plc_life", 0, "UINT", "H", "-", "PLC life counter, +1 every PLC scan (wraps)"),
    Field("flags", 2, "WORD", "H", "-",
          "bit0 drive ready, bit1 enabled, bit2 e-stop active, bit3 watchdog tripped, "
          "bit4 brake engaged, bit5 fault, bit6 torque limited; rest 0"),
    Field("fault_code", 4, "UINT", "H", "-",
          "0 none, 1 e-stop, 2 watchdog, 3 drive fault, 4 bad setpoint (see PlcFault)"),
    Field("watchdog_ms", 6, "UINT", "H", "ms",
          "the PLC's PC-life-counter watchdog time (0: not reported); checked at arm"),
    Field("seq_echo", 8, "UDINT", "I", "-", "seq of the last command the PLC applied"),
    Field("torque_l", 12, "REAL", "f", "N m", "measured left torque at the sprocket"),
    Field("torque_r", 16, "REAL", "f", "N m", "measured right torque at the sprocket"),
    Field("speed_l", 20, "REAL", "f", "rad/s", "measured left motor speed at the sprocket"),
    Field("speed_r", 24, "REAL", "f", "rad/s", "measured right motor speed at the sprocket"),
    Field("dc_bus_v", 28, "REAL", "f", "V", "drive DC bus voltage"),
    Field("torque_limit", 32, "REAL", "f", "N m",
          "the PLC's torque clamp at the sprocket (0: not reported); checked at arm"),
)


def _struct_of(fields: tuple[Field, ...]) -> struct.Struct:
    """Build the precompiled struct of a field table and check offsets are contiguous."""
    fmt = ">" + "".join(f.code for f in fields)
    pos = 0
    for f in fields:
        if f.offset != pos:
            raise AssertionError(f"layout gap/overlap at field {f.name}")  # pragma: no cover
        if f.size > 1 and f.offset % 2:
            raise AssertionError(f"{f.name}: S7 needs even offsets")  # pragma: no cover
        pos += f.size
    return struct.Struct(fmt)


COMMAND_STRUCT = _struct_of(COMMAND_FIELDS)  # ">HHffI"
STATUS_STRUCT = _struct_of(STATUS_FIELDS)  # ">HHHHIffffff"
COMMAND_SIZE = COMMAND_STRUCT.size  # 16 bytes
STATUS_SIZE = STATUS_STRUCT.size  # 36 bytes
COMMAND_REGISTERS = COMMAND_SIZE // 2  # 8
STATUS_REGISTERS = STATUS_SIZE // 2  # 18
COMMAND_REGS_STRUCT = struct.Struct(f">{COMMAND_REGISTERS}H")
STATUS_REGS_STRUCT = struct.Struct(f">{STATUS_REGISTERS}H")

DB_COMMAND_DEFAULT = 100
DB_STATUS_DEFAULT = 101
HR_COMMAND_DEFAULT = 0  # holding register address (0-based, i.e. 40001) of the command
HR_STATUS_DEFAULT = 16  # holding register address of the status (40017)

# Command flag bits (WORD at COMMAND offset 0)
CMD_ENABLE = 0x0001
CMD_BRAKE_RELEASE = 0x0002
CMD_RESET_FAULTS = 0x0004

# Status flag bits (WORD at STATUS offset 2)
ST_DRIVE_READY = 0x0001
ST_ENABLED = 0x0002
ST_ESTOP = 0x0004
ST_WATCHDOG = 0x0008
ST_BRAKE = 0x0010
ST_FAULT = 0x0020
ST_TORQUE_LIMITED = 0x0040


class PlcFault(enum.IntEnum):
    """STATUS.fault_code: the highest-priority fault present."""

    NONE = 0
    ESTOP = 1  # e-stop active or latched (cleared by reset once released)
    WATCHDOG = 2  # PC life counter stale (also the power-up state)
    DRIVE = 3  # drive reported a fault (latched)
    BAD_SETPOINT = 4  # non-finite torque setpoint (not latched; that side gets 0)


_FLT_MAX = 3.4028234663852886e38

# --------------------------------------------------------------------------- holders


@dataclass(slots=True)
class PlcCommand:
    """What the PC writes. The adapter owns ``pc_life`` and ``seq``; the loop sets the rest."""

    enable: bool = False
    brake_release: bool = False
    reset_faults: bool = False
    torque_l: float = 0.0
    torque_r: float = 0.0
    pc_life: int = 0
    seq: int = 0

    @property
    def flags(self) -> int:
        """The flags WORD."""
        return (
            (CMD_ENABLE if self.enable else 0)
            | (CMD_BRAKE_RELEASE if self.brake_release else 0)
            | (CMD_RESET_FAULTS if self.reset_faults else 0)
        )

    def make_safe(self) -> None:
        """Zero torque, brake applied, drive disabled."""
        self.enable = False
        self.brake_release = False
        self.reset_faults = False
        self.torque_l = 0.0
        self.torque_r = 0.0


@dataclass(slots=True)
class PlcStatus:
    """What the PLC reports (one STATUS block, decoded)."""

    plc_life: int = 0
    flags: int = ST_BRAKE
    fault_code: int = 0
    seq_echo: int = 0
    torque_l: float = 0.0
    torque_r: float = 0.0
    speed_l: float = 0.0
    speed_r: float = 0.0
    dc_bus_v: float = 0.0
    watchdog_ms: int = 0
    torque_limit: float = 0.0

    @property
    def drive_ready(self) -> bool:
        """The drive reports ready."""
        return bool(self.flags & ST_DRIVE_READY)

    @property
    def enabled(self) -> bool:
        """The PLC applies the commanded torques."""
        return bool(self.flags & ST_ENABLED)

    @property
    def estop_active(self) -> bool:
        """The e-stop input is active now."""
        return bool(self.flags & ST_ESTOP)

    @property
    def watchdog_tripped(self) -> bool:
        """The PLC's PC-life-counter watchdog has tripped (latched)."""
        return bool(self.flags & ST_WATCHDOG)

    @property
    def brake_engaged(self) -> bool:
        """The holding brakes are applied."""
        return bool(self.flags & ST_BRAKE)

    @property
    def fault(self) -> bool:
        """A fault is present (``fault_code`` says which)."""
        return bool(self.flags & ST_FAULT)

    @property
    def torque_limited(self) -> bool:
        """A torque setpoint was clamped at the PLC's limit in the last scan."""
        return bool(self.flags & ST_TORQUE_LIMITED)


# --------------------------------------------------------------------------- pack/unpack


def _f32(x: float) -> float:
    """Make a float packable as REAL (out-of-range -> +-inf; NaN stays NaN)."""
    if -_FLT_MAX <= x <= _FLT_MAX:
        return x
    if x != x:
        return x
    return math.inf if x > 0 else -math.inf


def pack_command_into(buf: bytearray, cmd: PlcCommand, offset: int = 0) -> None:
    """Encode ``cmd`` into ``buf`` (COMMAND_SIZE bytes at ``offset``)."""
    # cmd.flags and _f32 inline, in the same order (this runs every tick)
    flags = ((CMD_ENABLE if cmd.enable else 0) | (CMD_BRAKE_RELEASE if cmd.brake_release else 0)
             | (CMD_RESET_FAULTS if cmd.reset_faults else 0))
    pc_life = cmd.pc_life & 0xFFFF
    tl = float(cmd.torque_l)
    if not -_FLT_MAX <= tl <= _FLT_MAX:
        tl = _f32(tl)
    tr = float(cmd.torque_r)
    if not -_FLT_MAX <= tr <= _FLT_MAX:
        tr = _f32(tr)
    COMMAND_STRUCT.pack_into(buf, offset, flags, pc_life, tl, tr, cmd.seq & 0xFFFFFFFF)


def pack_command(cmd: PlcCommand) -> bytes:
    """Encode ``cmd`` as a new COMMAND block."""
    buf = bytearray(COMMAND_SIZE)
    pack_command_into(buf, cmd)
    return bytes(buf)


def unpack_command_into(buf: bytes | bytearray | memoryview, cmd: PlcCommand,
                        offset: int = 0) -> PlcCommand:
    """Decode a COMMAND block into ``cmd`` (undefined flag bits are ignored)."""
    flags, cmd.pc_life, cmd.torque_l, cmd.torque_r, cmd.seq = COMMAND_STRUCT.unpack_from(
        buf, offset)
    cmd.enable = bool(flags & CMD_ENABLE)
    cmd.brake_release = bool(flags & CMD_BRAKE_RELEASE)
    cmd.reset_faults = bool(flags & CMD_RESET_FAULTS)
    return cmd


def pack_status_into(buf: bytearray, st: PlcStatus, offset: int = 0) -> None:
    """Encode ``st`` into ``buf`` (STATUS_SIZE bytes at ``offset``)."""
    STATUS_STRUCT.pack_into(
        buf, offset, st.plc_life & 0xFFFF, st.flags & 0xFFFF, st.fault_code & 0xFFFF,
        st.watchdog_ms & 0xFFFF, st.seq_echo & 0xFFFFFFFF, _f32(st.torque_l),
        _f32(st.torque_r), _f32(st.speed_l), _f32(st.speed_r), _f32(st.dc_bus_v),
        _f32(st.torque_limit),
    )


def pack_status(st: PlcStatus) -> bytes:
    """Encode ``st`` as a new STATUS block."""
    buf = bytearray(STATUS_SIZE)
    pack_status_into(buf, st)
    return bytes(buf)


def unpack_status_into(buf: bytes | bytearray | memoryview, st: PlcStatus,
                       offset: int = 0) -> PlcStatus:
    """Decode a STATUS block into ``st`` (no allocation beyond struct's tuple)."""
    (st.plc_life, st.flags, st.fault_code, st.watchdog_ms, st.seq_echo, st.torque_l,
     st.torque_r, st.speed_l, st.speed_r, st.dc_bus_v,
     st.torque_limit) = STATUS_STRUCT.unpack_from(buf, offset)
    return st


# --------------------------------------------------------------------------- Modbus map


@dataclass(frozen=True, slots=True)
class RegisterField:
    """One field of the Modbus register map (0-based holding register address)."""

    block: str
    name: str
    register: int
    count: int
    s7_type: str
    unit: str


_MODBUS_TYPE = {"WORD": "UINT16", "UINT": "UINT16", "UDINT": "UINT32", "REAL": "FLOAT32"}


def modbus_register_map(hr_command: int = HR_COMMAND_DEFAULT,
                        hr_status: int = HR_STATUS_DEFAULT) -> list[RegisterField]:
    """The holding-register map derived from the block layouts.

    Every field at byte offset ``o`` of a block starting at register ``base`` sits at
    register ``base + o // 2``; 32-bit fields take two registers, high word first.
    """
    out: list[RegisterField] = []
    for block, base, fields in (("command", hr_command, COMMAND_FIELDS),
                                ("status", hr_status, STATUS_FIELDS)):
        for f in fields:
            out.append(RegisterField(block, f.name, base + f.offset // 2, f.size // 2,
                                     _MODBUS_TYPE[f.s7_type], f.unit))
    return out


def check_register_bases(hr_command: int, hr_status: int) -> None:
    """Raise DeviceError unless the two register blocks fit and do not overlap."""
    for name, base, n in (("hr_command", hr_command, COMMAND_REGISTERS),
                          ("hr_status", hr_status, STATUS_REGISTERS)):
        if not isinstance(base, int) or isinstance(base, bool) or not 0 <= base <= 65536 - n:
            raise DeviceError(f"{name}={base!r}: must be an int in 0..{65536 - n}")
    if hr_command < hr_status + STATUS_REGISTERS and hr_status < hr_command + COMMAND_REGISTERS:
        raise DeviceError(
            f"hr_command={hr_command} ({COMMAND_REGISTERS} regs) overlaps "
            f"hr_status={hr_status} ({STATUS_REGISTERS} regs)")


# --------------------------------------------------------------------------- adapter base


def _check_positive(name: str, value: Any, upper: float | None = None) -> float:
    """Validate a positive finite number (seconds etc.) or raise DeviceError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise DeviceError(f"{name}={value!r}: must be a positive finite number")
    if upper is not None and value > upper:
        raise DeviceError(f"{name}={value!r}: must be <= {upper}")
    return float(value)


def check_host_port(host: Any, port: Any) -> None:
    """Raise DeviceError on an empty host or a port outside 1..65535."""
    if not isinstance(host, str) or not host.strip():
        raise DeviceError(f"host={host!r}: must be a non-empty host name or address")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise DeviceError(f"port={port!r}: must be an int in 1..65535")


class PlcAdapterBase(HardwareComponent):
    """Link behaviour shared by the S7 and Modbus PLC adapters.

    Reconnection runs in a small background thread that does only this: close dead
    clients and open new ones (first attempt at once after a loss of a link that had
    worked, then with exponential backoff ``backoff_initial_s`` .. ``backoff_max_s``).
    The loop thread never connects or closes a socket: on any error or timeout it
    marks the link LOST, counts it, hands the client to the connector and returns;
    while there is no link read()/write() return in about a microsecond. A finished
    connection is adopted by the loop at its next read()/write().

    Health after a good read: OK when the PLC life counter moved within
    ``plc_stale_s`` and the PLC's sequence echo lags the last written seq by at most
    ``max_seq_lag`` writes; DEGRADED otherwise (and right after a reconnect until the
    first status arrives); LOST without a link.

    Subclasses implement ``_open`` / ``_close`` (connector thread) and
    ``_send_command`` / ``_fetch_status`` (loop thread; raise on any failure).
    """

    protocol = "plc"

    def __init__(self, *, timeout_s: float = 0.004, backoff_initial_s: float = 0.05,
                 backoff_max_s: float = 2.0, connect_timeout_s: float = 1.0,
                 plc_stale_s: float = 0.05, max_seq_lag: int = 10) -> None:
        super().__init__()
        self.timeout_s = _check_positive("timeout_s", timeout_s, upper=1.0)
        self.backoff_initial_s = _check_positive("backoff_initial_s", backoff_initial_s)
        self.backoff_max_s = _check_positive("backoff_max_s", backoff_max_s)
        if self.backoff_max_s < self.backoff_initial_s:
            raise DeviceError(f"backoff_max_s={backoff_max_s!r} < backoff_initial_s="
                              f"{backoff_initial_s!r}")
        self.connect_timeout_s = _check_positive("connect_timeout_s", connect_timeout_s)
        self.plc_stale_s = _check_positive("plc_stale_s", plc_stale_s)
        if isinstance(max_seq_lag, bool) or not isinstance(max_seq_lag, int) or max_seq_lag < 0:
            raise DeviceError(f"max_seq_lag={max_seq_lag!r}: must be an int >= 0")
        self.max_seq_lag = max_seq_lag

        self.command = PlcCommand()
        self.status = PlcStatus()  # last good status
        # counters
        self.writes = 0
        self.reads = 0
        self.errors = 0  # link errors and timeouts (each drops the link)
        self.command_errors = 0  # commands that could not be encoded (not sent)
        self.connects = 0  # links adopted by the loop
        self.connect_failures = 0  # failed attempts in the connector thread
        self.last_error = ""
        # timing of the last exchange (perf_counter seconds)
        self.rtt_write_s = math.nan
        self.rtt_read_s = math.nan
        # every second spent in requests (sent and waited for, failed ones too): the
        # loop takes the difference across a tick as that tick's time on the wire
        self.wire_s = 0.0
        # derived checks
        self.plc_alive = False
        self.seq_lag = 0

        self._client: Any = None  # used by the loop thread only
        self._status_t = -math.inf
        self._plc_life_seen = -1
        self._plc_life_t = -math.inf
        self._cmd_buf = bytearray(COMMAND_SIZE)
        self.status_raw: bytes | bytearray | memoryview = b""  # last STATUS as received
        # STATUS read back by the last write, not yet used; reset when a link is adopted
        # (read() uses it only while that link is up)
        self._status_next: Any = None

        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._want = False  # the loop wants a link (guarded by _lock)
        self._fresh: Any = None  # connected client ready for adoption (guarded by _lock)
        self._graveyard: list[Any] = []  # clients to close (guarded by _lock)
        self._link_worked = False  # the current link carried a good exchange
        self._thread: threading.Thread | None = None

    # ----------------------------------------------------------------- hooks
    @abstractmethod
    def _open(self) -> Any:
        """Connector thread: return a connected client with short I/O timeouts."""

    @abstractmethod
    def _close(self, client: Any) -> None:
        """Connector thread: close a client; must not raise."""

    @abstractmethod
    def _send_command(self, client: Any, buf: bytearray) -> bytes | memoryview | None:
        """Loop thread: write the COMMAND block; raise on any failure. Returns the STATUS
        block when the same exchange read it back (one round trip per tick), else None."""

    @abstractmethod
    def _fetch_status(self, client: Any) -> bytes | bytearray:
        """Loop thread: return the STATUS block bytes; raise on any failure."""

    def _describe(self) -> str:  # pragma: no cover - overridden
        return self.protocol

    # ----------------------------------------------------------------- public state
    @property
    def command_raw(self) -> bytearray:
        """The last COMMAND block as written (reused buffer: copy to keep it)."""
        return self._cmd_buf

    @property
    def link_up(self) -> bool:
        """True while the loop holds a working connection."""
        return self._client is not None

    @property
    def reconnects(self) -> int:
        """Links adopted after the first one."""
        return max(0, self.connects - 1)

    @property
    def rtt_s(self) -> float:
        """Round trip of the last write + read exchange (s); NaN if unknown."""
        return self.rtt_write_s + self.rtt_read_s

    def status_age(self, now: float) -> float:
        """Seconds since the last good status (inf before the first)."""
        return now - self._status_t

    # ----------------------------------------------------------------- lifecycle
    def configure(self) -> None:
        """Start the connector thread (idle until activate())."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._connector_main,
                                        name=f"{self._describe()}-connect", daemon=True)
        self._thread.start()

    def activate(self) -> None:
        """Start connecting; the loop adopts the link at its next read()/write()."""
        if self._thread is None:
            self.configure()
        with self._lock:
            self._want = self._client is None
        self._wake.set()

    def deactivate(self) -> None:
        """Send one safe command (no enable, zero torque, brake), then drop the link."""
        self.command.make_safe()
        if self._client is not None:
            self.write(time.monotonic())
        with self._lock:
            self._want = False
            if self._client is not None:
                self._graveyard.append(self._client)
            self._client = None
            if self._fresh is not None:
                self._graveyard.append(self._fresh)
                self._fresh = None
        self.health = Health.LOST
        self._wake.set()

    def cleanup(self) -> None:
        """Stop the connector thread and close every client. Safe to call twice."""
        with self._lock:
            self._want = False
            for c in (self._client, self._fresh):
                if c is not None:
                    self._graveyard.append(c)
            self._client = None
            self._fresh = None
        self.health = Health.LOST
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self._close_graveyard()

    # ----------------------------------------------------------------- per tick
    def write(self, now: float) -> None:
        """Write the COMMAND block whole (pc_life and seq incremented). Never raises."""
        client = self._client if self._client is not None else self._adopt()
        if client is None:
            self.health = Health.LOST
            return
        cmd = self.command
        try:
            cmd.pc_life = (cmd.pc_life + 1) & 0xFFFF
            cmd.seq = (cmd.seq + 1) & 0xFFFFFFFF
            pack_command_into(self._cmd_buf, cmd)
        except Exception as exc:  # noqa: BLE001 - bad values from the loop: count, not send
            self.command_errors += 1
            self.last_error = f"command not encodable: {exc!r}"
            return
        t0 = _perf_counter()
        try:
            self._status_next = self._send_command(client, self._cmd_buf)
        except Exception as exc:  # noqa: BLE001 - any failure drops the link
            self.wire_s += _perf_counter() - t0
            self._drop(exc)
            return
        self.rtt_write_s = rtt = _perf_counter() - t0
        self.wire_s += rtt
        self.writes += 1
        self._link_worked = True

    def read(self, now: float) -> None:
        """Read the STATUS block (or take the one the last write read back, without a
        request); update health and checks. Never raises."""
        client = self._client if self._client is not None else self._adopt()
        if client is None:
            self.health = Health.LOST
            return
        data = self._status_next
        self._status_next = None
        t0 = _perf_counter()
        try:
            if data is None:
                data = self._fetch_status(client)
                self.rtt_read_s = rtt = _perf_counter() - t0
                self.wire_s += rtt
            else:  # no request now: the write's round trip carried it
                self.rtt_read_s = 0.0
            if len(data) != STATUS_SIZE:
                raise DeviceError(f"status block of {len(data)} bytes, want {STATUS_SIZE}")
        except Exception as exc:  # noqa: BLE001 - any failure drops the link
            if data is None:  # the request failed: its wait was on the wire
                self.wire_s += _perf_counter() - t0
            self._drop(exc)
            return
        self.status_raw = data
        st = unpack_status_into(data, self.status)
        self.reads += 1
        self._status_t = now
        self._link_worked = True
        life = st.plc_life
        if life != self._plc_life_seen:
            self._plc_life_seen = life
            self._plc_life_t = now
        self.plc_alive = alive = now - self._plc_life_t <= self.plc_stale_s
        self.seq_lag = lag = (self.command.seq - st.seq_echo) & 0xFFFFFFFF
        self.health = _OK if alive and lag <= self.max_seq_lag else _DEGRADED

    # ----------------------------------------------------------------- internals
    def _adopt(self) -> Any:
        """Take a freshly connected client from the connector, if there is one."""
        if self._fresh is None:
            return None
        with self._lock:
            client, self._fresh = self._fresh, None
            self._want = False
        if client is None:
            return None
        self._client = client
        self._link_worked = False
        self._status_next = None  # nothing read back on an older link counts
        self._plc_life_seen = -1
        self.connects += 1
        self.health = Health.DEGRADED
        return client

    def _drop(self, exc: BaseException) -> None:
        """Loop thread: the link failed. LOST now; the connector closes and reopens."""
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.health = Health.LOST
        self.plc_alive = False
        with self._lock:
            if self._client is not None:
                self._graveyard.append(self._client)
            self._client = None
            self._want = True
        self._wake.set()

    def _close_graveyard(self) -> None:
        with self._lock:
            dead, self._graveyard = self._graveyard, []
        for c in dead:
            try:
                self._close(c)
            except Exception:  # noqa: BLE001, S110 - closing a dead client
                pass

    def _connector_main(self) -> None:
        """Background thread: close dead clients, open new ones with backoff."""
        delay = 0.0
        next_try = 0.0
        was_wanted = False
        while not self._stop.is_set():
            self._close_graveyard()
            with self._lock:
                want = self._want and self._fresh is None
            if not want:
                was_wanted = False
                self._wake.wait(0.5)
                self._wake.clear()
                continue
            if not was_wanted:  # a new request: after a good link retry at once
                was_wanted = True
                if self._link_worked:
                    delay = 0.0
                next_try = time.monotonic() + delay
            wait = next_try - time.monotonic()
            if wait > 0:
                self._wake.wait(wait)
                self._wake.clear()
                continue
            try:
                client = self._open()
            except Exception as exc:  # noqa: BLE001 - any failure: back off and retry
                self.connect_failures += 1
                self.last_error = f"connect {self._describe()}: {type(exc).__name__}: {exc}"
                delay = min(max(2.0 * delay, self.backoff_initial_s), self.backoff_max_s)
                next_try = time.monotonic() + delay
                continue
            with self._lock:
                if self._stop.is_set() or not self._want:
                    self._graveyard.append(client)
                else:
                    self._fresh = client
                    self._link_worked = False
            was_wanted = False
            # next loss of this link: retry at once only if it carried a good exchange
            delay = min(max(2.0 * delay, self.backoff_initial_s), self.backoff_max_s)
        self._close_graveyard()
