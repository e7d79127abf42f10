"""Hostile bytes on the GNSS port (issue 11, findings 3, 6 and 9): linear framing,
bounded work per tick, plausibility checks on every fix, Unicore's H sentences, the
estimator's gate on non-finite fixes, and ``probe gnss`` argument checks."""

import io
import math
import os
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pynmeagps import NMEAMessage, NMEAReader
from pyrtcm import calc_crc24q
from pyubx2 import UBXReader

from tmrctl.firmware.cli import probe_gnss
from tmrctl.firmware.control.estimator import PoseEstimator
from tmrctl.firmware.devices.base import Health
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.gnss.receiver import (
    CHECK_CREDIT_MAX,
    CHECK_CREDIT_PER_BYTE,
    COUNTER_NAMES,
    IMPLAUSIBLE_REASONS,
    TIME_RESET_EPOCHS,
    GnssReceiver,
    NmeaParser,
    UbxFrame,
    crc24q,
    parse_stream,
)
from tmrctl.hil.peers.gnss.nmea import (
    FAKE_RTCM_1005,
    FAKE_RTCM_MSM7,
    FAKE_UBX_PVT,
    FAKE_UBX_RAWX,
    SimFix,
    epoch_sentences,
    gga,
    nmea_sentence,
    ubx_frame,
)
from tmrctl.hil.peers.gnss.pty import PtyGnss

ORIGIN = (48.137154, 11.576124, 520.0)
LTP = LocalTangentPlane(*ORIGIN)
FAKE_PVT, FAKE_RAWX, FAKE_RTCM = FAKE_UBX_PVT, FAKE_UBX_RAWX, FAKE_RTCM_MSM7


def sim_fix(t, east=0.0, north=0.0, **kw):
    lat, lon, h = LTP.to_geodetic(east, north, 0.0)
    return SimFix(t_utc=t, lat_deg=lat, lon_deg=lon, height=h, **kw)


def one_epoch(t=36000.0, east=1.0, north=2.0, **kw):
    return b"".join(epoch_sentences(sim_fix(t, east, north, **kw)))


def rtcm_frame(msg_type: int, body_len: int) -> bytes:
    payload = bytes(((msg_type >> 4) & 0xFF, (msg_type & 0x0F) << 4)) + bytes(body_len)
    head = bytes((0xD3, len(payload) >> 8, len(payload) & 0xFF)) + payload
    return head + crc24q(head).to_bytes(3, "big")


def assert_linear(parser: NmeaParser, n_bytes: int) -> None:
    """The framer's work: each byte scanned once, checksums within the credit."""
    assert parser.bytes_scanned <= n_bytes
    assert parser.check_bytes <= CHECK_CREDIT_PER_BYTE * n_bytes + CHECK_CREDIT_MAX


# ------------------------------------------------------------------- framing
@pytest.mark.parametrize("header", [FAKE_PVT, FAKE_RAWX, FAKE_RTCM, FAKE_RTCM_1005])
def test_fake_long_headers_cost_linear_work_and_hide_no_sentence(header):
    """Junk headers claiming long frames, with valid epochs between them."""
    reps = 4000
    junk = header * reps
    epochs = [one_epoch(36000.0 + k, k, -k) for k in range(20)]
    stream = b"".join(junk[: len(junk) // 20] + e for e in epochs) + junk[:600]
    fixes, p = parse_stream(stream, ORIGIN)
    assert [f.t_utc for f in fixes] == [36000.0 + k for k in range(20)]
    assert (fixes[-1].east, fixes[-1].north) == pytest.approx((19.0, -19.0), abs=1e-3)
    assert p.counts["sentences_ok"] == 20
    assert_linear(p, len(stream))
    if header in (FAKE_PVT, FAKE_RTCM_1005):  # fixed sizes: refused on the header alone
        assert p.check_bytes == 0
    else:
        assert p.check_bytes > 0


@pytest.mark.parametrize("header", [FAKE_RAWX, FAKE_RTCM])
def test_sentences_behind_a_waiting_header_are_not_held_back(header):
    """A fake header claiming 4 kB (1 kB RTCM): the epoch after it is published at once,
    not when the claimed length has arrived, and counted once when the scan gets there."""
    p = NmeaParser(ORIGIN)
    epoch = one_epoch(36000.0, 3.0, 4.0, speed_mps=0.5, course_rad=0.0, std_east=0.01,
                      std_north=0.01, heading_rad=0.0)
    for k in range(0, len(header + epoch), 16):  # as ticks deliver it
        p.feed((header + epoch)[k : k + 16])
    assert p.seq == 1 and p.latest.heading_rad == pytest.approx(0.0, abs=1e-9)
    assert (p.latest.east, p.latest.north) == pytest.approx((3.0, 4.0), abs=1e-3)
    assert p.counts["sentences_ok"] == 5
    p.feed(bytes(5000) + one_epoch(36000.1, 5.0, 6.0))
    p.flush()
    assert p.counts["sentences_ok"] == 6 and p.seq == 2  # nothing counted twice
    assert p.latest.east == pytest.approx(5.0, abs=1e-3)


def test_pyubx2_loses_the_sentences_inside_a_fake_frame():
    """Why the framer is ours: UBXReader drops the whole claimed length."""
    from pyubx2 import NMEA_PROTOCOL, RTCM3_PROTOCOL, UBX_PROTOCOL

    g = gga(36000.0, 48.0, 11.0, 500.0)
    data = FAKE_PVT + g * 50 + FAKE_RAWX + g * 50
    r = UBXReader(io.BytesIO(data), protfilter=NMEA_PROTOCOL | UBX_PROTOCOL | RTCM3_PROTOCOL,
                  quitonerror=0)
    theirs = sum(1 for _, msg in r if getattr(msg, "msgID", "") == "GGA")
    _, p = parse_stream(data)
    assert p.counts["sentences_ok"] == 100
    assert theirs < 10


def test_ubx_and_rtcm_frames_go_to_the_hooks():
    ack = ubx_frame(0x05, 0x01, bytes((0x06, 0x8A)))  # ACK-ACK of CFG-VALSET
    nak = ubx_frame(0x05, 0x00, bytes((0x06, 0x8A)))
    rtcm = rtcm_frame(1005, 17)
    assert calc_crc24q(rtcm) == 0  # pyrtcm agrees with our CRC-24Q
    ubx: list[UbxFrame] = []
    rtcm_seen: list[bytes] = []
    p = NmeaParser(ORIGIN, on_ubx=ubx.append, on_rtcm=rtcm_seen.append)
    stream = ack + one_epoch() + rtcm + FAKE_PVT + nak
    for k in range(0, len(stream), 7):  # chunked as a port delivers it
        p.feed(stream[k : k + 7])
    assert [(f.msg_class, f.msg_id, f.payload) for f in ubx] == [
        (0x05, 0x01, b"\x06\x8a"), (0x05, 0x00, b"\x06\x8a")]
    assert UBXReader.parse(ubx[0].raw).identity == "ACK-ACK"
    assert UBXReader.parse(ubx[1].raw).identity == "ACK-NAK"
    assert rtcm_seen == [rtcm]
    assert p.counts["ubx"] == 2 and p.counts["rtcm"] == 1 and p.counts["fixes"] == 1
    # a consumer that raises does not stop the stream
    p2 = NmeaParser(ORIGIN, on_ubx=lambda f: 1 / 0)
    p2.feed(ack + one_epoch())
    assert p2.counts["hook_errors"] == 1 and p2.counts["fixes"] == 1


def test_a_valid_frame_is_refused_only_while_the_credit_is_spent():
    long_frame = ubx_frame(0x02, 0x15, bytes(4000))
    p = NmeaParser(ORIGIN)
    p.feed(long_frame * 3)
    assert p.counts["ubx"] == 3  # normal traffic never meets the budget
    flood = FAKE_RAWX * 6000
    p.feed(flood + long_frame)
    assert p.counts["over_budget"] > 0
    assert_linear(p, 3 * len(long_frame) + len(flood) + len(long_frame))


# ------------------------------------------------------------------ per tick
def test_a_tick_reads_at_most_max_bytes_and_carries_partial_frames_over():
    with PtyGnss() as peer:
        frames: list[UbxFrame] = []
        rx = GnssReceiver(peer.port, origin=ORIGIN, max_bytes_per_tick=64,
                          on_ubx=frames.append)
        rx.configure()
        rx.activate()
        try:
            sat = ubx_frame(0x01, 0x35, bytes(range(256)) + bytes(44))  # NAV-SAT, 308 B
            data = FAKE_PVT * 200 + sat + one_epoch(36000.0, heading_rad=0.0)
            assert peer.send_bytes(data) == len(data)
            reads = []
            deadline = time.monotonic() + 5.0
            while rx.counters["bytes_read"] < len(data):
                assert time.monotonic() < deadline, rx.counters
                before = rx.counters["bytes_read"]
                rx.read(time.monotonic())
                reads.append(rx.counters["bytes_read"] - before)
            assert max(reads) <= 64
            assert sum(r == 64 for r in reads) >= len(data) // 64 - 2
            assert rx.latest is not None and rx.latest.t_utc == 36000.0
            assert (rx.latest.east, rx.latest.north) == pytest.approx((1.0, 2.0), abs=1e-3)
            assert rx.health is Health.OK
            assert [f.raw for f in frames] == [sat]  # carried over five ticks, intact
        finally:
            rx.cleanup()


# -------------------------------------------------------------- plausibility
def sentence(body: str) -> bytes:
    return nmea_sentence(body.split(",", 1)[0], body.split(",")[1:])


GOOD_GGA = "GNGGA,100000.00,4808.2292400,N,01134.5674400,E,4,24,0.5,471.5,M,48.5,M,1.0,0000"
IMPLAUSIBLE = {
    "bad_lat": "GNGGA,100000.00,9100.0000000,N,01134.5674400,E,4,24,0.5,471.5,M,48.5,M,,",
    "bad_lon": "GNGGA,100000.00,4808.2292400,N,99900.0000000,E,4,24,0.5,471.5,M,48.5,M,,",
    "bad_hdop": "GNGGA,100000.00,4808.2292400,N,01134.5674400,E,4,24,-5,471.5,M,48.5,M,,",
    "bad_alt": "GNGGA,100000.00,4808.2292400,N,01134.5674400,E,4,24,0.5,nan,M,48.5,M,,",
    "bad_speed": "GNRMC,100000.00,A,4808.2292400,N,01134.5674400,E,1e308,45.0,010624,,,R,V",
    "bad_course": "GNVTG,nan,T,,M,1.0,N,1.852,K,R",
    "bad_heading": "GNHDT,nan,T",
    "bad_std": "GNGST,100000.00,0.01,0.01,0.01,0,nan,0.01,0.02",
}


@pytest.mark.parametrize("reason", sorted(IMPLAUSIBLE))
def test_each_implausible_value_is_refused_and_counted_by_name(reason):
    bad = sentence(IMPLAUSIBLE[reason])
    fixes, p = parse_stream(sentence(GOOD_GGA) + bad, ORIGIN)
    assert p.counts[reason] == 1 and p.counts["implausible"] == 1
    assert p.counts["sentences_ok"] == 1 and p.counts["parse_errors"] == 0
    assert len(fixes) == 1
    for value in fixes[0]:
        assert not isinstance(value, float) or math.isfinite(value)


def test_geoid_separation_nan_and_lon_999_with_infinite_speed():
    for body, reason in (
        ("GNGGA,100000.00,4808.2292400,N,01134.5674400,E,4,24,0.5,471.5,M,nan,M,,", "bad_alt"),
        ("GNVTG,45.0,T,,M,inf,N,inf,K,R", "bad_speed"),
        ("GNRMC,100000.00,A,4808.2292400,N,01134.5674400,E,-1.0,45.0,010624,,,R,V",
         "bad_speed"),
    ):
        _, p = parse_stream(sentence(body), ORIGIN)
        assert p.counts[reason] == 1, body
        assert p.latest is None or math.isfinite(p.latest.up)


def test_max_speed_is_the_limit():
    fast = sentence("GNRMC,100000.00,A,4808.2292400,N,01134.5674400,E,9.0,45.0,010624,,,R,V")
    _, p = parse_stream(fast + sentence(GOOD_GGA))  # 9 kn = 4.6 m/s
    assert p.counts["bad_speed"] == 0 and p.latest.speed_mps == pytest.approx(4.63, abs=0.01)
    p = NmeaParser(None, max_speed=4.0)
    p.feed(fast + sentence(GOOD_GGA))
    assert p.counts["bad_speed"] == 1 and p.latest.speed_mps is None


def test_time_running_backwards_is_dropped_then_a_new_time_base_is_taken():
    p = NmeaParser(ORIGIN)
    p.feed(one_epoch(36000.0, 1.0, 1.0) + one_epoch(36000.1, 2.0, 2.0))
    assert p.counts["fixes"] == 2
    p.feed(one_epoch(35999.0, 9.0, 9.0))  # an old epoch replayed
    assert p.counts["time_backwards"] == 1 and p.counts["fixes"] == 2
    assert p.latest.east == pytest.approx(2.0, abs=1e-3)
    p.feed(one_epoch(36000.2, 3.0, 3.0))
    assert p.counts["fixes"] == 3
    # across midnight is forward
    midnight = NmeaParser(ORIGIN)
    midnight.feed(one_epoch(86399.9, 4.0, 4.0) + one_epoch(0.0, 5.0, 5.0))
    assert midnight.counts["fixes"] == 2 and midnight.counts["time_backwards"] == 0
    # a receiver restarted with an earlier clock: refused, then taken as a new time base
    for k in range(TIME_RESET_EPOCHS):
        p.feed(one_epoch(30000.0 + 0.1 * k, 6.0, 6.0))
    assert p.counts["time_reset"] == 1
    assert p.counts["time_backwards"] == TIME_RESET_EPOCHS  # 1 before + 9 now
    assert p.latest.east == pytest.approx(6.0, abs=1e-3)


def test_receiver_counters_name_every_reason():
    rx = GnssReceiver("/dev/ttyACM0", origin=ORIGIN)
    c = rx.counters
    for name in (*IMPLAUSIBLE_REASONS, "implausible", "time_reset", "rtcm", "over_budget"):
        assert name in c and name in COUNTER_NAMES


def test_estimator_gate_refuses_non_finite_fixes():
    est = PoseEstimator(0.1, 0.5, 0.6)
    nan = math.nan
    assert est.correct_gnss(0.0, 1.0, 2.0)
    assert (est.x, est.y) == (1.0, 2.0)
    for _ in range(100):  # never a re-initialisation from NaN
        assert not est.correct_gnss(0.0, nan, 2.0)
        assert not est.correct_gnss(0.0, 1.0, 2.0, v_e=nan, v_n=0.0)
        assert not est.correct_gnss(0.0, 1.0, 2.0, heading=math.inf)
    assert (est.x, est.y) == (1.0, 2.0) and math.isfinite(est.phi)
    assert est.rejected == 300 and est.rejected_in_row == 1
    assert est.correct_gnss(0.0, 1.0, 2.0) and est.rejected_in_row == 0


# ------------------------------------------------------------------ Unicore
def unicore(address: str, **fields) -> bytes:
    """A Unicore H sentence built with pynmeagps to the documented GGA/RMC/... layout
    (the N4 reference's GGAH, RMCH... carry the fields of GGA, RMC...), with the
    receiver's 8-decimal minutes."""
    base = address[2:5]
    msg = NMEAMessage(address[:2], base, 0, hpnmeamode=True, **fields)
    raw = msg.serialize().decode().strip()
    body = raw[1 : raw.rindex("*")]
    body = address + body[5:]
    if base in ("GGA", "RMC"):  # 8 decimals of minutes as the UM98x sends them
        parts = body.split(",")
        i = 2 if base == "GGA" else 3
        lat, lon = fields["lat"], fields["lon"]
        parts[i] = f"{int(abs(lat)):02d}{(abs(lat) % 1) * 60:011.8f}"
        parts[i + 2] = f"{int(abs(lon)):03d}{(abs(lon) % 1) * 60:011.8f}"
        body = ",".join(parts)
    return nmea_sentence(body.split(",", 1)[0], body.split(",")[1:])


def test_unicore_high_precision_sentences_give_fixes_with_their_digits():
    import datetime

    lat, lon = 48.13715412345, 11.57612487654  # 1e-10 deg = 11 um
    t = datetime.time(10, 0, 0)
    stream = b"".join([
        unicore("GNRMCH", time=t, status="A", lat=lat, lon=lon, spd=1.0, cog=90.0,
                date=datetime.date(2024, 6, 1), posMode="R"),
        unicore("GNVTGH", cogt=90.0, cogtUnit="T", cogm="", cogmUnit="M", sogn=1.0,
                sognUnit="N", sogk=1.852, sogkUnit="K", posMode="R"),
        unicore("GNGGAH", time=t, lat=lat, lon=lon, quality=4, numSV=30, HDOP=0.6,
                alt=471.5, altUnit="M", sep=48.5, sepUnit="M", diffAge=1.0, diffStation="0"),
        unicore("GNGSTH", time=t, rangeRms=0.01, stdMajor=0.01, stdMinor=0.008, orient=0.0,
                stdLat=0.008, stdLong=0.01, stdAlt=0.02),
        unicore("GNHDTH", headingT=45.0, headingTu="T"),
    ])
    fixes, p = parse_stream(stream, ORIGIN)
    assert p.counts["sentences_ok"] == 5 and p.counts["parse_errors"] == 0, p.counts
    (fix,) = fixes
    assert fix.lat_deg == pytest.approx(lat, abs=2e-10)
    assert fix.lon_deg == pytest.approx(lon, abs=2e-10)
    assert fix.speed_mps == pytest.approx(0.5144, abs=1e-3)
    assert fix.course_rad == pytest.approx(0.0, abs=1e-9)  # 90 deg true = east
    assert fix.heading_rad == pytest.approx(math.pi / 4, abs=1e-9)
    assert fix.std_east == 0.01 and fix.std_north == 0.008
    # the same stream once plain GGA... are there (a UM982: H = its heading antenna)
    plain = one_epoch(36000.0, 1.0, 2.0, speed_mps=0.5, course_rad=0.0, std_east=0.01,
                      std_north=0.01, heading_rad=0.0)
    fixes, p = parse_stream(plain + stream, ORIGIN)
    assert p.counts["ignored"] == 5 and p.types["GGAH"] == 1
    assert len(fixes) == 1 and fixes[-1].east == pytest.approx(1.0, abs=1e-3)


# ------------------------------------------------------------------ property based
junk_bytes = st.binary(max_size=600) | st.lists(
    st.sampled_from([FAKE_PVT, FAKE_RAWX, FAKE_RTCM, FAKE_RTCM_1005, b"$", b"$GNGGA,",
                     b"\r\n", b"*", b"\xb5", b"\xb5b", b"\xd3", b",", b"nan", b"9999",
                     b"\x00"]),
    max_size=120).map(b"".join)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(junk=junk_bytes, cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_arbitrary_bytes_never_raise_never_give_a_non_finite_fix(junk, cuts):
    p = NmeaParser(ORIGIN)
    bounds = sorted({0, len(junk), *(c % (len(junk) + 1) for c in cuts)})
    for a, b in zip(bounds, bounds[1:], strict=False):
        p.feed(junk[a:b])
    p.flush()
    assert_linear(p, len(junk))
    _, whole = parse_stream(junk, ORIGIN)  # the chunking changes nothing that is used
    assert (p.seq, p.latest, p.counts["sentences_ok"]) == (
        whole.seq, whole.latest, whole.counts["sentences_ok"])
    if p.latest is not None:
        for value in p.latest:
            assert not isinstance(value, float) or math.isfinite(value)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(before=junk_bytes, after=junk_bytes, east=st.floats(-500, 500), north=st.floats(-500, 500))
def test_a_valid_epoch_in_junk_is_found(before, after, east, north):
    epoch = one_epoch(36000.0, east, north)
    fixes, p = parse_stream(before + epoch + after, ORIGIN)
    assert any(f.t_utc == 36000.0 and f.east == pytest.approx(east, abs=1e-3)
               and f.north == pytest.approx(north, abs=1e-3) for f in fixes), p.counts
    assert_linear(p, len(before) + len(epoch) + len(after))


@settings(max_examples=60, deadline=None)
@given(fields=st.lists(st.sampled_from(["", "nan", "inf", "-inf", "1e308", "-5", "91", "999",
                                        "4807.038", "N", "E", "4", "x", "0"]),
                       min_size=14, max_size=14),
       kind=st.sampled_from(["GNGGA", "GNRMC", "GNVTG", "GNGST", "GNHDT", "GNGGAH"]))
def test_sentences_with_any_field_values_never_give_a_non_finite_fix(fields, kind):
    data = nmea_sentence(kind, fields) + nmea_sentence("GNGGA", fields)
    fixes, p = parse_stream(data, ORIGIN)
    for fix in fixes:
        for value in fix:
            assert not isinstance(value, float) or math.isfinite(value)
        assert -90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0
        assert fix.hdop is None or fix.hdop >= 0.0


@pytest.mark.parametrize("length", [1, 60, 122, 123, 700, 1000])
def test_long_and_short_lines_have_the_nmea_checksum(length):
    body = "GNTXT," + "".join(chr(0x20 + (k * 7) % 90) for k in range(length))
    body = body.replace("$", "#").replace("*", "+")
    good = nmea_sentence(body.split(",", 1)[0], body.split(",")[1:])
    _, p = parse_stream(good)
    assert p.counts["ignored"] == 1 and p.counts["bad_checksum"] == 0
    bad = good[:-4] + b"%02X\r\n" % (int(good[-4:-2], 16) ^ 1)
    _, p = parse_stream(bad)
    assert p.counts["bad_checksum"] == 1


def test_pynmeagps_reads_what_nmea_sentence_writes():
    """The property tests' sentences are real NMEA (a check of the test's own tool)."""
    msg = NMEAReader.parse(sentence(GOOD_GGA))
    assert msg.msgID == "GGA" and msg.quality == 4


# ------------------------------------------------------------------ probe
@pytest.mark.parametrize("argv, needle", [
    (["--port", "/dev/null", "--duration", "nan"], "--duration"),
    (["--port", "/dev/null", "--duration", "-1"], "--duration"),
    (["--port", "/dev/null", "--duration", "inf"], "--duration"),
    (["--port", "/dev/null", "--baud", "999999999"], "--baud"),
    (["--port", "/dev/null", "--baud", "-9600"], "--baud"),
])
def test_probe_refuses_bad_duration_and_baud(argv, needle, capsys):
    assert probe_gnss.main(argv) == 2
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err


def test_probe_reports_implausible_values_by_reason(tmp_path, capsys):
    path = tmp_path / "bad.log"
    path.write_bytes(sentence(GOOD_GGA) + sentence(IMPLAUSIBLE["bad_lat"])
                     + sentence(IMPLAUSIBLE["bad_hdop"]))
    assert probe_gnss.main(["--replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "implausible: total=2 bad_lat=1 bad_hdop=1" in out and "fixes=1" in out


def test_probe_replays_the_issue_junk(tmp_path, capsys):
    """1.2 MB of b5 62 01 07 00 10 (issue 11: did not finish in 120 s), then a fix."""
    path = tmp_path / "junk.log"
    path.write_bytes(FAKE_PVT * 200_000 + one_epoch(36000.0) + FAKE_RAWX * 1000)
    assert probe_gnss.main(["--replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "fixes=1" in out and "garbage=" in out
    assert os.path.getsize(path) > 1_200_000


# ------------------------------------------------------------------ a late heading
def test_a_heading_after_its_epochs_gga_reaches_the_estimator():
    """On a serial line an epoch arrives over several ticks: the fix is published at its
    GGA, its HDT comes later. The reader flags the late heading once, and the estimator
    takes a fix time it has seen as a heading-only update (its position is in already)."""
    parts = epoch_sentences(sim_fix(36000.0, 1.0, 2.0, heading_rad=0.5))
    hdt = [p for p in parts if p[3:6] == b"HDT"]
    assert len(hdt) == 1
    rest = b"".join(p for p in parts if p[3:6] != b"HDT")
    with PtyGnss() as peer:
        rx = GnssReceiver(peer.port, origin=ORIGIN)
        rx.configure()
        rx.activate()
        try:
            peer.send_bytes(rest)
            deadline = time.monotonic() + 5.0
            while not rx.new_fix:
                assert time.monotonic() < deadline
                rx.read(time.monotonic())
            assert rx.latest.heading_rad is None and not rx.new_heading
            peer.send_bytes(hdt[0])
            seen = []
            while not seen or not seen[-1]:
                assert time.monotonic() < deadline
                rx.read(time.monotonic())
                seen.append(rx.new_heading)
            assert rx.latest.heading_rad == pytest.approx(0.5, abs=1e-3)  # HDT's digits
            rx.read(time.monotonic())
            assert not rx.new_heading and not rx.new_fix  # flagged once
        finally:
            rx.cleanup()
    est = PoseEstimator(0.1, 0.5, 0.6)
    est.reset(0.0, 0.0, 0.0, heading_known=False)
    for k in range(20):
        est.propagate(k * 0.01, 0.01, 0.0, 0.0, 0.0)
    assert est.correct_gnss(0.1, 1.0, 2.0)  # the epoch at its GGA: no heading yet
    x, y = est.x, est.y
    assert not est.heading_known
    assert est.correct_gnss(0.1, 1.0, 2.0, heading=0.5)  # the same epoch, its heading
    assert est.heading_known and est.phi == pytest.approx(0.5, abs=1e-9)
    assert (est.x, est.y) == (x, y) and est.fixes == 1  # position not applied twice


def test_a_first_heading_equal_to_the_estimate_makes_it_known():
    est = PoseEstimator(0.1, 0.5, 0.6)
    est.reset(0.0, 0.0, 0.0, heading_known=False)
    assert est.correct_gnss(0.0, 0.0, 0.0, heading=0.0)
    assert est.heading_known
