"""u-blox ZED-F9P GNSS receiver on a serial port: NMEA in, ENU fixes out.

Two layers, one implementation of parsing:

- :class:`NmeaParser` (no I/O): frames a raw byte stream (NMEA lines, u-blox UBX binary
  frames, garbage), counts every rejected piece by reason, decodes GGA, RMC, VTG, GST and
  HDT with pynmeagps, and assembles the sentences of one epoch (same UTC time) into one
  immutable :class:`GnssFix` in the local ENU frame. Used by the receiver's thread, by
  ``probe_gnss`` and by tests on plain bytes.
- :class:`GnssReceiver` (``create("gnss", "nmea_serial", ...)``): a reader thread does
  the serial I/O and parsing and publishes the newest fix by one attribute assignment;
  the control loop's ``read(now)`` only picks it up (no locks, no I/O, never blocks).

Epoch assembly: RMC and GST carry the UTC time; VTG and HDT do not and belong to the
epoch of the last timed sentence. A fix is published (``new_fix``) when the GGA of an
epoch arrives, with whatever RMC/VTG/GST/HDT of that epoch came before it; sentences of
the same epoch that come after the GGA (GST and HDT on the F9P) refine the published
fix in place (same epoch, ``new_fix`` not raised again). A second GGA with the same time
(another talker) also only refines.

Frames: ``course_rad`` and ``heading_rad`` are ENU yaw: radians from east,
counter-clockwise positive, in (-pi, pi] (course = atan2(v_north, v_east)). NMEA's
true-north-clockwise degrees are converted with yaw = pi/2 - radians(deg). ``up`` is
relative to the origin's ellipsoidal height h0; the GGA height used is
altitude (MSL) + geoid separation, i.e. height above the WGS-84 ellipsoid.
"""

from __future__ import annotations

import enum
import math
import re
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import serial
from pynmeagps import VALCKSUM, NMEAMessage, NMEAReader
from pynmeagps.nmeatypes_core import NMEA_MSGIDS

from tmrctl.firmware.devices.base import DeviceError, HardwareComponent, Health, register
from tmrctl.firmware.geodesy import LocalTangentPlane, compass_deg_to_enu_yaw

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6
MAX_LINE = 1024  # longest NMEA line accepted (PUBX,03 is ~420 bytes); longer = truncated
MAX_UBX_PAYLOAD = 4096  # RXM-RAWX with 64 signals is ~2 kB; a longer "frame" is garbage

USED_TYPES = frozenset({"GGA", "RMC", "VTG", "GST", "HDT"})
# Standard NMEA sentence types pynmeagps knows; "FOO" is its dummy test message.
KNOWN_TYPES = frozenset(NMEA_MSGIDS) - {"FOO"}

COUNTER_NAMES = (
    "sentences_ok",  # GGA/RMC/VTG/GST/HDT with data, used
    "empty",  # used types with empty fields (startup, no fix, RMC status V)
    "ignored",  # well-formed, good checksum, a known type this adapter does not use
    "unknown",  # well-formed, good checksum, a type unknown to NMEA 0183 / pynmeagps
    "bad_checksum",  # checksum mismatch
    "truncated",  # line cut short (no *HH, interrupted by '$'/binary, end of stream)
    "parse_errors",  # good checksum but fields pynmeagps or we cannot decode
    "garbage",  # runs of bytes that are neither NMEA nor UBX
    "garbage_bytes",  # bytes in those runs
    "ubx",  # complete u-blox UBX binary frames with a good checksum (skipped)
    "fixes",  # epochs published (one per GGA with a position)
)


class Quality(enum.IntEnum):
    """GNSS solution quality, ordered from worst to best (GGA quality 0, 1, 2, 5, 4)."""

    NONE = 0
    SINGLE = 1
    DGPS = 2
    FLOAT = 3
    FIXED = 4


# GGA quality indicator -> Quality; 3 (PPS), 6 (dead reckoning), 7 (manual), 8 (simulator)
# are not GNSS positions the controller may trust: NONE.
_GGA_QUALITY = {
    0: Quality.NONE,
    1: Quality.SINGLE,
    2: Quality.DGPS,
    4: Quality.FIXED,
    5: Quality.FLOAT,
}


class GnssFix(NamedTuple):
    """One epoch's solution, immutable. Units SI; angles ENU yaw radians (see module)."""

    t_arrival: float  # clock() when the epoch's GGA bytes were read, s (monotonic)
    t_utc: float  # UTC seconds of day from the sentences
    east: float  # m, ENU around the origin
    north: float
    up: float
    lat_deg: float
    lon_deg: float
    height: float  # m above the WGS-84 ellipsoid (GGA alt + sep)
    quality: Quality
    num_sv: int
    hdop: float | None
    std_east: float | None = None  # m, 1 sigma, from GST
    std_north: float | None = None
    std_up: float | None = None
    speed_mps: float | None = None  # ground speed from RMC/VTG
    course_rad: float | None = None  # ENU course over ground, None when not given
    v_east: float | None = None  # m/s, from speed and course
    v_north: float | None = None
    heading_rad: float | None = None  # ENU yaw from HDT (dual antenna), None if absent


def quality_from_name(name: str) -> Quality:
    """'fixed' | 'float' | 'dgps' | 'single' | 'none' -> Quality; ValueError otherwise."""
    try:
        return Quality[str(name).upper()]
    except KeyError:
        raise ValueError(
            f"unknown GNSS quality {name!r}; use one of fixed, float, dgps, single"
        ) from None


def _seconds_of_day(t: object) -> float | None:
    """pynmeagps datetime.time (or '') -> seconds of day."""
    if not hasattr(t, "hour"):
        return None
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond * 1e-6


def _num(value: object) -> float | None:
    """pynmeagps field -> float, None for an empty field."""
    if value == "" or value is None:
        return None
    return float(value)


def _checksum_ok(content: bytes, given: bytes) -> bool:
    cs = 0
    for b in content:
        cs ^= b
    return cs == int(given, 16)


# '$' followed by printable ASCII other than '$'.
_LINE = re.compile(rb"\$[\x20-\x23\x25-\x7e]*")
_SENTENCE = re.compile(rb"\$([^*]*)\*([0-9A-Fa-f]{2})")
_ADDRESS = re.compile(r"[A-Z0-9]{2,16}")
_FRAME_START = re.compile(rb"[$\r\n]|\xb5b")
_EOL = re.compile(rb"[\r\n]+")


class NmeaParser:
    """Raw receiver bytes -> counted sentences -> per-epoch :class:`GnssFix`.

    ``feed(data, t_arrival)`` may be given any chunking (one byte at a time or a whole
    file); incomplete frames wait in a buffer. ``flush()`` at end of stream classifies
    what is left. ``on_fix(fix, new_epoch)`` is called for each published fix
    (new_epoch=True) and each refinement of the current one (new_epoch=False).
    With ``origin=None`` the first fix's position becomes the ENU origin.
    """

    def __init__(
        self,
        origin: tuple[float, float, float] | None = None,
        on_fix: Callable[[GnssFix, bool], None] | None = None,
    ) -> None:
        self.ltp: LocalTangentPlane | None = (
            LocalTangentPlane(*origin) if origin is not None else None
        )
        self.on_fix = on_fix
        self.counts: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.types: dict[str, int] = {}  # ignored/unknown sentence types -> count
        self.latest: GnssFix | None = None
        self.seq = 0  # number of epochs published
        self._buf = bytearray()
        self._in_garbage = False
        self._epoch: float | None = None  # UTC key of the epoch being assembled
        self._pending: dict[str, float | None] = {}
        self._published_epoch: float | None = None
        self._t_arrival = 0.0

    # ----------------------------------------------------------------- framing
    def feed(self, data: bytes, t_arrival: float = 0.0) -> None:
        """Add received bytes (arrived at ``t_arrival``) and process complete frames."""
        self._t_arrival = t_arrival
        self._buf += data
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b == 0x24:  # '$'
                m = _LINE.match(buf, i)
                j = m.end()
                if j >= n:  # no terminator yet
                    if j - i > MAX_LINE:
                        self.counts["truncated"] += 1
                        i = j
                        continue
                    break
                if buf[j] in (0x0D, 0x0A) and j - i <= MAX_LINE:
                    self._line(bytes(buf[i:j]))
                else:  # interrupted by '$', binary or UBX, or too long
                    self.counts["truncated"] += 1
                i = j
                self._in_garbage = False
            elif b in (0x0D, 0x0A):
                m = _EOL.match(buf, i)
                i = m.end()
                self._in_garbage = False
            elif b == 0xB5 and i + 1 < n and buf[i + 1] == 0x62:
                if n - i < 6:
                    break
                length = buf[i + 4] | (buf[i + 5] << 8)
                if length > MAX_UBX_PAYLOAD:
                    i = self._garbage(buf, i + 2, n, 2)
                    continue
                end = i + 8 + length
                if end > n:
                    break
                if self._ubx_checksum_ok(buf, i, length):
                    self.counts["ubx"] += 1
                    self._in_garbage = False
                    i = end
                else:
                    i = self._garbage(buf, i + 2, n, 2)
            elif b == 0xB5 and i + 1 >= n:
                break  # maybe the start of a UBX header: wait for the next byte
            else:
                i = self._garbage(buf, i, n, 0)
        del buf[:i]

    def _garbage(self, buf: bytearray, i: int, n: int, already: int) -> int:
        """Skip a run of garbage from i; returns where the next frame may start."""
        m = _FRAME_START.search(buf, i)
        j = m.start() if m else n
        if m is None and buf[n - 1] == 0xB5 and j - 1 >= i:
            j = n - 1  # keep a trailing 0xB5: it may start a UBX header
        if not self._in_garbage:
            self.counts["garbage"] += 1
            self._in_garbage = True
        self.counts["garbage_bytes"] += already + (j - i)
        return j

    @staticmethod
    def _ubx_checksum_ok(buf: bytearray, i: int, length: int) -> bool:
        ck_a = ck_b = 0
        for k in range(i + 2, i + 6 + length):
            ck_a = (ck_a + buf[k]) & 0xFF
            ck_b = (ck_b + ck_a) & 0xFF
        return buf[i + 6 + length] == ck_a and buf[i + 7 + length] == ck_b

    def reset_buffer(self) -> None:
        """Drop buffered bytes (after an internal error); counters and fix are kept."""
        self._buf.clear()
        self._in_garbage = False

    def flush(self) -> None:
        """End of stream: count what is left in the buffer (partial line or frame)."""
        buf = self._buf
        if buf:
            if buf[0] == 0x24 or buf[:2] == b"\xb5b":
                self.counts["truncated"] += 1
            else:
                if not self._in_garbage:
                    self.counts["garbage"] += 1
                self.counts["garbage_bytes"] += len(buf)
            buf.clear()
        self._in_garbage = False

    # --------------------------------------------------------------- sentences
    def _line(self, line: bytes) -> None:
        """One complete line starting with '$' (terminator stripped)."""
        m = _SENTENCE.fullmatch(line)
        if m is None:
            self.counts["truncated"] += 1
            return
        content, given = m.group(1), m.group(2)
        if not _checksum_ok(content, given):
            self.counts["bad_checksum"] += 1
            return
        address = content.split(b",", 1)[0].decode("ascii")
        if _ADDRESS.fullmatch(address) is None:
            self.counts["parse_errors"] += 1
            return
        if address[0] == "P":  # proprietary (PUBX, PGRM...): never used here
            self._count_type("ignored", address)
            return
        if len(address) != 5:
            self.counts["parse_errors"] += 1
            return
        msg_id = address[2:]
        if msg_id not in USED_TYPES:
            self._count_type("ignored" if msg_id in KNOWN_TYPES else "unknown", msg_id)
            return
        try:
            msg = NMEAReader.parse(line, validate=VALCKSUM)
            handled = getattr(self, "_on_" + msg_id.lower())(msg)
        except Exception:  # a bad field must never stop the stream
            self.counts["parse_errors"] += 1
            return
        self.counts["sentences_ok" if handled else "empty"] += 1

    def _count_type(self, reason: str, key: str) -> None:
        self.counts[reason] += 1
        self.types[key] = self.types.get(key, 0) + 1

    # ---------------------------------------------------------- epoch assembly
    def _enter_epoch(self, t_utc: float | None) -> None:
        """A timed sentence: switch the epoch being assembled when its time differs."""
        if t_utc is None:
            return
        t_utc = round(t_utc, 3)
        if t_utc != self._epoch:
            self._epoch = t_utc
            self._pending = {}

    def _apply(self, fields: dict[str, float | None]) -> None:
        """Store fields for the current epoch; refine the published fix if it is this one."""
        self._pending.update(fields)
        if self.latest is not None and self._published_epoch == self._epoch:
            self.latest = self.latest._replace(**fields)
            if self.on_fix is not None:
                self.on_fix(self.latest, False)

    def _velocity(self, speed: float, cog_deg: float | None) -> dict[str, float | None]:
        if cog_deg is None:
            return {"speed_mps": speed, "course_rad": None, "v_east": None, "v_north": None}
        course = compass_deg_to_enu_yaw(cog_deg)
        return {
            "speed_mps": speed,
            "course_rad": course,
            "v_east": speed * math.cos(course),
            "v_north": speed * math.sin(course),
        }

    def _on_gga(self, msg: NMEAMessage) -> bool:
        t_utc = _seconds_of_day(msg.time)
        lat, lon, alt = _num(msg.lat), _num(msg.lon), _num(msg.alt)
        if t_utc is None or lat is None or lon is None or alt is None:
            return False
        self._enter_epoch(t_utc)
        height = alt + (_num(msg.sep) or 0.0)
        if self.ltp is None:
            self.ltp = LocalTangentPlane(lat, lon, height)
        east, north, up = self.ltp.to_enu(lat, lon, height)
        quality = _GGA_QUALITY.get(int(msg.quality or 0), Quality.NONE)
        p = self._pending
        fix = GnssFix(
            t_arrival=self._t_arrival,
            t_utc=self._epoch,
            east=east,
            north=north,
            up=up,
            lat_deg=lat,
            lon_deg=lon,
            height=height,
            quality=quality,
            num_sv=int(msg.numSV or 0),
            hdop=_num(msg.HDOP),
            std_east=p.get("std_east"),
            std_north=p.get("std_north"),
            std_up=p.get("std_up"),
            speed_mps=p.get("speed_mps"),
            course_rad=p.get("course_rad"),
            v_east=p.get("v_east"),
            v_north=p.get("v_north"),
            heading_rad=p.get("heading_rad"),
        )
        new_epoch = self._published_epoch != self._epoch or self.latest is None
        if not new_epoch:  # duplicate GGA of the same epoch: keep its first arrival time
            fix = fix._replace(t_arrival=self.latest.t_arrival)
        else:
            self.seq += 1
            self.counts["fixes"] += 1
        self.latest = fix
        self._published_epoch = self._epoch
        if self.on_fix is not None:
            self.on_fix(fix, new_epoch)
        return True

    def _on_rmc(self, msg: NMEAMessage) -> bool:
        speed_kn = _num(msg.spd)
        if msg.status != "A" or speed_kn is None:
            return False
        self._enter_epoch(_seconds_of_day(msg.time))
        self._apply(self._velocity(speed_kn * KNOT_MPS, _num(msg.cog)))
        return True

    def _on_vtg(self, msg: NMEAMessage) -> bool:
        sog_kmh, sog_kn = _num(msg.sogk), _num(msg.sogn)
        if msg.posMode == "N" or (sog_kmh is None and sog_kn is None):
            return False
        speed = sog_kmh * KMH_MPS if sog_kmh is not None else sog_kn * KNOT_MPS
        self._apply(self._velocity(speed, _num(msg.cogt)))
        return True

    def _on_gst(self, msg: NMEAMessage) -> bool:
        std_lat, std_lon = _num(msg.stdLat), _num(msg.stdLong)
        if std_lat is None or std_lon is None:
            return False
        self._enter_epoch(_seconds_of_day(msg.time))
        self._apply({"std_east": std_lon, "std_north": std_lat, "std_up": _num(msg.stdAlt)})
        return True

    def _on_hdt(self, msg: NMEAMessage) -> bool:
        heading = _num(msg.headingT)
        if heading is None:
            return False
        self._apply({"heading_rad": compass_deg_to_enu_yaw(heading)})
        return True


def parse_stream(
    data: bytes, origin: tuple[float, float, float] | None = None
) -> tuple[list[GnssFix], NmeaParser]:
    """Parse a whole capture: (final fix of each epoch, the parser with its counters)."""
    fixes: list[GnssFix] = []

    def on_fix(fix: GnssFix, new_epoch: bool) -> None:
        if new_epoch:
            fixes.append(fix)
        else:
            fixes[-1] = fix

    parser = NmeaParser(origin, on_fix)
    parser.feed(data)
    parser.flush()
    return fixes, parser


@register("gnss", "nmea_serial")
class GnssReceiver(HardwareComponent):
    """ZED-F9P (or any NMEA receiver) on a serial port, read by a background thread.

    After each ``read(now)``: ``latest`` (newest :class:`GnssFix` or None), ``new_fix``
    (a new epoch since the previous read), ``usable`` (latest is fresh, i.e. younger
    than ``stale_timeout``, and its quality >= ``min_quality``) and ``health``:
    OK = usable; DEGRADED = data flowing but no fix, fix stale or below min_quality;
    LOST = port closed/disappeared or no bytes for ``lost_timeout``. ``now`` must be on
    the same time base as ``clock`` (default time.monotonic).
    """

    name = "gnss"

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        origin: tuple[float, float, float] | None = None,
        min_quality: str = "float",
        clock: Callable[[], float] = time.monotonic,
        stale_timeout: float = 0.5,
        lost_timeout: float = 2.0,
        read_timeout: float = 0.02,
        reopen_backoff: tuple[float, float] = (0.05, 2.0),
    ) -> None:
        super().__init__()
        if not isinstance(port, str) or not port:
            raise DeviceError(f"gnss: port must be a device path, got {port!r}")
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise DeviceError(f"gnss {port}: baudrate must be a positive int, got {baudrate!r}")
        try:
            self.min_quality = quality_from_name(min_quality)
        except ValueError as exc:
            raise DeviceError(f"gnss {port}: {exc}") from None
        if origin is None:
            raise DeviceError(f"gnss {port}: origin=(lat0_deg, lon0_deg, h0_m) is required")
        try:
            lat0, lon0, h0 = (float(v) for v in origin)
            self.ltp = LocalTangentPlane(lat0, lon0, h0)
        except (TypeError, ValueError) as exc:
            raise DeviceError(f"gnss {port}: bad origin {origin!r}: {exc}") from None
        for label, value in (
            ("stale_timeout", stale_timeout),
            ("lost_timeout", lost_timeout),
            ("read_timeout", read_timeout),
        ):
            if not (isinstance(value, int | float) and value > 0):
                raise DeviceError(f"gnss {port}: {label} must be > 0 s, got {value!r}")
        self.port = port
        self.baudrate = baudrate
        self.clock = clock
        self.stale_timeout = float(stale_timeout)
        self.lost_timeout = float(lost_timeout)
        self.read_timeout = float(read_timeout)
        self.reopen_backoff = (float(reopen_backoff[0]), float(reopen_backoff[1]))
        # Loop side (written only by read()).
        self.latest: GnssFix | None = None
        self.new_fix = False
        self.usable = False
        # Thread side; the loop only reads these references.
        self.parser = NmeaParser(self.ltp.origin, self._on_fix)
        self.raw_tap: Any = None  # a collections.deque the loop drains, when logging raw
        self.link: dict[str, int] = {
            "port_lost": 0,
            "reopen_attempts": 0,
            "reopened": 0,
            "reader_errors": 0,
        }
        self._published: tuple[int, GnssFix | None] = (0, None)
        self._read_seq = 0
        self._last_rx: float | None = None
        self._link_up = False
        self._serial: serial.Serial | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ----------------------------------------------------------------- lifecycle
    def _open(self) -> serial.Serial:
        return serial.Serial(self.port, self.baudrate, timeout=self.read_timeout)

    def configure(self) -> None:
        """Open the serial port; DeviceError naming the port if it cannot be opened."""
        if self._serial is not None:
            return
        try:
            self._serial = self._open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(f"gnss: cannot open serial port {self.port}: {exc}") from None
        self._link_up = True

    def activate(self) -> None:
        """Start the reader thread (configures first if needed)."""
        if self.running:
            return
        if self._serial is None:
            self.configure()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"gnss:{self.port}", daemon=True)
        self._thread.start()

    def deactivate(self) -> None:
        """Stop the reader thread; the port stays open."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._thread = None

    def cleanup(self) -> None:
        """Stop the thread and close the port. Safe to call more than once."""
        self.deactivate()
        self._close_serial()
        self._link_up = False
        self.health = Health.LOST

    @property
    def running(self) -> bool:
        """True while the reader thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def counters(self) -> dict[str, int]:
        """Sentence counters (see COUNTER_NAMES) plus link events. Copies; not per tick."""
        return {**self.parser.counts, **self.link}

    # ------------------------------------------------------------- reader thread
    def _on_fix(self, fix: GnssFix, new_epoch: bool) -> None:
        self._published = (self.parser.seq, fix)  # one reference swap

    def _close_serial(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # closing a vanished port may fail
                pass

    def _run(self) -> None:
        backoff = self.reopen_backoff[0]
        while not self._stop.is_set():
            ser = self._serial
            if ser is None:
                self.link["reopen_attempts"] += 1
                try:
                    self._serial = self._open()
                except Exception:  # port still gone: wait and retry
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2.0, self.reopen_backoff[1])
                    continue
                self.link["reopened"] += 1
                self._link_up = True
                backoff = self.reopen_backoff[0]
                continue
            try:
                waiting = ser.in_waiting
                data = ser.read(waiting if waiting > 0 else 1)
            except Exception:  # port vanished (EIO, unplugged)
                self.link["port_lost"] += 1
                self._link_up = False
                self._close_serial()
                continue
            if data:
                now = self.clock()
                self._last_rx = now
                tap = self.raw_tap
                if tap is not None:  # raw bytes for the log (deque: thread-safe append)
                    tap.append(data)
                try:
                    self.parser.feed(data, now)
                except Exception:  # a parser bug must not kill the reader thread
                    self.link["reader_errors"] += 1
                    self.parser.reset_buffer()

    # ---------------------------------------------------------------- loop side
    def read(self, now: float) -> None:
        """Take the newest published fix and update health (no I/O, no locks)."""
        try:
            seq, fix = self._published
            self.new_fix = seq != self._read_seq
            self._read_seq = seq
            self.latest = fix
            fresh = fix is not None and now - fix.t_arrival <= self.stale_timeout
            self.usable = fresh and fix.quality >= self.min_quality
            last_rx = self._last_rx
            if not self._link_up or last_rx is None or now - last_rx > self.lost_timeout:
                self.health = Health.LOST
            elif self.usable:
                self.health = Health.OK
            else:
                self.health = Health.DEGRADED
        except Exception:  # never raise into the loop
            self.usable = False
            self.health = Health.LOST

    def write(self, now: float) -> None:
        """Nothing to send: the receiver is configured offline (u-center / UBX-CFG)."""
