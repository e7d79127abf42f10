"""Configure a u-blox ZED-F9P at start (UBX-CFG-VALSET), and check what it then sends.

:func:`desired_items` turns the service config into configuration items (pyubx2 key
names): navigation rate from ``sensors.gnss_rate`` (``CFG-RATE-MEAS``, ``-NAV`` = 1),
``CFG-NMEA-HIGHPREC`` on, GGA/RMC/VTG/GST on UART1 and every other NMEA output off, and
``CFG-UART1-BAUDRATE`` last. With dual-antenna heading (``sensors.heading``) also
``CFG-MSGOUT-UBX_NAV_RELPOSNED_UART1`` on: an F9P has no NMEA-HDT output (no such key in
pyubx2's F9P database); its moving-base heading is UBX-NAV-RELPOSNED, which the
receiver adapter decodes (devices/gnss.py). A receiver that sends HDT keeps sending it.

:func:`configure_receiver` sends one ``UBX-CFG-VALSET`` per item (built with pyubx2's
``UBXMessage.config_set``) into the chosen layers and waits for its ``UBX-ACK-ACK``; an
``ACK-NAK`` or no answer within the timeout raises :class:`ReceiverConfigError` naming
the key. One key a message, so that a refusal names the key. It runs before the loop
and before the receiver's reader thread opens the port, so it reads the port itself; the
answer is found by searching for the exact 10-byte ACK/NAK frames (linear in the bytes,
whatever else the receiver sends meanwhile). If the receiver is silent at the configured
baud rate, the F9P's factory 38400 is tried, and the port reopened at the configured rate
once the baud key is set.

:class:`FixCheck` then watches the first fixes: rate (from the fixes' UTC times) and
precision (5-decimal NMEA minutes put every latitude and longitude on a 1e-5 minute
grid; 7 decimals almost never), and reports a receiver that does not send what it was
set to, or what ``gnss.configure = false`` assumes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pyubx2 import UBXMessage

from tmrctl.firmware.config import Config
from tmrctl.firmware.devices.base import DeviceError

FACTORY_BAUD = 38400
NMEA_OFF = ("GLL", "GSA", "GSV", "ZDA", "GNS", "GRS", "GBS", "DTM", "VLW", "THS")
NMEA_ON = ("GGA", "RMC", "VTG", "GST")
RELPOSNED_KEY = "CFG_MSGOUT_UBX_NAV_RELPOSNED_UART1"  # dual-antenna heading, every epoch
LAYERS = {"ram": 1, "bbr": 2, "flash": 4}


class ReceiverConfigError(DeviceError):
    """The receiver refused or did not acknowledge a configuration key."""


def desired_items(cfg: Config) -> list[tuple[str, int]]:
    """(pyubx2 key name, value) in the order they are sent; the baud rate last."""
    rate_ms = int(round(1000.0 / cfg.sensors.gnss_rate))
    items: list[tuple[str, int]] = [("CFG_RATE_MEAS", rate_ms), ("CFG_RATE_NAV", 1),
                                    ("CFG_NMEA_HIGHPREC", 1)]
    items += [(f"CFG_MSGOUT_NMEA_ID_{m}_UART1", 1) for m in NMEA_ON]
    items += [(f"CFG_MSGOUT_NMEA_ID_{m}_UART1", 0) for m in NMEA_OFF]
    if cfg.sensors.heading:
        items.append((RELPOSNED_KEY, 1))
    items.append(("CFG_UART1_BAUDRATE", int(cfg.gnss.baudrate)))
    return items


def layer_mask(names: str) -> int:
    """'ram', 'ram+bbr', 'ram+bbr+flash' -> the VALSET layer bits."""
    mask = 0
    for part in names.split("+"):
        if part not in LAYERS:
            raise ValueError(f"unknown configuration layer {part!r}; use ram, bbr, flash")
        mask |= LAYERS[part]
    return mask


def _answers() -> tuple[bytes, bytes]:
    ack = UBXMessage("ACK", "ACK-ACK", 0, clsID=0x06, msgID=0x8A).serialize()
    nak = UBXMessage("ACK", "ACK-NAK", 0, clsID=0x06, msgID=0x8A).serialize()
    return ack, nak


@dataclass
class ConfigReport:
    """What :func:`configure_receiver` did: per key, the answer and its round trip."""

    baud_found: int = 0
    results: list[tuple[str, int, str, float]] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"receiver answered at {self.baud_found} baud"]
        out += [f"{key} = {value}: {answer} ({rtt * 1e3:.0f} ms)"
                for key, value, answer, rtt in self.results]
        return out


def _transact(port: Any, frame: bytes, timeout: float) -> tuple[str, float]:
    """Write one VALSET and wait for its ACK/NAK: ('ACK' | 'NAK' | 'timeout', seconds)."""
    ack, nak = _answers()
    port.reset_input_buffer()
    t0 = time.monotonic()
    port.write(frame)
    port.flush()
    buf = bytearray()
    while (now := time.monotonic()) - t0 < timeout:
        data = port.read(max(1, port.in_waiting))
        if not data:
            continue
        buf += data
        if buf.find(ack) >= 0:
            return "ACK", now - t0
        if buf.find(nak) >= 0:
            return "NAK", now - t0
        del buf[:-9]  # keep what could start an answer split across reads
    return "timeout", timeout


def configure_receiver(port_name: str, items: list[tuple[str, int]], baudrate: int,
                       layers: int = 1, timeout: float = 1.0,
                       opener: Callable[..., Any] | None = None) -> ConfigReport:
    """Send each item as a CFG-VALSET and require its ACK-ACK (see the module)."""
    import serial

    opener = opener or (lambda name, baud: serial.Serial(name, baud, timeout=0.02))
    report = ConfigReport()
    bauds = [baudrate] + ([FACTORY_BAUD] if baudrate != FACTORY_BAUD else [])
    port = None
    try:
        for k, baud in enumerate(bauds):
            try:
                port = opener(port_name, baud)
            except (serial.SerialException, OSError, ValueError) as e:
                raise ReceiverConfigError(f"cannot open {port_name}: {e}") from None
            key, value = items[0]
            answer, rtt = _transact(port, UBXMessage.config_set(layers, 0, [items[0]])
                                    .serialize(), timeout)
            if answer != "timeout" or k == len(bauds) - 1:
                break
            port.close()
            port = None
        report.baud_found = baud
        report.results.append((key, value, answer, rtt))
        _raise_unless_ack(key, value, answer, timeout, port_name, baud)
        for key, value in items[1:]:
            frame = UBXMessage.config_set(layers, 0, [(key, value)]).serialize()
            answer, rtt = _transact(port, frame, timeout)
            if key == "CFG_UART1_BAUDRATE" and value != baud and answer == "timeout":
                # the receiver switched before its ACK got out: check at the new rate
                port.close()
                port = opener(port_name, value)
                answer, rtt = _transact(port, UBXMessage.config_set(
                    layers, 0, [items[0]]).serialize(), timeout)
            report.results.append((key, value, answer, rtt))
            _raise_unless_ack(key, value, answer, timeout, port_name, baud)
    finally:
        if port is not None:
            port.close()
    return report


def _raise_unless_ack(key: str, value: int, answer: str, timeout: float, port: str,
                      baud: int) -> None:
    name = key.replace("_", "-", 2)
    if answer == "NAK":
        raise ReceiverConfigError(f"receiver on {port} refused {name} = {value} (ACK-NAK)")
    if answer != "ACK":
        raise ReceiverConfigError(f"receiver on {port} did not acknowledge {name} = {value} "
                                  f"within {timeout:g} s (tried at {baud} baud)")


class FixCheck:
    """Checks the first ``n`` fixes against the expected rate and NMEA precision.

    ``observe(fix)`` per new fix (a few float operations; after ``n`` fixes it does
    nothing); ``verdict`` is None until decided, then "" (as expected) or the problem.
    """

    def __init__(self, rate_hz: float, n: int = 12, tolerance: float = 0.25) -> None:
        self.rate_hz = rate_hz
        self.n = n
        self.tolerance = tolerance
        self.verdict: str | None = None
        self._t: list[float] = []
        self._on_grid = 0
        self._positions: set[tuple[float, float]] = set()

    def observe(self, t_utc: float, lat_deg: float, lon_deg: float) -> None:
        if self.verdict is not None:
            return
        self._t.append(t_utc)
        if len(self._positions) < 8:
            self._positions.add((lat_deg, lon_deg))
        if _on_5_decimal_grid(lat_deg) and _on_5_decimal_grid(lon_deg):
            self._on_grid += 1
        span = self._t[-1] - self._t[0]
        if len(self._t) >= self.n or (len(self._t) >= 3 and span >= 2.5):
            self._decide()  # a 1 Hz receiver is told within 3 s

    def _decide(self) -> None:
        problems = []
        span = self._t[-1] - self._t[0]
        if span < 0:
            span += 86400.0  # UTC midnight inside the window
        rate = (len(self._t) - 1) / span if span > 0 else math.inf
        if abs(rate - self.rate_hz) > self.tolerance * self.rate_hz:
            problems.append(f"{rate:.1f} Hz fixes, expected {self.rate_hz:g} Hz "
                            "(CFG-RATE-MEAS)")
        # a position that never changed says nothing about the digits (a receiver at a
        # round origin, a simulator without noise): only moving or noisy fixes count
        if self._on_grid == len(self._t) and len(self._positions) >= 3:
            problems.append("5-decimal NMEA minutes (1.85 cm steps; CFG-NMEA-HIGHPREC off)")
        self.verdict = "; ".join(problems)


def _on_5_decimal_grid(deg: float) -> bool:
    minutes = abs(deg) * 60.0 % 60.0
    scaled = minutes * 1e5
    return abs(scaled - round(scaled)) < 1e-3
