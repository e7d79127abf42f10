"""Dual-antenna heading from an F9P moving-base/rover pair (issue 16): the receiver is
configured to send UBX-NAV-RELPOSNED only with ``sensors.heading``, the adapter decodes
it into the epoch's ``heading_rad`` (ENU yaw) whatever the message order, and refuses
invalid or implausible ones by name; the bench F9P sends it when configured."""

from __future__ import annotations

import datetime
import math

import pytest
from pyubx2 import UBXMessage, UBXReader
from pyubx2.ubxhelpers import itow2utc

from tmrctl.firmware import config
from tmrctl.firmware.devices.gnss.receiver import NmeaParser
from tmrctl.firmware.devices.gnss.ubx_config import RELPOSNED_KEY, desired_items
from tmrctl.hil.peers.gnss.f9p import F9pEmulator, relposned_frame, ubx
from tmrctl.hil.peers.gnss.nmea import SimFix, epoch_sentences

ORIGIN = (48.0, 11.0, 500.0)
FIXED_OK = 0x117  # gnssFixOK, diffSoln, relPosValid, carrSoln fixed, heading valid


def _epoch(t: float, heading_rad: float | None = None) -> list[bytes]:
    """RMC, VTG, GGA, GST of one epoch (HDT only when heading_rad is given)."""
    return epoch_sentences(SimFix(t, 48.0, 11.0, 500.0, std_east=0.01, std_north=0.01,
                                  speed_mps=0.0, heading_rad=heading_rad))


def _parse(*chunks: bytes) -> tuple[list, NmeaParser]:
    fixes: list = []

    def on_fix(fix, new_epoch):
        if new_epoch:
            fixes.append(fix)
        else:
            fixes[-1] = fix

    p = NmeaParser(ORIGIN, on_fix)
    for c in chunks:
        p.feed(c)
    return fixes, p


def test_relposned_key_is_configured_only_with_heading() -> None:
    cfg = config.load()
    keys = [k for k, _v in desired_items(cfg)]
    assert cfg.sensors.heading is False and RELPOSNED_KEY not in keys
    cfg = config.replace(cfg, {"sensors.heading": True})
    items = desired_items(cfg)
    assert (RELPOSNED_KEY, 1) in items
    assert items[-1][0] == "CFG_UART1_BAUDRATE"  # baud still last
    assert not any("HDT" in k for k, _v in items)  # no such F9P key
    # the receiver acknowledges the key (it is in the F9P database) and then sends it
    emu = F9pEmulator()
    answer = emu.feed(UBXMessage.config_set(1, 0, [(RELPOSNED_KEY, 1)]).serialize(), 0.0)
    assert UBXReader.parse(answer).identity == "ACK-ACK"
    assert emu.config[RELPOSNED_KEY] == 1


def test_frame_layout_agrees_with_pyubx2() -> None:
    frame = relposned_frame(36000.1, math.radians(30.0))
    msg = UBXReader.parse(frame)  # also verifies the checksum
    assert msg.identity == "NAV-RELPOSNED" and msg.version == 1
    assert msg.relPosHeading == pytest.approx(60.0)  # ENU 30 deg = 60 deg from north
    assert msg.accHeading == pytest.approx(0.3)
    assert (msg.gnssFixOK, msg.diffSoln, msg.relPosValid, msg.carrSoln,
            msg.relPosHeadingValid) == (1, 1, 1, 2, 1)
    assert msg.relPosLength == pytest.approx(60.0)  # cm
    # GPS time of week -> UTC by pyubx2's own conversion: the epoch's NMEA time
    assert itow2utc(msg.iTOW) == datetime.time(10, 0, 0, 100_000)


@pytest.mark.parametrize(("compass_deg", "yaw"), [(0.0, math.pi / 2), (90.0, 0.0),
                                                  (180.0, -math.pi / 2), (270.0, math.pi),
                                                  (300.0, 150.0 * math.pi / 180.0)])
def test_heading_is_enu_yaw_in_either_message_order(compass_deg, yaw) -> None:
    frame = relposned_frame(36000.1, 0.0, heading_e5=round(compass_deg * 1e5))
    after = b"".join(_epoch(36000.0) + _epoch(36000.1)) + frame  # after GGA: refines
    before = b"".join(_epoch(36000.0)) + frame + b"".join(_epoch(36000.1))  # waits
    for stream in (after, before):
        fixes, p = _parse(stream)
        assert fixes[0].heading_rad is None
        assert fixes[1].heading_rad == pytest.approx(yaw, abs=1e-9)
        assert -math.pi < fixes[1].heading_rad <= math.pi
        assert p.counts["relposned"] == 1 and p.counts["implausible"] == 0


def test_heading_round_trip_through_the_emulator() -> None:
    for yaw in (-3.0, -1.2, 0.0, 0.4, 2.9):
        fixes, _p = _parse(relposned_frame(36000.0, yaw) + b"".join(_epoch(36000.0)))
        assert fixes[0].heading_rad == pytest.approx(yaw, abs=1e-6)


@pytest.mark.parametrize("flags", [
    FIXED_OK & ~0x001,  # no gnssFixOK
    FIXED_OK & ~0x004,  # relative position not valid
    FIXED_OK & ~0x100,  # heading not valid
    (FIXED_OK & ~0x18) | (1 << 3),  # float carrier solution
    FIXED_OK & ~0x18,  # no carrier solution
])
def test_relposned_without_a_valid_fixed_heading_is_not_used(flags) -> None:
    frame = relposned_frame(36000.0, 1.0, flags=flags)
    fixes, p = _parse(b"".join(_epoch(36000.0)) + frame)
    assert fixes[0].heading_rad is None
    assert p.counts["relposned_no_heading"] == 1 and p.counts["relposned"] == 0


@pytest.mark.parametrize("heading_e5", [36_000_001, -1, -2**31, 2**31 - 1])
def test_out_of_range_heading_is_refused_by_name(heading_e5) -> None:
    frame = relposned_frame(36000.0, 1.0, heading_e5=heading_e5)
    fixes, p = _parse(b"".join(_epoch(36000.0)) + frame)
    assert fixes[0].heading_rad is None
    assert p.counts["bad_heading"] == 1 and p.counts["implausible"] == 1


def test_old_version_and_late_epochs_are_not_used() -> None:
    v0 = bytearray(relposned_frame(36000.0, 1.0))
    v0[6] = 0  # version 0 (same length): payload byte 0
    v0_frame = ubx(0x01, 0x3C, bytes(v0[6:-2]))
    m8 = ubx(0x01, 0x3C, bytes(40))  # the M8's 40-byte version 0: no heading
    late = relposned_frame(35999.9, 1.0)  # an epoch already past
    fixes, p = _parse(b"".join(_epoch(36000.0)) + v0_frame + m8 + late)
    assert fixes[0].heading_rad is None
    assert p.counts["parse_errors"] == 2 and p.counts["relposned_late"] == 1
    # one waiting for an epoch that never comes is dropped, not applied later
    fixes, p = _parse(relposned_frame(36000.2, 1.0) + b"".join(_epoch(36000.3)))
    assert fixes[0].heading_rad is None and p.counts["relposned_late"] == 1


def test_emulator_sends_relposned_instead_of_hdt_when_configured() -> None:
    fix = SimFix(36000.0, 48.0, 11.0, 500.0, speed_mps=0.0, heading_rad=0.7)
    emu = F9pEmulator(factory_default=False)
    out = b"".join(emu.sentences(fix))
    assert b"HDT," in out and b"\xb5\x62\x01\x3c" not in out  # not configured: HDT
    emu.feed(UBXMessage.config_set(1, 0, [(RELPOSNED_KEY, 1)]).serialize(), 0.0)
    out = b"".join(emu.sentences(fix))
    assert b"HDT," not in out and out.count(b"\xb5\x62\x01\x3c") == 1
    fixes, p = _parse(out)
    assert fixes[0].heading_rad == pytest.approx(0.7, abs=1e-6)
    # no heading simulated: nothing heading-like at all
    out = b"".join(emu.sentences(SimFix(36000.1, 48.0, 11.0, 500.0, speed_mps=0.0)))
    assert b"\xb5\x62\x01\x3c" not in out and b"HDT," not in out
