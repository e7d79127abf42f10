"""NMEA sentences as a u-blox ZED-F9P sends them, for the HIL bench and tests.

Pure functions: same input, same bytes (every time is given explicitly; pynmeagps would
otherwise stamp NOW). Sentences are built with pynmeagps ``NMEAMessage(..., GET, ...)``
(checksum automatic) with floats rounded first, since pynmeagps writes them with str().
Positions use the F9P high-precision NMEA mode (7-decimal minutes, 0.2 mm).

Angles given to the emitter are ENU yaw radians (0 = east, CCW positive), the
firmware's convention; they are written as NMEA true-north-clockwise degrees.
Talker "GN" by default.
"""

from __future__ import annotations

import datetime
import math
import random
from collections.abc import Iterable
from dataclasses import dataclass

from pynmeagps import GET, NMEAMessage

from tmrctl.firmware.devices.gnss.geodesy import enu_yaw_to_compass_deg
from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.devices.gnss.receiver import KNOT_MPS

DEFAULT_DATE = datetime.date(2024, 6, 1)

# Quality -> GGA quality indicator, and the NMEA 4.1 posMode letter (RMC/VTG).
GGA_QUALITY = {
    Quality.NONE: 0,
    Quality.SINGLE: 1,
    Quality.DGPS: 2,
    Quality.FLOAT: 5,
    Quality.FIXED: 4,
}
POS_MODE = {
    Quality.NONE: "N",
    Quality.SINGLE: "A",
    Quality.DGPS: "D",
    Quality.FLOAT: "F",
    Quality.FIXED: "R",
}


@dataclass(frozen=True)
class SimFix:
    """What the simulated receiver knows at one epoch (inputs of :func:`epoch_sentences`).

    ``height`` is above the WGS-84 ellipsoid; GGA carries height - geoid_sep as altitude.
    ``course_rad`` and ``heading_rad`` are ENU yaw; None leaves them out (no VTG course,
    no HDT). std_* None leaves out GST.
    """

    t_utc: float
    lat_deg: float
    lon_deg: float
    height: float
    quality: Quality = Quality.FIXED
    num_sv: int = 24
    hdop: float = 0.5
    std_east: float | None = None
    std_north: float | None = None
    std_up: float | None = None
    speed_mps: float | None = None
    course_rad: float | None = None
    heading_rad: float | None = None
    geoid_sep: float = 48.5
    diff_age: float | None = None  # s since the last correction used (GGA); None: 1.0
    diff_station: int | None = None  # base station ID of those corrections


def utc_time(t_utc: float) -> datetime.time:
    """Seconds of day -> datetime.time, rounded to the F9P's 0.01 s."""
    centis = round(t_utc * 100.0) % 8_640_000
    seconds, cs = divmod(centis, 100)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return datetime.time(hours, minutes, secs, cs * 10_000)


def gga(
    t_utc: float,
    lat_deg: float,
    lon_deg: float,
    height: float,
    quality: Quality = Quality.FIXED,
    num_sv: int = 24,
    hdop: float = 0.5,
    geoid_sep: float = 48.5,
    talker: str = "GN",
    hpnmea: bool = True,
    diff_age: float | None = None,
    diff_station: int | None = None,
) -> bytes:
    """GGA (7-decimal minutes in high-precision mode, else the F9P default 5).

    Quality.NONE gives the F9P's empty no-fix GGA. diff_age/diff_station None: "1.0" and
    "0000" for float/fixed fixes (a fresh correction), empty otherwise."""
    if quality == Quality.NONE:
        return nmea_sentence(
            talker + "GGA",
            [_hhmmss(t_utc), "", "", "", "", "0", "00", "99.99", "", "", "", "", "", ""],
        )
    sep = round(geoid_sep, 1)
    diff_age_f, station = ("1.0", "0000") if quality in (Quality.FLOAT, Quality.FIXED) else ("", "")
    if diff_age is not None and quality != Quality.SINGLE:
        diff_age_f = f"{diff_age:.1f}"
        station = f"{diff_station or 0:04d}"
    msg = NMEAMessage(
        talker,
        "GGA",
        GET,
        hpnmeamode=hpnmea,
        time=utc_time(t_utc),
        lat=lat_deg,
        lon=lon_deg,
        quality=GGA_QUALITY[quality],
        numSV=int(num_sv),
        HDOP=round(hdop, 2),
        alt=round(height - sep, 4),
        altUnit="M",
        sep=sep,
        sepUnit="M",
        diffAge=diff_age_f,
        diffStation=station,
    )
    return msg.serialize()


def rmc(
    t_utc: float,
    lat_deg: float,
    lon_deg: float,
    speed_mps: float,
    course_rad: float | None,
    quality: Quality = Quality.FIXED,
    date: datetime.date = DEFAULT_DATE,
    talker: str = "GN",
    hpnmea: bool = True,
) -> bytes:
    """RMC: speed in knots, course true degrees (empty when course_rad is None)."""
    msg = NMEAMessage(
        talker,
        "RMC",
        GET,
        hpnmeamode=hpnmea,
        time=utc_time(t_utc),
        status="A" if quality != Quality.NONE else "V",
        lat=lat_deg,
        lon=lon_deg,
        spd=round(speed_mps / KNOT_MPS, 3),
        cog=_course_deg(course_rad),
        date=date,
        mv="",
        mvEW="",
        posMode=POS_MODE[quality],
        navStatus="V",
    )
    return msg.serialize()


def vtg(
    speed_mps: float,
    course_rad: float | None,
    quality: Quality = Quality.FIXED,
    talker: str = "GN",
) -> bytes:
    """VTG: course true degrees, speed in knots and km/h."""
    msg = NMEAMessage(
        talker,
        "VTG",
        GET,
        cogt=_course_deg(course_rad),
        cogtUnit="T",
        cogm="",
        cogmUnit="M",
        sogn=round(speed_mps / KNOT_MPS, 3),
        sognUnit="N",
        sogk=round(speed_mps * 3.6, 3),
        sogkUnit="K",
        posMode=POS_MODE[quality],
    )
    return msg.serialize()


def gst(
    t_utc: float, std_east: float, std_north: float, std_up: float, talker: str = "GN"
) -> bytes:
    """GST: 1-sigma errors in metres (latitude = north, longitude = east)."""
    major, minor = max(std_east, std_north), min(std_east, std_north)
    orient = 0.0 if std_north >= std_east else 90.0
    msg = NMEAMessage(
        talker,
        "GST",
        GET,
        time=utc_time(t_utc),
        rangeRms=round(math.hypot(std_east, std_north), 3),
        stdMajor=round(major, 3),
        stdMinor=round(minor, 3),
        orient=orient,
        stdLat=round(std_north, 3),
        stdLong=round(std_east, 3),
        stdAlt=round(std_up, 3),
    )
    return msg.serialize()


def hdt(heading_rad: float | None, talker: str = "GN") -> bytes:
    """HDT (dual-antenna heading) from ENU yaw; None gives the empty no-heading HDT."""
    value = "" if heading_rad is None else _deg2(heading_rad)
    msg = NMEAMessage(talker, "HDT", GET, headingT=value, headingTu="T")
    return msg.serialize()


def epoch_sentences(fix: SimFix, talker: str = "GN", hpnmea: bool = True,
                    messages: frozenset[str] | None = None) -> list[bytes]:
    """One epoch in the F9P's order: RMC, VTG, GGA, then GST and HDT when given.

    ``messages`` limits the output to those types (None: all five); ``hpnmea`` False
    writes 5-decimal minutes as a receiver at its factory default does."""
    out: list[bytes] = []
    want = messages if messages is not None else frozenset(("RMC", "VTG", "GGA", "GST", "HDT"))
    if fix.speed_mps is not None and fix.quality != Quality.NONE and "RMC" in want:
        out.append(
            rmc(
                fix.t_utc,
                fix.lat_deg,
                fix.lon_deg,
                fix.speed_mps,
                fix.course_rad,
                fix.quality,
                talker=talker,
                hpnmea=hpnmea,
            )
        )
    if fix.speed_mps is not None and fix.quality != Quality.NONE and "VTG" in want:
        out.append(vtg(fix.speed_mps, fix.course_rad, fix.quality, talker=talker))
    if "GGA" in want:
        out.append(gga(
            fix.t_utc,
            fix.lat_deg,
            fix.lon_deg,
            fix.height,
            fix.quality,
            fix.num_sv,
            fix.hdop,
            fix.geoid_sep,
            talker=talker,
            hpnmea=hpnmea,
            diff_age=fix.diff_age,
            diff_station=fix.diff_station,
        ))
    if fix.std_east is not None and fix.std_north is not None and "GST" in want:
        std_up = fix.std_up if fix.std_up is not None else 2.0 * fix.std_north
        out.append(gst(fix.t_utc, fix.std_east, fix.std_north, std_up, talker=talker))
    if fix.heading_rad is not None and "HDT" in want:
        out.append(hdt(fix.heading_rad, talker=talker))
    return out


def startup_sentences(talker: str = "GN") -> list[bytes]:
    """What an F9P sends before its first fix: sentences with empty fields (4 used types)."""
    return [
        nmea_sentence(talker + "RMC", ["", "V", "", "", "", "", "", "", "", "", "", "N", "V"]),
        nmea_sentence(talker + "VTG", ["", "", "", "", "", "", "", "", "N"]),
        nmea_sentence(
            talker + "GGA", ["", "", "", "", "", "0", "00", "99.99", "", "", "", "", "", ""]
        ),
        nmea_sentence(talker + "HDT", ["", "T"]),
    ]


# ------------------------------------------------------------------ fault injection
def nmea_sentence(address: str, fields: Iterable[str]) -> bytes:
    """Any sentence '$ADDRESS,f1,f2*HH\\r\\n' with a correct checksum."""
    content = ",".join([address, *fields]).encode("ascii")
    cs = 0
    for b in content:
        cs ^= b
    return b"$" + content + b"*%02X\r\n" % cs


def corrupt_checksum(sentence: bytes) -> bytes:
    """The same sentence with a wrong checksum (the real one XOR 0x5A)."""
    star = sentence.rindex(b"*")
    good = int(sentence[star + 1 : star + 3], 16)
    return sentence[: star + 1] + b"%02X" % (good ^ 0x5A) + sentence[star + 3 :]


def truncate(sentence: bytes, keep: int) -> bytes:
    """The first ``keep`` bytes of a sentence followed by CRLF (a line cut short)."""
    return sentence.rstrip(b"\r\n")[:keep] + b"\r\n"


def garbage(n: int, seed: int = 0) -> bytes:
    """n deterministic noise bytes with no '$', CR, LF or 0xB5: exactly one garbage run."""
    rng = random.Random(seed)
    excluded = {0x24, 0x0D, 0x0A, 0xB5}
    choices = [b for b in range(256) if b not in excluded]
    return bytes(rng.choice(choices) for _ in range(n))


def ubx_frame(msg_class: int, msg_id: int, payload: bytes = b"") -> bytes:
    """A valid u-blox UBX frame (sync 0xB5 0x62, little-endian length, Fletcher-8)."""
    body = bytes((msg_class, msg_id, len(payload) & 0xFF, len(payload) >> 8)) + payload
    ck_a = ck_b = 0
    for b in body:
        ck_a = (ck_a + b) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return b"\xb5\x62" + body + bytes((ck_a, ck_b))


def _hhmmss(t_utc: float) -> str:
    t = utc_time(t_utc)
    return f"{t.hour:02d}{t.minute:02d}{t.second:02d}.{t.microsecond // 10_000:02d}"


def _deg2(yaw_rad: float) -> float:
    """ENU yaw -> compass degrees rounded to 0.01, in [0, 360)."""
    deg = round(enu_yaw_to_compass_deg(yaw_rad), 2)
    return 0.0 if deg >= 360.0 else deg


def _course_deg(course_rad: float | None) -> float | str:
    return "" if course_rad is None else _deg2(course_rad)


# UBX header claiming a 4 kB NAV-PVT (issue 11's junk; NAV-PVT is 92 bytes), and one of
# a variable-length class (RXM-RAWX) claiming 4 kB: the framer has to verify it.
FAKE_UBX_PVT = b"\xb5\x62\x01\x07\x00\x10"
FAKE_UBX_RAWX = b"\xb5\x62\x02\x15\x00\x10"
FAKE_RTCM_1005 = b"\xd3\x03\xff\x3e\xd0"  # RTCM3 1005 (19 bytes) claiming 1023
FAKE_RTCM_MSM7 = b"\xd3\x03\xff\x43\x50"  # RTCM3 1077 (variable) claiming 1023


def mixed_junk(n: int, seed: int = 0) -> bytes:
    """n deterministic bytes of hostile serial input, none of it a valid frame: runs of
    fake UBX headers (mostly issue 11's), a few fake long UBX/RTCM headers, random bytes,
    and '$' lines that are not NMEA (too long, bad checksum)."""
    rng = random.Random(seed)
    out = bytearray()
    while len(out) < n:
        kind = rng.random()
        if kind < 0.5:
            out += FAKE_UBX_PVT * rng.randint(1, 40)
        elif kind < 0.58:
            out += rng.choice((FAKE_UBX_RAWX, FAKE_RTCM_1005, FAKE_RTCM_MSM7)) * rng.randint(1, 4)
        elif kind < 0.8:
            out += rng.randbytes(rng.randint(1, 200))
        else:
            out += b"$GNGGA," + b"9" * rng.randint(0, 1200) + b"*00\r\n"
    return bytes(out[:n])
