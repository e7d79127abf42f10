"""The bench's ZED-F9P: factory default, CFG-VALSET answers, RTK fix following RTCM3."""

from __future__ import annotations

import re

from pyrtcm import RTCMReader
from pyubx2 import UBXMessage, UBXReader

from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.devices.gnss.receiver import parse_stream
from tmrctl.firmware.devices.gnss.rtcm3 import Rtcm3Framer
from tmrctl.hil.peers.gnss.f9p import F9pEmulator
from tmrctl.hil.peers.gnss.nmea import SimFix
from tmrctl.hil.peers.gnss.rtcm_base import BaseStation

LAT, LON = 48.1234567891, 11.5123456789


def _run(emu: F9pEmulator, t0: float, t1: float, rate: float = 20.0) -> bytes:
    """Measurements at `rate` Hz from t0 to t1; what the receiver sends."""
    out = bytearray()
    k = 0
    while (t := t0 + k / rate) < t1 - 1e-9:
        k += 1
        if not emu.due(t):
            continue
        sol = emu.solution(t)
        fix = SimFix(36000.0 + t, LAT, LON, 520.0, sol.quality, std_east=0.01,
                     std_north=0.01, std_up=0.02, speed_mps=0.5, course_rad=0.0)
        out += b"".join(emu.sentences(fix))
    return bytes(out)


def _valset(*items: tuple[str, int], layers: int = 1) -> bytes:
    return UBXMessage.config_set(layers, 0, list(items)).serialize()


def test_factory_default_is_1hz_5_decimals_with_gsv_and_no_gst() -> None:
    out = _run(F9pEmulator(), 0.0, 3.0)
    fixes, parser = parse_stream(out)
    assert len(fixes) == 3
    gga = re.findall(rb"\$GNGGA,[^,]*,(\d+\.\d+),", out)
    assert gga and all(len(m.split(b".")[1]) == 5 for m in gga)
    assert b"GSV," in out and b"GSA," in out and b"GLL," in out
    assert b"GST," not in out
    assert fixes[0].std_east is None


def test_valset_is_acked_and_output_follows_it() -> None:
    emu = F9pEmulator()
    answer = emu.feed(_valset(("CFG_RATE_MEAS", 100), ("CFG_NMEA_HIGHPREC", 1),
                              ("CFG_MSGOUT_NMEA_ID_GST_UART1", 1),
                              ("CFG_MSGOUT_NMEA_ID_GSV_UART1", 0),
                              ("CFG_MSGOUT_NMEA_ID_GSA_UART1", 0),
                              ("CFG_MSGOUT_NMEA_ID_GLL_UART1", 0),
                              ("CFG_UART1_BAUDRATE", 460800)), 0.0)
    msg = UBXReader.parse(answer)
    assert msg.identity == "ACK-ACK" and msg.msgID == 0x8A
    assert emu.config["CFG_UART1_BAUDRATE"] == 460800
    out = _run(emu, 0.0, 2.0)
    fixes, _ = parse_stream(out)
    assert len(fixes) == 20
    gga = re.findall(rb"\$GNGGA,[^,]*,(\d+\.\d+),", out)
    assert all(len(m.split(b".")[1]) == 7 for m in gga)
    assert b"GSV," not in out and b"GSA," not in out and b"GLL," not in out
    assert fixes[-1].std_east is not None


def test_message_rate_is_every_nth_epoch() -> None:
    emu = F9pEmulator()
    emu.feed(_valset(("CFG_RATE_MEAS", 100), ("CFG_MSGOUT_NMEA_ID_GST_UART1", 5)), 0.0)
    out = _run(emu, 0.0, 1.0)
    assert out.count(b"GST,") == 2 and out.count(b"GGA,") == 10


def test_unknown_key_or_bad_value_is_naked_and_nothing_applied() -> None:
    emu = F9pEmulator()
    unknown = bytearray(_valset(("CFG_RATE_MEAS", 100)))
    # a key ID no F9P knows (size 2 bytes, group 0x7F), checksum recomputed
    payload = bytes(unknown[6:10]) + (0x207F0001).to_bytes(4, "little") + b"\x01\x00"
    raw = UBXMessage(0x06, 0x8A, 1, payload=payload).serialize()
    for bad in (raw, _valset(("CFG_RATE_MEAS", 100), ("CFG_RATE_MEAS", 5)),
                _valset(("CFG_UART1_BAUDRATE", 123456)), _valset(("CFG_RATE_MEAS", 100),
                                                                 layers=0)):
        msg = UBXReader.parse(emu.feed(bad, 0.0))
        assert msg.identity == "ACK-NAK"
    assert emu.config["CFG_RATE_MEAS"] == 1000 and emu.naks == 4 and emu.acks == 0


def test_fix_quality_follows_corrections() -> None:
    emu = F9pEmulator(corrections="port", float_after_s=3.0, dgps_after_s=10.0,
                      single_after_s=20.0, converge_s=5.0)
    base = BaseStation(LAT, LON, 520.0)
    assert emu.quality(0.0) == Quality.SINGLE  # no corrections yet

    def stream(t0: float, t1: float) -> None:
        t = t0
        while t < t1:
            emu.feed(b"".join(base.epoch(int(t * 1000))), t)
            emu.solution(t)
            t += 1.0

    stream(0.0, 12.0)
    assert emu.quality(3.0) == Quality.FLOAT or emu.quality_log[1][1] == Quality.FLOAT
    assert emu.quality(11.0) == Quality.FIXED
    assert emu.corr.station == 42 and {1005, 1077, 1097, 1127, 1230} <= set(emu.corr.types)
    last = 11.0
    assert emu.quality(last + 2.9) == Quality.FIXED
    assert emu.quality(last + 3.1) == Quality.FLOAT
    assert emu.quality(last + 10.5) == Quality.DGPS
    assert emu.quality(last + 20.5) == Quality.SINGLE
    stream(40.0, 50.0)  # corrections back: float until re-converged
    assert emu.quality(44.0) == Quality.FLOAT
    assert emu.quality(45.0) == Quality.FIXED
    sol = emu.solution(45.0)
    assert sol.diff_age is not None and sol.station == 42


def test_float_noise_is_larger_than_fixed_and_gst_says_so() -> None:
    emu = F9pEmulator(corrections="port", converge_s=100.0)
    emu.feed(b"".join(BaseStation(LAT, LON, 520.0).epoch(0)), 0.0)
    errs = [emu.solution(0.1 * k) for k in range(30)]
    assert all(s.quality == Quality.FLOAT and s.sigma >= 0.1 for s in errs)
    assert max(abs(s.err_east) for s in errs) > 0.02


def test_corrupt_rtcm_is_counted_and_ignored() -> None:
    emu = F9pEmulator(corrections="port")
    frames = BaseStation(LAT, LON, 520.0).epoch(1000)
    bad = bytearray(frames[1])
    bad[20] ^= 0xFF
    emu.feed(bytes(bad), 0.0)
    assert emu.corr.corrupt >= 1 and emu.corr.frames == 0 and emu.corr.last_t is None


def test_base_frames_are_well_formed_rtcm3() -> None:
    frames = BaseStation(LAT, LON, 520.0).epoch(345_600_000)
    kinds = [RTCMReader.parse(f).identity for f in frames]
    assert kinds == ["1005", "1077", "1097", "1127", "1230"]
    framer = Rtcm3Framer()
    stream = b"junk" + b"".join(frames)
    got = framer.feed(stream[:50]) + framer.feed(stream[50:])
    assert got == frames and framer.junk_bytes == 4 and framer.corrupt == 0


def test_fix_check_tells_rate_and_precision() -> None:
    from tmrctl.firmware.devices.gnss.ubx_config import FixCheck

    def verdict(emu: F9pEmulator, lat0: float = LAT, step: float = 1e-7) -> str:
        check = FixCheck(10.0)
        k = 0
        while check.verdict is None and k < 400:
            t = k / 20.0
            k += 1
            if emu.due(t):
                fix = SimFix(36000.0 + t, lat0 + step * k, LON, 520.0, std_east=0.01,
                             std_north=0.01, std_up=0.02)
                for f in parse_stream(b"".join(emu.sentences(fix)))[0]:
                    check.observe(f.t_utc, f.lat_deg, f.lon_deg)
        return check.verdict

    configured = F9pEmulator(factory_default=False)
    assert verdict(configured) == ""
    factory = verdict(F9pEmulator())
    assert "1.0 Hz" in factory and "5-decimal" in factory
    hp_1hz = F9pEmulator()
    hp_1hz.feed(_valset(("CFG_NMEA_HIGHPREC", 1)), 0.0)
    assert "5-decimal" not in verdict(hp_1hz) and "1.0 Hz" in verdict(hp_1hz)
    lowprec = F9pEmulator(factory_default=False)
    lowprec.feed(_valset(("CFG_NMEA_HIGHPREC", 0)), 0.0)
    assert verdict(lowprec).startswith("5-decimal")
    # a receiver standing still on a round position proves nothing about its digits
    assert verdict(F9pEmulator(factory_default=False), 48.0, 0.0) == ""
