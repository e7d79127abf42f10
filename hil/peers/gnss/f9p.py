"""The bench's ZED-F9P: configured over UBX, fed RTCM3, with an RTK fix that decays.

:class:`F9pEmulator` is the receiver's behaviour without I/O (the bench's pty thread
feeds it what the service writes and writes back what it answers):

- **Configuration.** It starts at the factory default: 1 Hz navigation, 5-decimal NMEA
  minutes, GGA/GLL/GSA/GSV/RMC/VTG on UART1, no GST. ``UBX-CFG-VALSET`` is answered with
  ``UBX-ACK-ACK``, or ``UBX-ACK-NAK`` when a key is unknown to the F9P configuration
  database (pyubx2's) or a value is out of range (the whole message is then refused, as
  the receiver does). It then sends what it was set to: ``CFG-RATE-MEAS`` (and
  ``-NAV``), ``CFG-NMEA-HIGHPREC``, each ``CFG-MSGOUT-NMEA_ID_*_UART1`` rate (every Nth
  navigation epoch, 0 off), ``CFG-UART1-BAUDRATE`` (recorded; a pty has no baud).
  Simulated dual-antenna heading goes out as UBX-NAV-RELPOSNED (ahead of the epoch's
  NMEA) when ``CFG-MSGOUT-UBX_NAV_RELPOSNED_UART1`` is on, as from a moving-base/rover
  pair; otherwise as NMEA HDT, as a receiver with an HDT output would send it.
- **Corrections.** With ``corrections="port"`` the fix follows the RTCM3 frames arriving
  on its port (CRC-checked; corrupt frames are counted and ignored): no correction yet
  -> single; fresh corrections -> float, then RTK fixed after ``converge_s``; corrections
  older than ``float_after_s`` -> float, older than ``dgps_after_s`` -> DGPS, older than
  ``single_after_s`` -> single; when they return, float again until re-converged. With
  ``corrections="radio"`` a base on the receiver's second UART keeps it fixed.
- **Noise.** Below RTK fixed, a slowly wandering error (first-order Gauss-Markov, 10 s
  correlation) of the quality's level is added to the position, and GST reports it.

Times are bench seconds (the caller passes them).
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

from pyubx2 import UBX_CONFIG_DATABASE

from tmrctl.firmware.devices.gnss.geodesy import enu_yaw_to_compass_deg
from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.devices.gnss.receiver import (
    GPS_UTC_LEAP_S,
    RELPOSNED,
    RELPOSNED_CARR_FIXED,
    RELPOSNED_GNSS_FIX_OK,
    RELPOSNED_HEADING_VALID,
    RELPOSNED_REL_POS_VALID,
)
from tmrctl.firmware.devices.gnss.rtcm3 import crc24q, message_type, station_id
from tmrctl.firmware.devices.gnss.ubx_config import RELPOSNED_KEY
from tmrctl.hil.peers.gnss import nmea as nmea_emitter
from tmrctl.hil.peers.gnss.nmea import SimFix

KEY_NAMES = {keyid: name for name, (keyid, _t) in UBX_CONFIG_DATABASE.items()}
# bytes of a value by the key ID's size field (bits 28..30)
_VALUE_BYTES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8}
NMEA_TYPES = ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG", "GST", "ZDA", "GNS", "GRS", "GBS",
              "DTM", "VLW", "THS")
FACTORY_ON = ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG")
BAUDS = (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
# 1-sigma horizontal error of each quality, m (RTK fixed: the simulator's own noise)
NOISE = {Quality.FLOAT: 0.15, Quality.DGPS: 0.5, Quality.SINGLE: 1.2}


def factory_config() -> dict[str, int]:
    """The F9P's factory values of the keys this emulator acts on."""
    cfg = {"CFG_RATE_MEAS": 1000, "CFG_RATE_NAV": 1, "CFG_NMEA_HIGHPREC": 0,
           "CFG_UART1_BAUDRATE": 38400}
    for t in NMEA_TYPES:
        cfg[f"CFG_MSGOUT_NMEA_ID_{t}_UART1"] = 1 if t in FACTORY_ON else 0
    cfg[RELPOSNED_KEY] = 0
    return cfg


def ubx(msg_class: int, msg_id: int, payload: bytes = b"") -> bytes:
    """A UBX frame (sync, class, id, length, payload, Fletcher-8)."""
    return nmea_emitter.ubx_frame(msg_class, msg_id, payload)


def _ubx_ok(buf: bytearray, i: int, length: int) -> bool:
    ck_a = ck_b = 0
    for b in buf[i + 2:i + 6 + length]:
        ck_a = (ck_a + b) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return buf[i + 6 + length] == ck_a and buf[i + 7 + length] == ck_b


class Solution(NamedTuple):
    """The emulated solution of one epoch: quality and error added to the truth."""

    quality: Quality
    err_east: float  # m
    err_north: float
    sigma: float  # 1-sigma horizontal error of this quality (0: the simulator's RTK noise)
    diff_age: float | None  # s, GGA's age of differential corrections
    station: int | None  # base station ID from 1005


@dataclass
class CorrectionLog:
    """What arrived as corrections: counts, types, station, arrival times."""

    frames: int = 0
    corrupt: int = 0
    types: dict[int, int] = field(default_factory=dict)
    station: int | None = None
    last_t: float | None = None
    returns: list[float] = field(default_factory=list)  # first frame after each loss


class F9pEmulator:
    """A ZED-F9P's configuration, correction input and NMEA output (no I/O)."""

    def __init__(self, corrections: str = "radio", float_after_s: float = 3.0,
                 dgps_after_s: float = 20.0, single_after_s: float = 60.0,
                 converge_s: float = 5.0, factory_default: bool = True, seed: int = 0,
                 talker: str = "GN") -> None:
        if corrections not in ("radio", "port"):
            raise ValueError(f"corrections must be 'radio' or 'port', got {corrections!r}")
        self.corrections = corrections
        self.float_after_s = float_after_s
        self.dgps_after_s = max(dgps_after_s, float_after_s)
        self.single_after_s = max(single_after_s, self.dgps_after_s)
        self.converge_s = converge_s
        self.talker = talker
        self.config = factory_config()
        if not factory_default:  # as the service would have set it
            self.config.update({"CFG_RATE_MEAS": 100, "CFG_NMEA_HIGHPREC": 1})
            for t in NMEA_TYPES:
                self.config[f"CFG_MSGOUT_NMEA_ID_{t}_UART1"] = int(
                    t in ("GGA", "RMC", "VTG", "GST"))
        self.rng = random.Random(seed)
        self.corr = CorrectionLog()
        self.acks = 0
        self.naks = 0
        self.valsets: list[dict[str, int]] = []  # accepted, in order
        self._buf = bytearray()
        self._fresh_since: float | None = None  # corrections fresh since (re-convergence)
        self._next_epoch: float | None = None
        self._epoch_n = 0
        self._err = [0.0, 0.0]  # wandering error east, north (m)
        self._err_t: float | None = None
        self._sigma = 0.0
        self.quality_log: list[tuple[float, Quality]] = []  # changes of quality

    # ------------------------------------------------------------------ input
    def feed(self, data: bytes, t: float) -> bytes:
        """Bytes the host wrote to the receiver, at bench time t -> bytes it answers."""
        buf = self._buf
        buf += data
        out = bytearray()
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b == 0xB5:
                if n - i < 6:
                    break
                if buf[i + 1] != 0x62:
                    i += 1
                    continue
                length = buf[i + 4] | (buf[i + 5] << 8)
                if length > 4096:
                    i += 2
                    continue
                if n - i < 8 + length:
                    break
                if _ubx_ok(buf, i, length):
                    out += self._on_ubx(buf[i + 2], buf[i + 3],
                                        bytes(buf[i + 6:i + 6 + length]))
                    i += 8 + length
                else:
                    i += 2
            elif b == 0xD3:
                if n - i < 3:
                    break
                length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
                if n - i < 6 + length:
                    break
                frame = bytes(buf[i:i + 6 + length])
                if buf[i + 1] & 0xFC or crc24q(frame) != 0:
                    self.corr.corrupt += 1
                    i += 1  # a receiver resynchronises byte by byte
                    continue
                self._on_rtcm(frame, t)
                i += 6 + length
            else:
                i += 1
        del buf[:i]
        if len(buf) > 8192:
            buf.clear()
        return bytes(out)

    def _on_rtcm(self, frame: bytes, t: float) -> None:
        c = self.corr
        c.frames += 1
        mt = message_type(frame)
        c.types[mt] = c.types.get(mt, 0) + 1
        if mt in (1005, 1006):
            c.station = station_id(frame)
        if c.last_t is None or t - c.last_t > self.float_after_s:
            self._fresh_since = t  # (re)starts converging
            if c.last_t is not None:
                c.returns.append(t)
        c.last_t = t

    def _on_ubx(self, cls: int, mid: int, payload: bytes) -> bytes:
        if cls != 0x06:
            return b""  # only configuration is answered
        if mid == 0x8A and self._valset(payload):
            self.acks += 1
            return ubx(0x05, 0x01, bytes((cls, mid)))
        self.naks += 1
        return ubx(0x05, 0x00, bytes((cls, mid)))

    def _valset(self, payload: bytes) -> bool:
        """Apply a CFG-VALSET if every key and value is valid; False (nothing applied)."""
        if len(payload) < 4 or payload[0] not in (0, 1) or not payload[1] & 0x07:
            return False
        i, n, new = 4, len(payload), {}
        while i < n:
            if n - i < 4:
                return False
            keyid = struct.unpack_from("<I", payload, i)[0]
            size = _VALUE_BYTES.get((keyid >> 28) & 0x07)
            name = KEY_NAMES.get(keyid)
            if size is None or name is None or n - i - 4 < size:
                return False
            value = int.from_bytes(payload[i + 4:i + 4 + size], "little")
            if not self._valid(name, value):
                return False
            new[name] = value
            i += 4 + size
        if payload[1] & 0x01:  # RAM layer: in effect now (BBR/flash: after a restart)
            self.config.update(new)
        self.valsets.append(new)
        return True

    @staticmethod
    def _valid(name: str, value: int) -> bool:
        if name == "CFG_RATE_MEAS":
            return 25 <= value <= 10000
        if name == "CFG_RATE_NAV":
            return 1 <= value <= 127
        if name == "CFG_UART1_BAUDRATE":
            return value in BAUDS
        if UBX_CONFIG_DATABASE[name][1] == "L":
            return value in (0, 1)
        return True

    # ----------------------------------------------------------------- output
    @property
    def period_s(self) -> float:
        """Navigation epoch period from CFG-RATE-MEAS x CFG-RATE-NAV."""
        return self.config["CFG_RATE_MEAS"] * self.config["CFG_RATE_NAV"] / 1000.0

    @property
    def highprec(self) -> bool:
        return bool(self.config["CFG_NMEA_HIGHPREC"])

    def correction_age(self, t: float) -> float:
        last = self.corr.last_t
        return math.inf if last is None else max(0.0, t - last)

    def quality(self, t: float) -> Quality:
        """The solution the corrections allow at bench time t."""
        if self.corrections == "radio":
            return Quality.FIXED
        age = self.correction_age(t)
        if age > self.single_after_s:
            return Quality.SINGLE
        if age > self.dgps_after_s:
            return Quality.DGPS
        if age > self.float_after_s:
            return Quality.FLOAT
        since = self._fresh_since if self._fresh_since is not None else t
        return Quality.FIXED if t - since >= self.converge_s else Quality.FLOAT

    def due(self, t_meas: float) -> bool:
        """True when a measurement at t_meas falls on the receiver's navigation grid."""
        period = self.period_s
        if self._next_epoch is None:
            self._next_epoch = math.ceil(t_meas / period - 1e-6) * period
        if t_meas + 1e-6 < self._next_epoch:
            return False
        self._next_epoch = (math.floor(t_meas / period + 1e-6) + 1) * period
        return True

    def solution(self, t: float, quality: Quality | None = None) -> Solution:
        """The receiver's solution at bench time t.

        ``quality`` forces a quality label (the bench's gnss-float / gnss-single faults):
        the position keeps the simulator's RTK noise, as those faults always did."""
        age = self.correction_age(t)
        if quality is not None:
            return Solution(quality, 0.0, 0.0, 0.0, age if math.isfinite(age) else None,
                            self.corr.station)
        q = self.quality(t)
        if not self.quality_log or self.quality_log[-1][1] != q:
            self.quality_log.append((t, q))
        sigma = NOISE.get(q, 0.0)
        dt = 0.0 if self._err_t is None else max(0.0, t - self._err_t)
        self._err_t = t
        # the error is continuous: below RTK fixed it wanders (Gauss-Markov, 10 s) at the
        # quality's level; once fixed it settles within about a second
        a = math.exp(-dt / (10.0 if sigma > 0.0 else 0.3))
        w = sigma * math.sqrt(max(0.0, 1.0 - a * a))
        self._err = [a * e + (self.rng.gauss(0.0, w) if w > 0.0 else 0.0) for e in self._err]
        self._sigma = sigma
        diff_age = None
        if self.corrections == "port" and math.isfinite(age) and q != Quality.SINGLE:
            diff_age = age
        return Solution(q, self._err[0], self._err[1], sigma, diff_age, self.corr.station)

    def sentences(self, fix: SimFix) -> list[bytes]:
        """One navigation epoch's output as configured (call when :meth:`due`)."""
        self._epoch_n += 1
        on = set()
        for t in ("GGA", "RMC", "VTG", "GST"):
            rate = self.config[f"CFG_MSGOUT_NMEA_ID_{t}_UART1"]
            if rate and self._epoch_n % rate == 0:
                on.add(t)
        out: list[bytes] = []
        relpos = self.config[RELPOSNED_KEY]
        if not relpos:
            on.add("HDT")  # no RELPOSNED configured: heading (when simulated) as HDT
        elif fix.heading_rad is not None and self._epoch_n % relpos == 0:
            out.append(relposned_frame(fix.t_utc, fix.heading_rad))
        out += nmea_emitter.epoch_sentences(fix, self.talker, hpnmea=self.highprec,
                                            messages=frozenset(on))
        cfg = self.config
        if cfg["CFG_MSGOUT_NMEA_ID_GLL_UART1"]:
            out.append(_gll(fix, self.talker, self.highprec))
        if cfg["CFG_MSGOUT_NMEA_ID_GSA_UART1"]:
            out.append(nmea_emitter.nmea_sentence(
                self.talker + "GSA", ["A", "3", "02", "05", "12", "15", "18", "24", "25",
                                      "29", "", "", "", "", "1.0", "0.5", "0.8", "1"]))
        if cfg["CFG_MSGOUT_NMEA_ID_GSV_UART1"]:
            sats = ((2, 45, 120, 44), (5, 30, 60, 40), (12, 70, 200, 47), (15, 20, 300, 38),
                    (18, 55, 10, 45), (24, 35, 250, 41), (25, 15, 90, 36), (29, 60, 160, 46))
            for k in range(2):
                fields = ["2", str(k + 1), "08"]
                for prn, el, az, cn in sats[4 * k:4 * k + 4]:
                    fields += [f"{prn:02d}", f"{el:02d}", f"{az:03d}", f"{cn:02d}"]
                out.append(nmea_emitter.nmea_sentence("GPGSV", [*fields, "1"]))
        return out


def relposned_frame(t_utc: float, heading_rad: float, baseline_m: float = 0.6,
                    acc_heading_deg: float = 0.3, flags: int | None = None,
                    heading_e5: int | None = None) -> bytes:
    """UBX-NAV-RELPOSNED (version 1) of a moving-base/rover pair at UTC seconds of day
    ``t_utc`` (on DEFAULT_DATE): rover antenna ``baseline_m`` from the base antenna along
    ENU yaw ``heading_rad``. ``flags`` None: gnssFixOK, diffSoln, relPosValid, carrier
    fixed, heading valid. ``heading_e5`` overrides the heading field (faults)."""
    ms = round(t_utc * 100.0) * 10 + 1000 * GPS_UTC_LEAP_S  # NMEA's 0.01 s grid
    dow = (nmea_emitter.DEFAULT_DATE.weekday() + 1) % 7  # GPS weeks start on Sunday
    itow = (dow * 86_400_000 + ms) % 604_800_000
    deg = enu_yaw_to_compass_deg(heading_rad)
    if heading_e5 is None:
        heading_e5 = round(deg * 1e5) % 36_000_000
    n_cm = baseline_m * 100.0 * math.cos(math.radians(deg))
    e_cm = baseline_m * 100.0 * math.sin(math.radians(deg))
    if flags is None:
        flags = (RELPOSNED_GNSS_FIX_OK | 0x002 | RELPOSNED_REL_POS_VALID
                 | RELPOSNED_CARR_FIXED << 3 | RELPOSNED_HEADING_VALID)
    payload = RELPOSNED.pack(1, 0, itow, int(n_cm), int(e_cm), 0, round(baseline_m * 100.0),
                             heading_e5, 0, 0, 0, 0, 100, 100, 150, 100,
                             round(acc_heading_deg * 1e5), flags)
    return ubx(0x01, 0x3C, payload)


def _gll(fix: SimFix, talker: str, hpnmea: bool) -> bytes:
    from pynmeagps import GET, NMEAMessage

    return NMEAMessage(talker, "GLL", GET, hpnmeamode=hpnmea, lat=fix.lat_deg,
                       lon=fix.lon_deg, time=nmea_emitter.utc_time(fix.t_utc), status="A",
                       posMode=nmea_emitter.POS_MODE[fix.quality]).serialize()
