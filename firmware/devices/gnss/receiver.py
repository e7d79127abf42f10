"""u-blox ZED-F9P GNSS receiver on a serial port: NMEA in, ENU fixes out.

Two layers, one implementation of parsing:

- :class:`NmeaParser` (no I/O): frames a raw byte stream (NMEA lines, u-blox UBX and
  RTCM3 binary frames, garbage) in work linear in its input, counts every rejected piece
  by reason, decodes GGA, RMC, VTG, GST and HDT (and Unicore's GGAH, RMCH... variants)
  with pynmeagps, refuses implausible values (each reason counted), and assembles the
  sentences of one epoch (same UTC time) into one immutable :class:`GnssFix` in the
  local ENU frame. UBX-NAV-RELPOSNED (an F9P moving-base/rover pair's dual-antenna
  heading; the F9P has no NMEA HDT) is decoded too and gives the epoch's heading as HDT
  does. Complete UBX / RTCM3 frames go to optional hooks (``on_ubx``, ``on_rtcm``), so
  receiver configuration (ACK-ACK / ACK-NAK) reads the same stream.
  Used by the receiver, by ``probe_gnss`` and by tests on plain bytes.
- :class:`GnssReceiver` (``create("gnss", "nmea_serial", ...)``): the control loop's
  ``read(now)`` reads the port without blocking, at most ``max_bytes_per_tick`` bytes a
  tick (the rest waits for the next tick; partial frames carry over in the parser's
  buffer), and parses them; a thread only reopens a lost port.

Why not pyubx2's ``UBXReader`` for framing: it reads from a stream, blocking for the
length a header claims (which would block the loop on a serial port), and after a bad
checksum it drops the whole claimed length (up to 64 kB), losing the NMEA sentences
inside it; on the ``b5 62 01 07 00 10`` junk of issue 11 it never delivers the valid
sentences between the fake headers. The framer here resyncs at the next possible frame
start, with a bounded checksum budget (``CHECK_CREDIT_PER_BYTE``); pyubx2 parses the
complete frames handed to ``on_ubx`` where a consumer wants them decoded.

Epoch assembly: RMC and GST carry the UTC time; VTG and HDT do not and belong to the
epoch of the last timed sentence. A fix is published (``new_fix``) when the GGA of an
epoch arrives, with whatever RMC/VTG/GST/HDT of that epoch came before it; sentences of
the same epoch that come after the GGA (GST and HDT on the F9P) refine the published
fix in place (same epoch, ``new_fix`` not raised again). A second GGA with the same time
(another talker) also only refines.

NAV-RELPOSNED carries GPS time of week (``iTOW``), not UTC: it belongs to the epoch
whose UTC time is iTOW - GPS_UTC_LEAP_S (mod one day), whatever order the receiver sends
the epoch's messages in. Before that epoch's first timed sentence it waits (one slot);
for the current epoch it refines like HDT; for a past epoch it is counted
(``relposned_late``) and not used. Its heading is used only with gnssFixOK,
relPosValid, relPosHeadingValid and a *fixed* carrier solution (carrSoln = 2): a float
baseline of a 0.5-1 m antenna pair can be tens of degrees off while the estimator
weighs every heading with ``sensors.heading_noise``; anything else is counted
(``relposned_no_heading``) as an empty HDT would be.

Frames: ``course_rad`` and ``heading_rad`` are ENU yaw: radians from east,
counter-clockwise positive, in (-pi, pi] (course = atan2(v_north, v_east)). NMEA's
true-north-clockwise degrees are converted with yaw = pi/2 - radians(deg). ``up`` is
relative to the origin's ellipsoidal height h0; the GGA height used is
altitude (MSL) + geoid separation, i.e. height above the WGS-84 ellipsoid.
"""

from __future__ import annotations

import math
import os
import re
import select
import struct
import threading
import time
from collections.abc import Callable
from itertools import accumulate
from typing import Any, NamedTuple

import serial
from pynmeagps import VALNONE, NMEAMessage, NMEAReader
from pynmeagps.nmeatypes_core import NMEA_MSGIDS
from pyubx2.ubxtypes_core import UBX_CLASSES as UBX_CLASS_NAMES

from tmrctl.firmware.devices.base import DeviceError, HardwareComponent, Health, register
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane, compass_deg_to_enu_yaw
from tmrctl.firmware.devices.gnss.quality import Quality, from_gga, quality_from_name

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1.0 / 3.6
MAX_LINE = 1024  # longest NMEA line accepted (PUBX,03 is ~420 bytes); longer = truncated
MAX_UBX_PAYLOAD = 4096  # RXM-RAWX with 64 signals is ~2 kB; a longer "frame" is garbage
MAX_RTCM_PAYLOAD = 1023  # RTCM3: 10-bit length
# Checksum work allowed per received byte (UBX Fletcher, RTCM CRC-24Q), and the most that
# may be saved up. Headers that claim a long frame cost that length to verify; repeated
# fake headers (b5 62 .. .. 00 10 every 6 bytes) would cost ~700x the input. With this
# budget the framer's work stays linear in its input whatever the bytes; a real frame is
# refused only while the port is flooded with such headers (counted in ``over_budget``).
CHECK_CREDIT_PER_BYTE = 4
CHECK_CREDIT_MAX = 4 * (MAX_UBX_PAYLOAD + 8)
# Time going backwards this many GGA epochs in a row is a new time base (receiver reset,
# a capture replayed again): accepted then, counted in ``time_reset``.
TIME_RESET_EPOCHS = 10
DEFAULT_MAX_SPEED = 10.0  # m/s; the robot's track speed limit is 2.5 m/s

USED_TYPES = frozenset({"GGA", "RMC", "VTG", "GST", "HDT"})
# Standard NMEA sentence types pynmeagps knows; "FOO" is its dummy test message.
KNOWN_TYPES = frozenset(NMEA_MSGIDS) - {"FOO"}

# Reasons a decoded sentence is refused (each counted by name, and in "implausible").
IMPLAUSIBLE_REASONS = (
    "bad_time",  # UTC time of day outside [0, 86400)
    "bad_lat",  # latitude not finite or outside [-90, 90]
    "bad_lon",  # longitude not finite or outside [-180, 180]
    "bad_alt",  # altitude or geoid separation not finite / beyond +-100 km
    "bad_hdop",  # HDOP not finite or negative
    "bad_speed",  # ground speed not finite, negative or above max_speed
    "bad_course",  # course over ground not finite or outside [0, 360]
    "bad_heading",  # HDT / RELPOSNED heading not finite or outside [0, 360]
    "bad_std",  # GST sigma not finite or negative
    "time_backwards",  # a timed sentence older than the last published epoch
)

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
    "ubx",  # complete u-blox UBX binary frames with a good checksum (to on_ubx)
    "relposned",  # UBX-NAV-RELPOSNED with a valid fixed-baseline heading, taken
    "relposned_no_heading",  # RELPOSNED whose flags give no valid fixed heading
    "relposned_late",  # RELPOSNED of an epoch already past (or superseded), not used
    "rtcm",  # complete RTCM3 frames with a good CRC-24Q (to on_rtcm)
    "over_budget",  # frame headers not verified: checksum work budget spent (a flood)
    "hook_errors",  # on_ubx / on_rtcm consumers that raised (the stream goes on)
    "fixes",  # epochs published (one per GGA with a position)
    "implausible",  # sentences refused by a plausibility check (the reasons below)
    *IMPLAUSIBLE_REASONS,
    "time_reset",  # time went backwards TIME_RESET_EPOCHS epochs in a row: new time base
)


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
    heading_rad: float | None = None  # ENU yaw, dual antenna (HDT/RELPOSNED), or None
    diff_age: float | None = None  # s, GGA's age of the differential corrections used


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
    n = len(content)
    if n <= 128:
        cs = 0
        for b in content:
            cs ^= b
    else:  # long (junk) lines: fold the bytes as one integer, log2(n) C-speed steps
        cs = int.from_bytes(content, "little")
        while n > 1:
            h = (n + 1) >> 1
            cs = (cs & ((1 << (h << 3)) - 1)) ^ (cs >> (h << 3))
            n = h
    return cs == int(given, 16)


def ubx_checksum(body: bytes | bytearray | memoryview) -> tuple[int, int]:
    """UBX 8-bit Fletcher checksum (CK_A, CK_B) over class, id, length and payload.

    CK_A is the byte sum, CK_B the sum of the running sums: both by C loops (sum,
    itertools.accumulate), ~30 ns a byte against ~75 for pyubx2's calc_checksum."""
    return sum(body) & 0xFF, sum(accumulate(body)) & 0xFF


def _crc24q_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= 0x1864CFB
        table.append(crc & 0xFFFFFF)
    return tuple(table)


_CRC24Q = _crc24q_table()


def crc24q(data: bytes | bytearray | memoryview) -> int:
    """RTCM3 CRC-24Q (same result as pyrtcm's calc_crc24q, table-driven: ~10x faster)."""
    crc = 0
    table = _CRC24Q
    for b in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ table[(crc >> 16) ^ b]
    return crc


# UBX classes u-blox defines (pyubx2's list; 0x66 is its dummy test class): a header with
# another class byte is garbage at once, without waiting for the length it claims.
UBX_CLASSES = frozenset(k[0] for k in UBX_CLASS_NAMES) - {0x66}
# Payload lengths of fixed-size messages a ZED-F9P sends: a header of one of these with
# another length is garbage at once (b5 62 01 07 00 10 claims a 4 kB NAV-PVT).
UBX_FIXED_LENGTHS: dict[tuple[int, int], tuple[int, ...]] = {
    (0x05, 0x00): (2,),  # ACK-NAK
    (0x05, 0x01): (2,),  # ACK-ACK
    (0x01, 0x01): (20,),  # NAV-POSECEF
    (0x01, 0x02): (28,),  # NAV-POSLLH
    (0x01, 0x03): (16,),  # NAV-STATUS
    (0x01, 0x04): (18,),  # NAV-DOP
    (0x01, 0x05): (32,),  # NAV-ATT
    (0x01, 0x07): (92,),  # NAV-PVT
    (0x01, 0x11): (20,),  # NAV-VELECEF
    (0x01, 0x12): (36,),  # NAV-VELNED
    (0x01, 0x13): (28,),  # NAV-HPPOSECEF
    (0x01, 0x14): (36,),  # NAV-HPPOSLLH
    (0x01, 0x20): (16,),  # NAV-TIMEGPS
    (0x01, 0x21): (20,),  # NAV-TIMEUTC
    (0x01, 0x22): (20,),  # NAV-CLOCK
    (0x01, 0x3C): (40, 64),  # NAV-RELPOSNED (M8 / F9)
    (0x01, 0x61): (4,),  # NAV-EOE
}


# UBX-NAV-RELPOSNED version 1 (F9, 64 bytes): version, refStationId, iTOW, relPosN/E/D,
# relPosLength, relPosHeading (1e-5 deg), relPosHP*, accN/E/D/Length, accHeading, flags
RELPOSNED_ID = (0x01, 0x3C)
RELPOSNED = struct.Struct("<BxHIiiiii4xbbbbIIIII4xI")
RELPOSNED_GNSS_FIX_OK = 0x001
RELPOSNED_REL_POS_VALID = 0x004
RELPOSNED_HEADING_VALID = 0x100
RELPOSNED_CARR_FIXED = 2  # flags bits 3-4 (carrSoln): 0 none, 1 float, 2 fixed
_RELPOSNED_NEED = RELPOSNED_GNSS_FIX_OK | RELPOSNED_REL_POS_VALID | RELPOSNED_HEADING_VALID
# GPS - UTC in seconds since 2017-01-01 (no leap second announced since; IERS Bulletin C)
GPS_UTC_LEAP_S = 18

# RTCM3 messages of fixed length (payload bytes): station ARP (1005, 1006 with height),
# GPS and GLONASS ephemerides (1019, 1020). Other lengths for these are garbage at once.
RTCM_FIXED_LENGTHS = {1005: 19, 1006: 21, 1019: 61, 1020: 45}
# A CRC-24Q byte costs about as much as 2 Fletcher bytes here (table lookups, not sum()).
RTCM_CHECK_WEIGHT = 2


class UbxFrame(NamedTuple):
    """One complete UBX frame with a good checksum, as handed to ``on_ubx``.

    ``raw`` is the whole frame (sync to checksum): ``pyubx2.UBXReader.parse(raw)`` gives
    the decoded message (ACK-ACK, ACK-NAK, MON-VER...) when the consumer wants it."""

    msg_class: int
    msg_id: int
    payload: bytes
    raw: bytes


# '$' followed by printable ASCII other than '$'.
# Health members as globals: an Enum class attribute lookup is slow, and read() runs a tick
_OK, _DEGRADED, _LOST = Health.OK, Health.DEGRADED, Health.LOST
_LINE = re.compile(rb"\$[\x20-\x23\x25-\x7e]*")
_SENTENCE = re.compile(rb"\$([^*]*)\*([0-9A-Fa-f]{2})")
_ADDRESS = re.compile(r"[A-Z0-9]{2,16}")


def _frame_start_pattern() -> re.Pattern[bytes]:
    """Where the next frame may start: '$', CR/LF, an RTCM3 preamble, or a UBX sync that
    is not followed by a header the framer refuses at once (a class u-blox does not
    define, a fixed-size message with another length). Skipping those inside the C
    regex search makes runs of issue 11's fake headers cost what random bytes cost."""
    esc = lambda v: re.escape(bytes(v))  # noqa: E731 - local helper
    classes = b"".join(esc((c,)) for c in sorted(UBX_CLASSES))
    refused = [rb"[^" + classes + rb"]"]
    for (cls, mid), lengths in UBX_FIXED_LENGTHS.items():
        ok = b"|".join(esc((n & 0xFF, n >> 8)) for n in lengths)
        refused.append(esc((cls, mid)) + rb"(?=..)(?!" + ok + rb")")
    return re.compile(rb"(?s)[$\r\n\xd3]|\xb5b(?!" + b"|".join(refused) + rb")")


_FRAME_START = _frame_start_pattern()
_EOL = re.compile(rb"[\r\n]+")
_COMPLETE_LINE = re.compile(rb"\$[\x20-\x23\x25-\x7e]*[\r\n]")


class NmeaParser:
    """Raw receiver bytes -> counted sentences and frames -> per-epoch :class:`GnssFix`.

    Frames a mixed stream of NMEA lines, UBX and RTCM3 frames and garbage in work linear
    in its input: every byte is scanned once (garbage runs by a C regex search), and the
    checksum work on headers that claim long frames is bounded by a credit per byte
    (CHECK_CREDIT_PER_BYTE); resync after a bad header is at the next possible frame
    start, so sentences embedded in junk are still found.

    ``feed(data, t_arrival)`` may be given any chunking (one byte at a time or a whole
    file); incomplete frames wait in a buffer. ``flush()`` at end of stream classifies
    what is left. ``on_fix(fix, new_epoch)`` is called for each published fix
    (new_epoch=True) and each refinement of the current one (new_epoch=False).
    ``on_ubx(frame)`` gets every UBX frame with a good checksum (:class:`UbxFrame`),
    ``on_rtcm(frame)`` every RTCM3 frame with a good CRC (bytes). With ``origin=None`` the
    first fix's position becomes the ENU origin. Fixes with a ground speed above
    ``max_speed`` (m/s) are refused, like every other implausible value (see
    IMPLAUSIBLE_REASONS).
    """

    def __init__(
        self,
        origin: tuple[float, float, float] | None = None,
        on_fix: Callable[[GnssFix, bool], None] | None = None,
        on_ubx: Callable[[UbxFrame], None] | None = None,
        on_rtcm: Callable[[bytes], None] | None = None,
        max_speed: float = DEFAULT_MAX_SPEED,
    ) -> None:
        self.ltp: LocalTangentPlane | None = (
            LocalTangentPlane(*origin) if origin is not None else None
        )
        self.on_fix = on_fix
        self.on_ubx = on_ubx
        self.on_rtcm = on_rtcm
        if not (isinstance(max_speed, int | float) and 0.0 < max_speed < math.inf):
            raise ValueError(f"max_speed must be a finite speed > 0 m/s, got {max_speed!r}")
        self.max_speed = float(max_speed)
        self.counts: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.types: dict[str, int] = {}  # ignored/unknown sentence types -> count
        self.latest: GnssFix | None = None
        self.seq = 0  # number of epochs published
        self.bytes_scanned = 0  # bytes the framer has consumed (work measure, tests)
        self.check_bytes = 0  # bytes run through UBX/RTCM checksums (work measure)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        # lines read ahead inside a binary frame still waiting for its claimed length:
        # stream offset of the '$' -> of its terminator (skipped when the scan gets there)
        self._peeked: dict[int, int] = {}
        self._peek_to = 0  # stream offset up to which lines were read ahead
        self._in_garbage = False
        self._credit = CHECK_CREDIT_MAX
        self._epoch: float | None = None  # UTC key of the epoch being assembled
        self._pending: dict[str, float | None] = {}
        self._published_epoch: float | None = None
        self._backwards_in_row = 0
        self._heading_ahead: tuple[float, float] | None = None  # RELPOSNED (epoch, yaw)
        self._plain_seen: set[str] = set()  # used types seen without Unicore's H suffix
        self._t_arrival = 0.0

    # ----------------------------------------------------------------- framing
    def feed(self, data: bytes, t_arrival: float = 0.0) -> None:
        """Add received bytes (arrived at ``t_arrival``) and process complete frames."""
        self._t_arrival = t_arrival
        self._buf += data
        buf = self._buf
        i = 0
        n = len(buf)
        credit = self._credit
        mark = 0  # checksum credit is earned per byte scanned, up to CHECK_CREDIT_MAX
        while i < n:
            b = buf[i]
            if b == 0x24:  # '$'
                if self._peeked:
                    done = self._peeked.pop(self._base + i, None)
                    if done is not None:  # read ahead already
                        i = done - self._base
                        self._in_garbage = False
                        continue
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
            elif b == 0xB5:
                if i + 1 >= n:
                    break  # maybe the start of a UBX header: wait for the next byte
                if buf[i + 1] != 0x62:
                    i = self._garbage(buf, i + 1, n, 1)
                    continue
                if n - i < 6:
                    break
                cls, mid = buf[i + 2], buf[i + 3]
                length = buf[i + 4] | (buf[i + 5] << 8)
                fixed = UBX_FIXED_LENGTHS.get((cls, mid))
                if (
                    length > MAX_UBX_PAYLOAD
                    or cls not in UBX_CLASSES
                    or (fixed is not None and length not in fixed)
                ):
                    i = self._garbage(buf, i + 2, n, 2)
                    continue
                # the budget is checked before waiting for the claimed length: under a
                # flood of fake headers nothing waits behind them
                credit = min(CHECK_CREDIT_MAX, credit + CHECK_CREDIT_PER_BYTE * (i - mark))
                mark = i
                cost = length + 4
                if cost > credit:
                    self.counts["over_budget"] += 1
                    i = self._garbage(buf, i + 2, n, 2)
                    continue
                end = i + 8 + length
                if end > n:
                    self._read_ahead(buf, i + 1, n)
                    break
                credit -= cost
                self.check_bytes += cost
                body = memoryview(buf)[i + 2 : i + 6 + length]
                ok = ubx_checksum(body) == (buf[end - 2], buf[end - 1])
                body.release()
                if ok:
                    self.counts["ubx"] += 1
                    self._in_garbage = False
                    if (cls, mid) == RELPOSNED_ID:
                        self._on_relposned(bytes(buf[i + 6 : end - 2]))
                    if self.on_ubx is not None:
                        raw = bytes(buf[i:end])
                        self._deliver(self.on_ubx, UbxFrame(cls, mid, raw[6:-2], raw))
                    i = end
                else:
                    i = self._garbage(buf, i + 2, n, 2)
            elif b == 0xD3:  # RTCM3: d3, 6 reserved zero bits, 10-bit length, body, CRC
                if n - i < 3:
                    break
                length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
                if buf[i + 1] & 0xFC or length < 2:
                    i = self._garbage(buf, i + 1, n, 1)
                    continue
                if n - i < 5:
                    break
                msg_type = (buf[i + 3] << 4) | (buf[i + 4] >> 4)
                fixed_len = RTCM_FIXED_LENGTHS.get(msg_type, length)
                if not (1001 <= msg_type <= 1299 or msg_type >= 4001) or fixed_len != length:
                    # not an RTCM 3 message number (standard 1001-1299, proprietary
                    # 4001-4095), or a fixed-size one of another length: garbage at
                    # once, without waiting for the length it claims
                    i = self._garbage(buf, i + 1, n, 1)
                    continue
                credit = min(CHECK_CREDIT_MAX, credit + CHECK_CREDIT_PER_BYTE * (i - mark))
                mark = i
                cost = RTCM_CHECK_WEIGHT * (length + 3)
                if cost > credit:
                    self.counts["over_budget"] += 1
                    i = self._garbage(buf, i + 1, n, 1)
                    continue
                end = i + 6 + length
                if end > n:
                    self._read_ahead(buf, i + 1, n)
                    break
                credit -= cost
                self.check_bytes += cost
                body = memoryview(buf)[i : end - 3]
                crc = crc24q(body)
                body.release()
                if crc == (buf[end - 3] << 16 | buf[end - 2] << 8 | buf[end - 1]):
                    self.counts["rtcm"] += 1
                    self._in_garbage = False
                    if self.on_rtcm is not None:
                        self._deliver(self.on_rtcm, bytes(buf[i:end]))
                    i = end
                else:
                    i = self._garbage(buf, i + 1, n, 1)
            else:
                i = self._garbage(buf, i, n, 0)
        self._credit = min(CHECK_CREDIT_MAX, credit + CHECK_CREDIT_PER_BYTE * (i - mark))
        self.bytes_scanned += i
        del buf[:i]
        self._base += i
        if self._peeked:
            base = self._base
            for k in [k for k in self._peeked if k < base]:
                del self._peeked[k]

    def _read_ahead(self, buf: bytearray, j: int, n: int) -> None:
        """A binary header at j-1 waits for the length it claims: the complete NMEA lines
        after it are handled now, not after that length arrived (a fake header claiming
        4 kB would otherwise hold the next fixes back 0.36 s at 115200 baud). Should the
        frame turn out valid, lines read inside it were bytes of its payload: with a good
        NMEA checksum and CR/LF there, that is as unlikely as such a line in any noise.
        Each byte is read ahead at most once."""
        base = self._base
        start = max(j, self._peek_to - base)
        last = start
        for m in _COMPLETE_LINE.finditer(buf, start, n):
            a, t = m.start(), m.end() - 1
            if t - a <= MAX_LINE:
                self._line(bytes(buf[a:t]))
                self._peeked[base + a] = base + t
            last = m.end()
        partial = buf.rfind(b"$", last, n)  # an unfinished line: read it next time,
        if partial < 0 or n - partial > MAX_LINE:  # unless it is too long to be one
            partial = n
        self._peek_to = base + partial

    def _deliver(self, hook: Callable[[Any], None], item: object) -> None:
        """Hand a frame to a consumer; its failure never stops the stream."""
        try:
            hook(item)
        except Exception:
            self.counts["hook_errors"] += 1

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

    def reset_buffer(self) -> None:
        """Drop buffered bytes (after an internal error); counters and fix are kept."""
        self._base += len(self._buf)
        self._peeked.clear()
        self._buf.clear()
        self._in_garbage = False

    def flush(self) -> None:
        """End of stream: count what is left in the buffer (partial line or frame).

        A binary frame whose header is complete but whose claimed length never came is
        truncated, and the bytes after its sync are scanned again: sentences inside it
        are found (each pass moves past one header, so this stays linear)."""
        buf = self._buf
        while buf:
            if buf[0] == 0x24:
                self.counts["truncated"] += 1
                self._base += len(buf)
                buf.clear()
                break
            sync, header = (2, 6) if buf[:2] == b"\xb5b" else (1, 5) if buf[0] == 0xD3 else (0, 0)
            if sync:
                self.counts["truncated"] += 1
                rest = bytes(buf[sync:]) if len(buf) > header else b""
                self._base += len(buf) - len(rest)
                buf.clear()
                self._in_garbage = False
                if rest:
                    self.feed(rest, self._t_arrival)
                continue
            if not self._in_garbage:
                self.counts["garbage"] += 1
            self.counts["garbage_bytes"] += len(buf)
            self._base += len(buf)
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
        if len(address) == 6 and address[5] == "H" and address[2:5] in USED_TYPES:
            # Unicore UM98x: GGAH, RMCH, VTGH, GSTH, HDTH... carry the fields of GGA, RMC...
            # (pynmeagps' Unicore tables map them to the same payloads). A UM982 sends
            # them for its second (heading) antenna beside the plain sentences: once the
            # plain type is seen, the H one is not used for the position
            msg_id = address[2:5]
            if msg_id in self._plain_seen:
                self._count_type("ignored", address[2:])
                return
            # parse as the plain type
            line = b"$" + address[:5].encode() + content[6:] + b"*00"
        elif len(address) != 5:
            msg_id = address[2:]
            if msg_id in KNOWN_TYPES:  # Unicore HPR, HPD, THS2... : not used here
                self._count_type("ignored", msg_id)
            else:
                self.counts["parse_errors"] += 1
            return
        else:
            msg_id = address[2:]
            if msg_id not in USED_TYPES:
                self._count_type("ignored" if msg_id in KNOWN_TYPES else "unknown", msg_id)
                return
            self._plain_seen.add(msg_id)
        try:  # the checksum was verified above: pynmeagps need not compute it again
            msg = NMEAReader.parse(line, validate=VALNONE)
            handled = getattr(self, "_on_" + msg_id.lower())(msg)
        except Exception:  # a bad field must never stop the stream
            self.counts["parse_errors"] += 1
            return
        if handled is None:
            return  # refused as implausible (counted by reason)
        self.counts["sentences_ok" if handled else "empty"] += 1

    def _count_type(self, reason: str, key: str) -> None:
        self.counts[reason] += 1
        self.types[key] = self.types.get(key, 0) + 1

    def _refuse(self, reason: str) -> None:
        """A decoded sentence fails a plausibility check: counted, not used."""
        self.counts["implausible"] += 1
        self.counts[reason] += 1

    # ------------------------------------------------------------ plausibility
    def _time_ok(self, t_utc: float | None, gga: bool = False) -> bool:
        """A timed sentence's UTC: within the day and not older than the last published
        epoch (across midnight counts as forward). Refusals are counted."""
        if t_utc is None:
            return True
        if not 0.0 <= t_utc < 86401.0:  # 60.x s in a leap second
            self._refuse("bad_time")
            return False
        last = self._published_epoch
        if last is None:
            return True
        dt = (round(t_utc, 3) - last) % 86400.0
        if dt == 0.0 or dt < 43200.0:
            if gga:
                self._backwards_in_row = 0
            return True
        if gga:
            self._backwards_in_row += 1
            if self._backwards_in_row >= TIME_RESET_EPOCHS:  # a new time base
                self._backwards_in_row = 0
                self.counts["time_reset"] += 1
                self._published_epoch = None
                return True
        self._refuse("time_backwards")
        return False

    # ---------------------------------------------------------- epoch assembly
    def _enter_epoch(self, t_utc: float | None) -> None:
        """A timed sentence: switch the epoch being assembled when its time differs."""
        if t_utc is None:
            return
        t_utc = round(t_utc, 3)
        if t_utc != self._epoch:
            self._epoch = t_utc
            self._pending = {}
            ahead = self._heading_ahead
            if ahead is not None:
                if ahead[0] == t_utc:  # RELPOSNED came before this epoch's sentences
                    self._pending["heading_rad"] = ahead[1]
                    self._heading_ahead = None
                elif (t_utc - ahead[0]) % 86400.0 < 43200.0:  # its epoch never came
                    self._heading_ahead = None
                    self.counts["relposned_late"] += 1

    def _apply(self, fields: dict[str, float | None]) -> None:
        """Store fields for the current epoch; refine the published fix if it is this one."""
        self._pending.update(fields)
        if self.latest is not None and self._published_epoch == self._epoch:
            self.latest = self.latest._replace(**fields)
            if self.on_fix is not None:
                self.on_fix(self.latest, False)

    def _velocity(self, speed: float, cog_deg: float | None) -> dict[str, float | None] | None:
        """Speed and course fields; None (counted) when either is implausible."""
        if not 0.0 <= speed <= self.max_speed:  # NaN fails too
            self._refuse("bad_speed")
            return None
        if cog_deg is None:
            return {"speed_mps": speed, "course_rad": None, "v_east": None, "v_north": None}
        if not 0.0 <= cog_deg <= 360.0:
            self._refuse("bad_course")
            return None
        course = compass_deg_to_enu_yaw(cog_deg)
        return {
            "speed_mps": speed,
            "course_rad": course,
            "v_east": speed * math.cos(course),
            "v_north": speed * math.sin(course),
        }

    def _on_gga(self, msg: NMEAMessage) -> bool | None:
        t_utc = _seconds_of_day(msg.time)
        lat, lon, alt = _num(msg.lat), _num(msg.lon), _num(msg.alt)
        if t_utc is None or lat is None or lon is None or alt is None:
            return False
        sep = _num(msg.sep) or 0.0
        hdop = _num(msg.HDOP)
        # NaN fails every range test below (each written so that it must pass)
        if not -90.0 <= lat <= 90.0:
            self._refuse("bad_lat")
            return None
        if not -180.0 <= lon <= 180.0:
            self._refuse("bad_lon")
            return None
        if not (-1e5 <= alt <= 1e5 and -1e5 <= sep <= 1e5):
            self._refuse("bad_alt")
            return None
        if hdop is not None and not 0.0 <= hdop < math.inf:
            self._refuse("bad_hdop")
            return None
        if not self._time_ok(t_utc, gga=True):
            return None
        self._enter_epoch(t_utc)
        height = alt + sep
        if self.ltp is None:
            self.ltp = LocalTangentPlane(lat, lon, height)
        east, north, up = self.ltp.to_enu(lat, lon, height)
        quality = from_gga(int(msg.quality or 0))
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
            num_sv=max(0, int(msg.numSV or 0)),
            hdop=hdop,
            std_east=p.get("std_east"),
            std_north=p.get("std_north"),
            std_up=p.get("std_up"),
            speed_mps=p.get("speed_mps"),
            course_rad=p.get("course_rad"),
            v_east=p.get("v_east"),
            v_north=p.get("v_north"),
            heading_rad=p.get("heading_rad"),
            diff_age=_num(msg.diffAge),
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

    def _on_rmc(self, msg: NMEAMessage) -> bool | None:
        speed_kn = _num(msg.spd)
        if msg.status != "A" or speed_kn is None:
            return False
        t_utc = _seconds_of_day(msg.time)
        fields = self._velocity(speed_kn * KNOT_MPS, _num(msg.cog))
        if fields is None or not self._time_ok(t_utc):
            return None
        self._enter_epoch(t_utc)
        self._apply(fields)
        return True

    def _on_vtg(self, msg: NMEAMessage) -> bool | None:
        sog_kmh, sog_kn = _num(msg.sogk), _num(msg.sogn)
        if msg.posMode == "N" or (sog_kmh is None and sog_kn is None):
            return False
        speed = sog_kmh * KMH_MPS if sog_kmh is not None else sog_kn * KNOT_MPS
        fields = self._velocity(speed, _num(msg.cogt))
        if fields is None:
            return None
        self._apply(fields)
        return True

    def _on_gst(self, msg: NMEAMessage) -> bool | None:
        std_lat, std_lon = _num(msg.stdLat), _num(msg.stdLong)
        if std_lat is None or std_lon is None:
            return False
        std_alt = _num(msg.stdAlt)
        if not all(0.0 <= v < math.inf for v in (std_lat, std_lon, std_alt) if v is not None):
            self._refuse("bad_std")
            return None
        t_utc = _seconds_of_day(msg.time)
        if not self._time_ok(t_utc):
            return None
        self._enter_epoch(t_utc)
        self._apply({"std_east": std_lon, "std_north": std_lat, "std_up": std_alt})
        return True

    def _on_hdt(self, msg: NMEAMessage) -> bool | None:
        heading = _num(msg.headingT)
        if heading is None:
            return False
        if not 0.0 <= heading <= 360.0:
            self._refuse("bad_heading")
            return None
        self._apply({"heading_rad": compass_deg_to_enu_yaw(heading)})
        return True

    def _on_relposned(self, payload: bytes) -> None:
        """UBX-NAV-RELPOSNED: the epoch's dual-antenna heading (see the module)."""
        if len(payload) != RELPOSNED.size or payload[0] != 1:
            self.counts["parse_errors"] += 1  # the M8's 40-byte version 0 has no heading
            return
        f = RELPOSNED.unpack(payload)  # see RELPOSNED for the fields
        itow, heading, flags = f[2], f[7], f[17]
        if flags & _RELPOSNED_NEED != _RELPOSNED_NEED or (flags >> 3) & 3 != RELPOSNED_CARR_FIXED:
            self.counts["relposned_no_heading"] += 1
            return
        if not 0 <= itow < 604_800_000:
            self._refuse("bad_time")
            return
        deg = heading * 1e-5
        if not 0.0 <= deg <= 360.0:  # NaN fails too
            self._refuse("bad_heading")
            return
        yaw = compass_deg_to_enu_yaw(deg)
        key = round(((itow - 1000 * GPS_UTC_LEAP_S) % 86_400_000) / 1000.0, 3)
        epoch = self._epoch
        if epoch is not None and key == epoch:
            self._apply({"heading_rad": yaw})
        elif epoch is None or (key - epoch) % 86400.0 < 43200.0:
            if self._heading_ahead is not None:
                self.counts["relposned_late"] += 1  # superseded before its epoch came
            self._heading_ahead = (key, yaw)
        else:
            self.counts["relposned_late"] += 1
            return
        self.counts["relposned"] += 1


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
    """ZED-F9P (or any NMEA receiver) on a serial port, read by the control loop.

    Each ``read(now)`` polls the port without blocking (``poll``): it takes what has
    arrived, at most ``max_bytes_per_tick`` bytes (the rest waits in the OS buffer for the
    next tick), feeds the parser, and updates: ``latest`` (newest :class:`GnssFix` or
    None), ``new_fix`` (a new epoch since the previous read), ``usable`` (latest is fresh,
    i.e. younger than ``stale_timeout``, and its quality >= ``min_quality``) and
    ``health``: OK = usable; DEGRADED = data flowing but no fix, fix stale or below
    min_quality; LOST = port closed/disappeared or no bytes for ``lost_timeout``. The work
    of a tick is bounded by that byte count (the framer is linear, see NmeaParser); a
    thread only reopens a lost port (blocking open and back-off off the loop). ``now``
    must be on the same time base as ``clock`` (default time.monotonic).

    ``on_ubx`` / ``on_rtcm`` receive the UBX / RTCM3 frames read from the port (in the
    loop thread: keep them cheap, e.g. append to a deque).
    """

    name = "gnss"

    @classmethod
    def from_config(cls, *, port: str, baudrate: int, origin_lat: float, origin_lon: float,
                    origin_h: float, min_quality: str, max_bytes_per_tick: int,
                    max_speed: float, clock: Callable[[], float] = time.monotonic,
                    **_other: Any) -> GnssReceiver:
        """From the ``[gnss]`` section as keyword arguments, with the loop's ``clock``
        (the receiver set-up and NTRIP keys are not the reader's)."""
        return cls(port=port, baudrate=baudrate, origin=(origin_lat, origin_lon, origin_h),
                   min_quality=min_quality, clock=clock,
                   max_bytes_per_tick=max_bytes_per_tick, max_speed=max_speed)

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
        max_bytes_per_tick: int = 256,
        max_speed: float = DEFAULT_MAX_SPEED,
        on_ubx: Callable[[UbxFrame], None] | None = None,
        on_rtcm: Callable[[bytes], None] | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(port, str) or not port:
            raise DeviceError(f"gnss: port must be a device path, got {port!r}")
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise DeviceError(f"gnss {port}: baudrate must be a positive int, got {baudrate!r}")
        if not isinstance(max_bytes_per_tick, int) or max_bytes_per_tick < 1:
            raise DeviceError(
                f"gnss {port}: max_bytes_per_tick must be an int >= 1, got {max_bytes_per_tick!r}"
            )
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
        self.read_timeout = float(read_timeout)  # kept for callers; reads never wait now
        self.reopen_backoff = (float(reopen_backoff[0]), float(reopen_backoff[1]))
        self.max_bytes_per_tick = max_bytes_per_tick
        # Loop side (written only by read()/poll()).
        self.latest: GnssFix | None = None
        self.new_fix = False
        self.new_heading = False  # the published epoch's heading arrived after it
        self._read_heading: float | None = None
        self.usable = False
        try:
            self.parser = NmeaParser(
                self.ltp.origin, None, on_ubx=on_ubx, on_rtcm=on_rtcm, max_speed=max_speed
            )
        except ValueError as exc:
            raise DeviceError(f"gnss {port}: {exc}") from None
        self.raw_tap: Any = None  # a collections.deque the loop drains, when logging raw
        self.link: dict[str, int] = {
            "port_lost": 0,
            "reopen_attempts": 0,
            "reopened": 0,
            "reader_errors": 0,
            "bytes_read": 0,
            "full_ticks": 0,  # polls that took max_bytes_per_tick (more was waiting)
        }
        self._read_seq = 0
        self._last_rx: float | None = None
        self._link_up = False
        self._serial: serial.Serial | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lost = threading.Event()  # set by the loop when the port failed
        self._hup_checked = -math.inf
        self.last_error = ""

    # ----------------------------------------------------------------- lifecycle
    def _open(self) -> serial.Serial:
        # timeout=0: read() returns at once with what is there (never blocks the loop)
        return serial.Serial(self.port, self.baudrate, timeout=0)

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
        """Start the port keeper thread (configures first if needed)."""
        if self.running:
            return
        if self._serial is None:
            self.configure()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"gnss:{self.port}", daemon=True)
        self._thread.start()

    def retry_in_background(self, error: str) -> None:
        """configure() failed (no such port yet): start the keeper thread anyway; it
        opens the port with back-off once it appears (degraded start)."""
        self.last_error = error
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"gnss:{self.port}", daemon=True)
        self._thread.start()

    def deactivate(self) -> None:
        """Stop the port keeper thread; the port stays open."""
        self._stop.set()
        self._lost.set()  # wake it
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
        """True while the port keeper thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def counters(self) -> dict[str, int]:
        """Sentence counters (see COUNTER_NAMES) plus link events. Copies; not per tick."""
        return {**self.parser.counts, **self.link}

    def _close_serial(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # closing a vanished port may fail
                pass

    # ----------------------------------------------------------- keeper thread
    def _run(self) -> None:
        """Reopen the port after the loop lost it (blocking I/O only, with back-off)."""
        backoff = self.reopen_backoff[0]
        while not self._stop.is_set():
            if self._serial is not None:
                self._lost.wait()
                self._lost.clear()
                continue
            self.link["reopen_attempts"] += 1
            try:
                ser = self._open()
            except Exception as exc:  # port still gone: wait and retry
                self.last_error = f"cannot open serial port {self.port}: {exc}"
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self.reopen_backoff[1])
                continue
            self._serial = ser  # one reference swap; the loop picks it up
            self.last_error = ""
            self.link["reopened"] += 1
            self._link_up = True
            backoff = self.reopen_backoff[0]

    # ---------------------------------------------------------------- loop side
    def poll(self, now: float) -> None:
        """Read what has arrived (at most max_bytes_per_tick) and parse it. Never blocks.

        The arrival time of the bytes is ``clock()``; ``now`` only paces the hang-up
        check."""
        ser = self._serial
        if ser is None:
            return
        fd = getattr(ser, "fd", None)  # pyserial's POSIX port: its fd is non-blocking
        try:
            if fd is not None:
                # one read(2): ~7 us when idle, against ~26 for pyserial's read(), which
                # selects and builds a Timeout first (measured under load)
                try:
                    data = os.read(fd, self.max_bytes_per_tick)
                except BlockingIOError:
                    return
                if not data:
                    # nothing there (pyserial's termios VMIN=0 reads 0 bytes), or a
                    # hang-up: readable with 0 bytes. Told apart by select, every 50 ms
                    if abs(now - self._hup_checked) < 0.05:
                        return
                    self._hup_checked = now
                    if not select.select([fd], [], [], 0)[0]:
                        return
                    data = os.read(fd, self.max_bytes_per_tick)
                    if not data:
                        raise OSError("serial port hung up")
            else:
                data = ser.read(self.max_bytes_per_tick)
                if not data:
                    return
        except Exception as exc:  # port vanished (EIO, unplugged): the keeper reopens it
            self.last_error = f"serial port {self.port} lost: {exc}"
            self.link["port_lost"] += 1
            self._link_up = False
            if self._serial is ser:
                self._close_serial()
            self._lost.set()
            return
        t = self.clock()
        self._last_rx = t
        self.link["bytes_read"] += len(data)
        if len(data) >= self.max_bytes_per_tick:
            self.link["full_ticks"] += 1
        tap = self.raw_tap
        if tap is not None:  # raw bytes for the log
            tap.append(data)
        try:
            self.parser.feed(data, t)
        except Exception:  # a parser bug must not stop the loop
            self.link["reader_errors"] += 1
            self.parser.reset_buffer()

    def read(self, now: float) -> None:
        """Poll the port, take the newest fix and update health (never raises)."""
        try:
            self.poll(now)
            parser = self.parser
            seq, fix = parser.seq, parser.latest
            self.new_fix = seq != self._read_seq
            self._read_seq = seq
            # a heading (HDT, RELPOSNED) that completed the published epoch after its GGA
            heading = None if fix is None else fix.heading_rad
            self.new_heading = (not self.new_fix and heading is not None
                                and self._read_heading is None)
            self._read_heading = heading
            self.latest = fix
            fresh = fix is not None and now - fix.t_arrival <= self.stale_timeout
            self.usable = fresh and fix.quality >= self.min_quality
            last_rx = self._last_rx
            if not self._link_up or last_rx is None or now - last_rx > self.lost_timeout:
                self.health = _LOST
            elif self.usable:
                self.health = _OK
            else:
                self.health = _DEGRADED
        except Exception:  # never raise into the loop
            self.usable = False
            self.health = _LOST

    def write(self, now: float) -> None:
        """Nothing to send from the loop: the receiver is configured at start
        (devices/ubx_config.py) and RTCM3 comes from the NTRIP companion (ntrip.py)."""
