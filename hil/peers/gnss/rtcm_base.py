"""RTCM3 messages of the bench's emulated base station (what an F9P base streams).

Per epoch: 1005 (station ARP, ECEF), MSM7 for GPS (1077), Galileo (1097) and BeiDou
(1127), and 1230 (GLONASS code-phase biases) every ``bias_every`` epochs. The MSM7
observables are plausible numbers, not a physical constellation: the emulated rover
only needs well-formed, CRC-correct frames (pyrtcm parses them; the tests check it).
Bit layouts from RTCM 10403.3 (field widths as in pyrtcm's RTCM_DATA_FIELDS).
"""

from __future__ import annotations

import math
import random

from pyrtcm import llh2ecef

from tmrctl.firmware.devices.gnss.rtcm3 import frame

# (message type, satellite IDs 1..64, signal IDs 1..32)
MSM7 = {
    "GPS": (1077, (2, 5, 12, 15, 18, 24, 25, 29), (2, 16)),
    "GAL": (1097, (1, 4, 9, 11, 19, 26, 31), (2, 15)),
    "BDS": (1127, (6, 9, 16, 19, 20, 29, 35, 44), (2, 14)),
}


class BitWriter:
    """MSB-first bit packing."""

    def __init__(self) -> None:
        self.value = 0
        self.nbits = 0

    def put(self, value: int, width: int) -> None:
        if value < 0:  # two's complement fields (INT)
            value += 1 << width
        if not 0 <= value < (1 << width):
            raise ValueError(f"{value} does not fit in {width} bits")
        self.value = (self.value << width) | value
        self.nbits += width

    def bytes(self) -> bytes:
        pad = (-self.nbits) % 8
        return (self.value << pad).to_bytes((self.nbits + pad) // 8, "big")


def msg_1005(station: int, lat_deg: float, lon_deg: float, h: float) -> bytes:
    """Stationary RTK reference station ARP (ECEF, 0.1 mm)."""
    x, y, z = llh2ecef(lat_deg, lon_deg, h)
    w = BitWriter()
    w.put(1005, 12)
    w.put(station, 12)
    w.put(0, 6)  # ITRF realisation year
    w.put(1, 1)  # GPS
    w.put(0, 1)  # GLONASS
    w.put(1, 1)  # Galileo
    w.put(0, 1)  # reference-station indicator
    w.put(round(x * 1e4), 38)
    w.put(0, 1)  # single receiver oscillator
    w.put(0, 1)
    w.put(round(y * 1e4), 38)
    w.put(0, 2)  # quarter cycle indicator
    w.put(round(z * 1e4), 38)
    return frame(w.bytes())


def msg_1230(station: int) -> bytes:
    """GLONASS code-phase biases: none signalled (as an F9P base without GLONASS)."""
    w = BitWriter()
    w.put(1230, 12)
    w.put(station, 12)
    w.put(0, 1)  # bias indicator
    w.put(0, 3)  # reserved
    w.put(0, 4)  # FDMA signals mask: none
    return frame(w.bytes())


def msg_msm7(msg_type: int, station: int, tow_ms: int, sats: tuple[int, ...],
             sigs: tuple[int, ...], rng: random.Random, more: bool) -> bytes:
    """One MSM7 message: every satellite observed on every signal."""
    w = BitWriter()
    w.put(msg_type, 12)
    w.put(station, 12)
    w.put(tow_ms % 604_800_000, 30)
    w.put(1 if more else 0, 1)  # multiple message bit
    w.put(0, 3)  # IODS
    w.put(0, 7)  # reserved
    w.put(0, 2)  # clock steering
    w.put(0, 2)  # external clock
    w.put(0, 1)  # divergence-free smoothing
    w.put(0, 3)  # smoothing interval
    w.put(sum(1 << (64 - s) for s in sats), 64)
    w.put(sum(1 << (32 - s) for s in sigs), 32)
    ncell = len(sats) * len(sigs)
    w.put((1 << ncell) - 1, ncell)
    for _ in sats:
        w.put(rng.randint(66, 86), 8)  # rough range, integer ms
    for _ in sats:
        w.put(0, 4)  # extended satellite info
    for _ in sats:
        w.put(rng.randrange(1024), 10)  # rough range modulo 1 ms
    for _ in sats:
        w.put(rng.randint(-800, 800), 14)  # rough phase-range rate, m/s
    for _ in range(ncell):
        w.put(rng.randint(-(1 << 18), 1 << 18), 20)  # fine pseudorange
    for _ in range(ncell):
        w.put(rng.randint(-(1 << 22), 1 << 22), 24)  # fine phase range
    for _ in range(ncell):
        w.put(600, 10)  # lock time indicator
    for _ in range(ncell):
        w.put(0, 1)  # half-cycle ambiguity
    for _ in range(ncell):
        w.put(rng.randint(600, 800), 10)  # CNR, 0.0625 dB-Hz
    for _ in range(ncell):
        w.put(rng.randint(-2000, 2000), 15)  # fine phase-range rate
    return frame(w.bytes())


class BaseStation:
    """The emulated base: one epoch of frames per call to :meth:`epoch`."""

    def __init__(self, lat_deg: float, lon_deg: float, h: float, station: int = 42,
                 seed: int = 0, bias_every: int = 5) -> None:
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(h)):
            raise ValueError("base position must be finite")
        self.station = station
        self.arp = msg_1005(station, lat_deg, lon_deg, h)
        self.rng = random.Random(seed)
        self.bias_every = max(1, bias_every)
        self.epochs = 0

    def epoch(self, tow_ms: int) -> list[bytes]:
        """Frames of one epoch, in a base's order: 1005, MSM7 x3, 1230 (some epochs)."""
        out = [self.arp]
        items = list(MSM7.values())
        for k, (mt, sats, sigs) in enumerate(items):
            out.append(msg_msm7(mt, self.station, tow_ms, sats, sigs, self.rng,
                                more=k < len(items) - 1))
        if self.epochs % self.bias_every == 0:
            out.append(msg_1230(self.station))
        self.epochs += 1
        return out
