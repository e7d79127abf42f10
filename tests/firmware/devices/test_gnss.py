"""GnssReceiver against a real pty peer, the NMEA parser, and the probe on real captures."""

import math
import os
import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tmrctl.firmware.cli import probe_gnss
from tmrctl.firmware.devices.base import DeviceError, Health, create
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.devices.gnss.receiver import GnssReceiver, NmeaParser, parse_stream
from tmrctl.hil.peers.gnss.nmea import (
    SimFix,
    corrupt_checksum,
    epoch_sentences,
    garbage,
    gga,
    nmea_sentence,
    startup_sentences,
    truncate,
    ubx_frame,
)
from tmrctl.hil.peers.gnss.pty import PtyGnss

ORIGIN = (48.137154, 11.576124, 520.0)
LTP = LocalTangentPlane(*ORIGIN)
# captures from real receivers: shared/ lies beside the checkout (CI copies it there)
TESTDATA = next((p for p in (Path(__file__).resolve().parents[4] / "shared/testdata/gnss",
                             Path("/work/shared/testdata/gnss")) if p.is_dir()),
                Path(__file__).resolve().parents[4] / "shared/testdata/gnss")


def sim_fix(t, east=0.0, north=0.0, up=0.0, **kw):
    lat, lon, h = LTP.to_geodetic(east, north, up)
    return SimFix(t_utc=t, lat_deg=lat, lon_deg=lon, height=h, **kw)


@pytest.fixture
def peer():
    with PtyGnss() as p:
        yield p


@pytest.fixture
def receivers():
    made = []

    def make(port, **kw):
        kw.setdefault("origin", ORIGIN)
        rx = GnssReceiver(port, **kw)
        rx.configure()
        rx.activate()
        made.append(rx)
        return rx

    yield make
    for rx in made:
        rx.cleanup()


def wait_for(rx, pred, timeout=2.0):
    """Poll read() like the loop does until pred(rx) holds; returns rx.latest."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rx.read(time.monotonic())
        if pred(rx):
            return rx.latest
        time.sleep(0.002)
    raise AssertionError(f"timed out; latest={rx.latest} health={rx.health!r}")


def epoch_done(t, heading=True):
    def pred(rx):
        f = rx.latest
        return f is not None and f.t_utc == t and (not heading or f.heading_rad is not None)

    return pred


# --------------------------------------------------------------------- round trip
def test_emitter_pty_receiver_round_trip_within_a_millimetre(peer, receivers):
    rx = receivers(peer.port, min_quality="fixed")
    points = [(0.0, 0.0, 0.0), (1000.0, -1000.0, 12.3), (-734.21, 412.9, -3.2), (5.5, 999.9, 0.0)]
    for k, (e, n, u) in enumerate(points):
        t = 36000.0 + 0.1 * k
        course = -2.5 + k
        sent = sim_fix(
            t,
            e,
            n,
            u,
            std_east=0.012,
            std_north=0.034,
            std_up=0.05,
            speed_mps=1.25,
            course_rad=course,
            heading_rad=0.7 - k,
        )
        before = time.monotonic()
        peer.send(sent)
        fix = wait_for(rx, epoch_done(t))
        assert (fix.east, fix.north, fix.up) == pytest.approx((e, n, u), abs=1e-3)
        assert fix.quality is Quality.FIXED and fix.num_sv == 24 and fix.hdop == 0.5
        assert (fix.std_east, fix.std_north, fix.std_up) == (0.012, 0.034, 0.05)
        assert fix.speed_mps == pytest.approx(1.25, abs=1e-3)
        assert fix.course_rad == pytest.approx(math.remainder(course, 2 * math.pi), abs=1e-3)
        assert fix.v_east == pytest.approx(1.25 * math.cos(course), abs=2e-3)
        assert fix.v_north == pytest.approx(1.25 * math.sin(course), abs=2e-3)
        assert fix.heading_rad == pytest.approx(math.remainder(0.7 - k, 2 * math.pi), abs=2e-4)
        assert before - 0.01 <= fix.t_arrival <= time.monotonic()
        assert rx.health is Health.OK and rx.usable
    assert rx.counters["fixes"] == len(points)
    assert rx.counters["sentences_ok"] == 5 * len(points)


@pytest.mark.parametrize(
    "compass_deg,yaw",
    [
        ("0.00", math.pi / 2),
        ("90.00", 0.0),
        ("180.00", -math.pi / 2),
        ("270.00", math.pi),
        ("315.50", math.radians(134.5)),
        ("359.99", math.radians(90.01)),
    ],
)
def test_hdt_heading_conversion(peer, receivers, compass_deg, yaw):
    rx = receivers(peer.port)
    peer.send(sim_fix(1000.0, quality=Quality.FLOAT))
    peer.send_lines([nmea_sentence("GPHDT", [compass_deg, "T"])])
    fix = wait_for(rx, epoch_done(1000.0))
    assert fix.heading_rad == pytest.approx(yaw, abs=1e-9)
    assert -math.pi < fix.heading_rad <= math.pi


# ------------------------------------------------------------------ quality gating
@pytest.mark.parametrize(
    "min_quality,quality,usable",
    [
        ("fixed", Quality.FIXED, True),
        ("fixed", Quality.FLOAT, False),
        ("float", Quality.FIXED, True),
        ("float", Quality.FLOAT, True),
        ("float", Quality.DGPS, False),
        ("float", Quality.SINGLE, False),
        ("single", Quality.SINGLE, True),
        ("single", Quality.DGPS, True),
    ],
)
def test_quality_gating(peer, receivers, min_quality, quality, usable):
    rx = receivers(peer.port, min_quality=min_quality)
    peer.send(sim_fix(500.0, 3.0, 4.0, quality=quality, heading_rad=0.0))
    fix = wait_for(rx, epoch_done(500.0))
    assert fix.quality is quality
    assert rx.usable is usable
    assert rx.health is (Health.OK if usable else Health.DEGRADED)


def test_no_fix_gga_is_empty_and_keeps_health_degraded(peer, receivers):
    rx = receivers(peer.port)
    peer.send_lines(startup_sentences())
    wait_for(rx, lambda r: r.counters["empty"] == 4)
    rx.read(time.monotonic())
    assert rx.latest is None and not rx.usable and rx.health is Health.DEGRADED


def test_health_stale_then_lost_without_new_data(peer, receivers):
    rx = receivers(peer.port, stale_timeout=0.5, lost_timeout=2.0)
    peer.send(sim_fix(10.0, heading_rad=1.0))
    fix = wait_for(rx, epoch_done(10.0))
    rx.read(fix.t_arrival + 0.4)
    assert rx.health is Health.OK and rx.usable
    rx.read(fix.t_arrival + 1.0)
    assert rx.health is Health.DEGRADED and not rx.usable
    rx.read(fix.t_arrival + 3.0)
    assert rx.health is Health.LOST and not rx.usable
    assert rx.latest is fix  # the last fix stays readable


def test_new_fix_only_once_per_epoch(peer, receivers):
    rx = receivers(peer.port)
    peer.send(sim_fix(20.0, heading_rad=1.0))
    wait_for(rx, epoch_done(20.0))
    seen = [rx.new_fix]
    for _ in range(5):
        rx.read(time.monotonic())
        seen.append(rx.new_fix)
    assert seen.count(True) <= 1 and seen[-5:] == [False] * 5


# ------------------------------------------------------------------ bad input
def test_faults_are_counted_and_good_fixes_keep_flowing(peer, receivers):
    rx = receivers(peer.port)
    n = 8
    for k in range(n):
        t = 2000.0 + k
        bad_gga = gga(t - 0.5, *LTP.to_geodetic(50.0, 50.0, 0.0))
        burst = b"".join(
            [
                garbage(40, seed=k),
                corrupt_checksum(bad_gga),
                nmea_sentence("GNXYZ", ["1", "2"]),  # unknown type
                nmea_sentence("GPGSV", ["1", "1", "00", "1"]),  # known, not used
                *startup_sentences(),  # 4 empty
                truncate(bad_gga, 25),  # no checksum
                b"$GNGGA,20",  # cut by the UBX frame that follows
                ubx_frame(0x01, 0x07, bytes(92)),
                *epoch_sentences(
                    sim_fix(
                        t,
                        k,
                        -k,
                        0.0,
                        std_east=0.01,
                        std_north=0.01,
                        speed_mps=0.5,
                        course_rad=0.0,
                        heading_rad=0.1,
                    )
                ),
            ]
        )
        peer.send_bytes(burst)
        fix = wait_for(rx, epoch_done(t))
        assert (fix.east, fix.north) == pytest.approx((k, -k), abs=1e-3)
        assert rx.health is Health.OK
    c = rx.counters
    assert c["fixes"] == n
    assert c["sentences_ok"] == 5 * n
    assert c["bad_checksum"] == n
    assert c["unknown"] == n
    assert c["ignored"] == n
    assert c["empty"] == 4 * n
    assert c["truncated"] == 2 * n
    assert c["ubx"] == n
    assert c["garbage"] == n and c["garbage_bytes"] == 40 * n
    assert c["parse_errors"] == 0
    assert rx.parser.types == {"XYZ": n, "GSV": n}


def test_parser_is_independent_of_chunking():
    stream = b"".join(
        [garbage(33, seed=1), ubx_frame(1, 0x35, bytes(176)), *startup_sentences()]
        + [
            s
            for k in range(3)
            for s in epoch_sentences(
                sim_fix(
                    100.0 + k,
                    k,
                    2 * k,
                    0.0,
                    std_east=0.02,
                    std_north=0.03,
                    speed_mps=1.0,
                    course_rad=1.0,
                    heading_rad=-1.0,
                )
            )
        ]
        + [
            corrupt_checksum(gga(7.0, 48.0, 11.0, 0.0)),
            b"$GNRMC,12",
            garbage(5, seed=2),
            b"\xb5b\x01",
        ]
    )
    whole, p_whole = parse_stream(stream, ORIGIN)
    p_bytes = NmeaParser(ORIGIN)
    for i in range(len(stream)):
        p_bytes.feed(stream[i : i + 1])
    p_bytes.flush()
    assert p_bytes.counts == p_whole.counts
    assert p_bytes.latest == whole[-1]
    assert [f.t_utc for f in whole] == [100.0, 101.0, 102.0]
    assert p_whole.counts["ubx"] == 1 and p_whole.counts["garbage"] == 2
    assert p_whole.counts["truncated"] == 2  # "$GNRMC,12" cut by garbage; partial UBX at end
    assert p_whole.counts["sentences_ok"] == 15 and p_whole.counts["bad_checksum"] == 1


def test_epoch_assembly_uses_only_same_epoch_data():
    a = sim_fix(300.0, 1.0, 2.0, 0.0, std_east=0.5, std_north=0.6, speed_mps=2.0, course_rad=0.3)
    b = sim_fix(301.0, 3.0, 4.0, 0.0)  # no RMC/VTG/GST of its own
    published = []
    parser = NmeaParser(ORIGIN, lambda f, new: published.append((f, new)))
    parser.feed(b"".join(epoch_sentences(a) + epoch_sentences(b)))
    fa = [f for f, new in published if f.t_utc == 300.0][-1]
    fb = [f for f, new in published if f.t_utc == 301.0][-1]
    assert fa.std_east == 0.5 and fa.speed_mps == pytest.approx(2.0, abs=1e-3)
    assert fb.std_east is None and fb.speed_mps is None and fb.heading_rad is None
    assert [new for _, new in published] == [True, False, True]  # GST refined epoch 300
    assert parser.seq == 2


# ------------------------------------------------------------------ link loss
def test_receiver_survives_pty_closing(receivers):
    peer = PtyGnss()
    rx = receivers(peer.port, reopen_backoff=(0.02, 0.1))
    peer.send(sim_fix(40.0, heading_rad=0.0))
    wait_for(rx, epoch_done(40.0))
    peer.close()
    wait_for(rx, lambda r: r.health is Health.LOST)
    for _ in range(50):
        rx.read(time.monotonic())  # must not raise
    assert rx.health is Health.LOST and rx.running
    wait_for(rx, lambda r: r.counters["reopen_attempts"] >= 2)
    assert rx.counters["port_lost"] == 1


def test_receiver_reopens_the_port_when_it_comes_back(tmp_path, receivers):
    link = tmp_path / "gnss0"
    first = PtyGnss()
    os.symlink(first.port, link)
    rx = receivers(str(link), reopen_backoff=(0.02, 0.1))
    first.send(sim_fix(50.0, heading_rad=0.0))
    wait_for(rx, epoch_done(50.0))
    first.close()
    wait_for(rx, lambda r: r.health is Health.LOST)
    with PtyGnss() as second:
        tmp = tmp_path / "gnss0.new"
        os.symlink(second.port, tmp)
        os.replace(tmp, link)
        # pyserial flushes the input on open: keep streaming like a real receiver.
        deadline = time.monotonic() + 3.0
        k = 0
        while rx.latest.t_utc == 50.0 or rx.latest.heading_rad is None:
            assert time.monotonic() < deadline, f"no fix after reopen: {rx.counters}"
            second.send(sim_fix(51.0 + k, 7.0, 8.0, 0.0, heading_rad=0.0))
            k += 1
            time.sleep(0.05)
            rx.read(time.monotonic())
        fix = rx.latest
        assert (fix.east, fix.north) == pytest.approx((7.0, 8.0), abs=1e-3)
        assert rx.health is Health.OK
        assert rx.counters["reopened"] >= 1


# ------------------------------------------------------------------ loop contract
def test_read_is_cheap_and_never_blocks(peer, receivers):
    rx = receivers(peer.port)
    stop = threading.Event()

    def stream():
        k = 0
        while not stop.is_set():
            peer.send(
                sim_fix(
                    60.0 + 0.05 * k,
                    0.01 * k,
                    0.0,
                    0.0,
                    std_east=0.01,
                    std_north=0.01,
                    speed_mps=0.2,
                    course_rad=0.0,
                    heading_rad=0.0,
                )
            )
            k += 1
            time.sleep(0.02)

    sender = threading.Thread(target=stream)
    sender.start()
    try:
        costs = []
        new = 0
        for _ in range(3000):
            t0 = time.perf_counter()
            rx.read(time.monotonic())
            costs.append(time.perf_counter() - t0)
            new += rx.new_fix
            time.sleep(0.0002)
    finally:
        stop.set()
        sender.join()
    assert new > 5  # fixes arrived while we were reading
    assert statistics.median(costs) < 50e-6
    assert sum(c > 2e-3 for c in costs) < 0.05 * len(costs)


def test_cleanup_stops_the_thread(peer):
    rx = GnssReceiver(peer.port, origin=ORIGIN)
    rx.configure()
    rx.activate()
    thread = rx._thread
    assert rx.running and thread.is_alive()
    peer.send(sim_fix(70.0, heading_rad=0.0))
    wait_for(rx, epoch_done(70.0))
    t0 = time.monotonic()
    rx.cleanup()
    assert time.monotonic() - t0 < 1.0
    assert not thread.is_alive() and not rx.running
    rx.cleanup()  # twice is fine
    rx.read(time.monotonic())
    assert rx.health is Health.LOST


def test_clock_is_used_for_arrival_times(peer, receivers):
    rx = receivers(peer.port, clock=lambda: time.monotonic() + 1000.0)
    peer.send(sim_fix(80.0, heading_rad=0.0))
    deadline = time.monotonic() + 2.0
    while rx.parser.latest is None or rx.parser.latest.heading_rad is None:
        assert time.monotonic() < deadline
        rx.poll(time.monotonic())  # the loop's read, without the fix bookkeeping
        time.sleep(0.005)
    rx.read(time.monotonic() + 1000.0)
    assert rx.latest.t_arrival > time.monotonic() + 999.0
    assert rx.health is Health.OK


# ------------------------------------------------------------------ configuration
def test_unopenable_port_names_the_port():
    rx = GnssReceiver("/dev/does-not-exist-gnss", origin=ORIGIN)
    with pytest.raises(DeviceError, match="/dev/does-not-exist-gnss"):
        rx.configure()
    with pytest.raises(DeviceError, match="/dev/does-not-exist-gnss"):
        rx.activate()


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"min_quality": "rtk"}, "quality"),
        ({"origin": None}, "origin"),
        ({"origin": (95.0, 0.0, 0.0)}, "origin"),
        ({"baudrate": 0}, "baudrate"),
        ({"stale_timeout": 0}, "stale_timeout"),
    ],
)
def test_bad_configuration_is_a_device_error(kw, match):
    params = {"origin": ORIGIN, **kw}
    with pytest.raises(DeviceError, match=match):
        GnssReceiver("/dev/ttyACM0", **params)


def test_registered_as_nmea_serial(peer):
    rx = create("gnss", "nmea_serial", port=peer.port, origin=ORIGIN, min_quality="fixed")
    try:
        assert isinstance(rx, GnssReceiver) and rx.min_quality is Quality.FIXED
    finally:
        rx.cleanup()


def test_peer_in_another_process(receivers):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tmrctl.hil.peers.gnss.pty",
            "--lat",
            str(ORIGIN[0]),
            "--lon",
            str(ORIGIN[1]),
            "--height",
            str(ORIGIN[2]),
            "--rate",
            "20",
            "--duration",
            "10",
            "--heading",
            "0.3",
            "--quality",
            "float",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        rx = receivers(port)
        fix = wait_for(
            rx, lambda r: r.latest is not None and r.latest.heading_rad is not None, timeout=3.0
        )
        assert (fix.east, fix.north, fix.up) == pytest.approx((0.0, 0.0, 0.0), abs=1e-3)
        assert fix.heading_rad == pytest.approx(0.3, abs=2e-4)
        assert fix.quality is Quality.FLOAT
    finally:
        proc.terminate()
        proc.wait(5)
    wait_for(rx, lambda r: r.health is Health.LOST)


# ------------------------------------------------------------------ probe
# What each capture really holds (read off the files): used sentences, fixes (GGA
# epochs), and the rest by reason. Every '$' sentence must land in exactly one bucket.
EXPECTED = {
    # 2 epochs: UBX NAV-PVT + NAV-SAT, GGA, 4 GSA, 5 GSV (first); UBX x2, GGA, 4 GSA.
    "pygpsdata-mixed.log": dict(sentences_ok=2, fixes=2, ignored=13, ubx=4),
    # RMC, VTG, GGA, GST, INGGA (same epoch), GPHDT used; 51 other standard/proprietary.
    "pygpsdata-nmea4.log": dict(sentences_ok=6, fixes=1, ignored=51),
    # two RMC with bad checksums around one good RMC; no GGA, so no fix.
    "pygpsdata-nmeabadck.log": dict(sentences_ok=1, bad_checksum=2),
    # RMC, VTG, GGA used; 4 GSA; GNFOO is not an NMEA sentence.
    "pygpsdata-nmeafoo1.log": dict(sentences_ok=3, fixes=1, ignored=4, unknown=1),
    # startup: RMC/VTG/GGA with empty fields; 4 GSA, 4 GSV, 1 GLL.
    "pygpsdata-nmeastartup.log": dict(empty=3, ignored=9),
}
REASONS = (
    "sentences_ok",
    "fixes",
    "ignored",
    "unknown",
    "ubx",
    "empty",
    "bad_checksum",
    "truncated",
    "parse_errors",
    "garbage",
)


def summary(out):
    counts = {
        k: int(v)
        for k, v in re.findall(
            r"(\w+)=(\d+)",
            "\n".join(
                line
                for line in out.splitlines()
                if line.startswith(("accepted:", "skipped:", "rejected:"))
            ),
        )
    }
    fixes = [line for line in out.splitlines() if re.match(r"\d\d:\d\d:\d\d\.\d\d ", line)]
    return counts, fixes


def test_every_testdata_file_has_expectations():
    assert sorted(os.listdir(TESTDATA)) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_probe_replays_real_captures(name, capsys):
    path = TESTDATA / name
    assert probe_gnss.main(["--replay", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    counts, fix_lines = summary(out)
    want = {k: EXPECTED[name].get(k, 0) for k in REASONS}
    assert {k: counts[k] for k in REASONS} == want
    assert len(fix_lines) == want["fixes"]
    # Independent check: every '$' sentence start in the file is accounted for once.
    data = path.read_bytes()
    sentences = len(re.findall(rb"\$[A-Z]", data))
    assert sentences == sum(want[k] for k in REASONS if k not in ("fixes", "ubx", "garbage"))
    assert data.count(b"\xb5b") == want["ubx"]


def test_probe_fix_values_on_real_captures(capsys):
    assert probe_gnss.main(["--replay", str(TESTDATA / "pygpsdata-nmea4.log")]) == 0
    _, fixes = summary(capsys.readouterr().out)
    line = fixes[0]
    assert line.startswith("10:36:07.00 single sv= 6 hdop=5.88 E=+0.000 N=+0.000 U=+0.000")
    assert "lat=53.450657000 lon=-2.240410333 h=104.500" in line  # 56.0 + 48.5
    assert "heading=+3.0706" in line  # GPHDT 274.07 deg -> pi/2 - 4.7835 + 2 pi
    assert "std_e=24.000 std_n=15.000" in line and "course=- rad" in line
    assert (
        probe_gnss.main(
            [
                "--replay",
                str(TESTDATA / "pygpsdata-mixed.log"),
                "--origin",
                "53.4505928333,-2.2403723333,113.9",
            ]
        )
        == 0
    )
    _, fixes = summary(capsys.readouterr().out)
    assert "E=+0.000 N=+0.000 U=+0.000" in fixes[0]
    ltp = LocalTangentPlane(53.4505928333, -2.2403723333, 113.9)
    e, n, u = ltp.to_enu(53 + 27.03556 / 60, -(2 + 14.42166 / 60), 113.7)
    assert f"E={e:+.3f} N={n:+.3f} U={u:+.3f}" in fixes[1]


def test_probe_missing_file_is_a_clear_error(capsys, tmp_path):
    missing = tmp_path / "nope.log"
    assert probe_gnss.main(["--replay", str(missing)]) == 2
    out, err = capsys.readouterr()
    assert err.strip() == f"tmrctl probe gnss: {missing}: No such file or directory"
    assert "Traceback" not in out + err


@pytest.mark.parametrize(
    "argv",
    [
        ["--port", "/dev/does-not-exist-gnss"],
        ["--replay", "x", "--origin", "1,2,a"],
        [],
        ["--replay", "x", "--port", "y"],
    ],
)
def test_probe_bad_invocations_return_2(argv, capsys):
    assert probe_gnss.main(argv) == 2
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and err.startswith("tmrctl probe gnss: ")


def test_probe_live_on_a_port(peer, capsys):
    stop = threading.Event()

    def stream():
        k = 0
        while not stop.is_set():
            peer.send(sim_fix(90.0 + 0.1 * k, 1.0, 2.0, 0.0, heading_rad=0.5))
            k += 1
            time.sleep(0.05)

    sender = threading.Thread(target=stream)
    sender.start()
    try:
        origin = ",".join(str(v) for v in ORIGIN)
        rc = probe_gnss.main(["--port", peer.port, "--duration", "0.5", "--origin", origin])
    finally:
        stop.set()
        sender.join()
    assert rc == 0
    counts, fixes = summary(capsys.readouterr().out)
    assert len(fixes) >= 3 and counts["fixes"] == len(fixes)
    assert all("E=+1.000 N=+2.000 U=+0.000" in f and "heading=+0.5000" in f for f in fixes)
