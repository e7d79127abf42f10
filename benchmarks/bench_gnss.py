"""Hostile bytes on the GNSS port (issue 11): parser cost, probe replay, loop overruns.

Prints each figure with its target and a ratio against a baseline measured in the same
invocation on this machine:

1. Parser cost per byte (in-process, ``NmeaParser.feed`` in 4 kB chunks as the probe
   and a busy port give it): valid F9P NMEA (10 Hz epochs of RMC, VTG, GGA, GST, HDT plus
   GSV/GSA that are only counted) is the baseline; junk kinds: issue 11's repeated
   ``b5 62 01 07 00 10``, a flood of fake long RXM-RAWX headers (the checksum budget's
   worst case), random bytes, fake '$' lines, and the mix ``mixed_junk``. Target: junk
   costs at most 2x valid NMEA per byte. pyubx2's ``UBXReader`` on the same bytes for
   reference (it drops the claimed length of every bad header; see gnss.py).
2. ``tmrctl probe gnss --replay`` of 10 MB of ``mixed_junk`` (a subprocess, wall time).
   Target: within 10 s.
3. Loop overruns: ``tmrctl run`` (a subprocess, real time, SCHED_FIFO where allowed)
   against the S7 peer process, the encoder card process and the GNSS pty (10 Hz
   fixes), armed and driving a circle. Windows of ``seconds`` alternate: clean NMEA,
   then the same plus ``mixed_junk`` into the pty at 115200 baud line rate (11.5 kB/s),
   ``repeat`` times. Target: the junk windows' overrun share within 1 percentage point
   of the clean windows'.

    python benchmarks/bench_gnss.py                 # ~1.5 min
    python benchmarks/bench_gnss.py --seconds 5 --repeat 2 --only parser,probe,loop
"""

from __future__ import annotations

import argparse
import io
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench_service import (
    CAN_GROUP,
    ORIGIN,
    TimingPeers,
    _request,
    _wait_state,
)

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.gnss.receiver import NmeaParser
from tmrctl.firmware.runtime.realtime import die_with_parent
from tmrctl.hil.peers.gnss.nmea import (
    FAKE_UBX_PVT,
    FAKE_UBX_RAWX,
    SimFix,
    epoch_sentences,
    mixed_junk,
    nmea_sentence,
)

LINE_RATE = 115200 / 10  # bytes/s, 8N1
TARGETS = {"cost_ratio": 2.0, "probe_s": 10.0, "overrun_pp": 1.0}


# ------------------------------------------------------------------ 1. parser cost
def valid_nmea(n: int) -> bytes:
    """n bytes of what a configured F9P sends: 10 Hz epochs, a GSV/GSA now and then."""
    ltp = LocalTangentPlane(*ORIGIN)
    out = bytearray()
    k = 0
    while len(out) < n:
        lat, lon, h = ltp.to_geodetic(0.01 * k, 0.02 * k, 0.0)
        fix = SimFix(t_utc=36000.0 + 0.1 * k, lat_deg=lat, lon_deg=lon, height=h,
                     std_east=0.01, std_north=0.01, speed_mps=0.5, course_rad=0.3,
                     heading_rad=0.3)
        out += b"".join(epoch_sentences(fix))
        if k % 10 == 0:
            out += nmea_sentence("GPGSV", ["3", "1", "12", "02", "48", "019", "39"] * 2)
            out += nmea_sentence("GNGSA", ["A", "3", "02", "05", "06", "", "", "1.1", "0.6",
                                           "0.9", "1"])
        k += 1
    return bytes(out[:n])


def feed_cost(data: bytes, chunk: int = 4096) -> tuple[float, NmeaParser]:
    """Seconds per byte to parse ``data`` fed in chunks (best of 3)."""
    best = math.inf
    parser = NmeaParser(ORIGIN)
    for _ in range(3):
        parser = NmeaParser(ORIGIN)
        t0 = time.perf_counter()
        for k in range(0, len(data), chunk):
            parser.feed(data[k:k + chunk])
        parser.flush()
        best = min(best, time.perf_counter() - t0)
    return best / len(data), parser


def pyubx2_cost(data: bytes) -> str:
    """pyubx2's UBXReader on the same bytes (quitonerror=0: ignore errors)."""
    from pyubx2 import NMEA_PROTOCOL, RTCM3_PROTOCOL, UBX_PROTOCOL, UBXReader

    t0 = time.perf_counter()
    r = UBXReader(io.BytesIO(data), protfilter=NMEA_PROTOCOL | UBX_PROTOCOL | RTCM3_PROTOCOL,
                  quitonerror=0)
    try:
        for _ in r:
            pass
    except Exception as e:  # noqa: BLE001 - reported, it is the finding
        return f"raised {type(e).__name__} after {time.perf_counter() - t0:.2f} s"
    return f"{1e9 * (time.perf_counter() - t0) / len(data):.0f} ns/byte"


def bench_parser(size: int) -> dict:
    import random

    rng = random.Random(3)
    kinds = {
        "issue-11 ubx headers": FAKE_UBX_PVT * (size // 6),
        "fake RXM-RAWX flood": FAKE_UBX_RAWX * (size // 6),
        "random bytes": rng.randbytes(size),
        "fake $ lines": (b"$GNGGA," + b"9" * 70 + b"*00\r\n") * (size // 80),
        "mixed_junk": mixed_junk(size, seed=1),
    }
    base, p = feed_cost(valid_nmea(size))
    print(f"  valid NMEA        : {1e9 * base:7.0f} ns/byte  ({p.counts['sentences_ok']} "
          "sentences used) [baseline]")
    out = {"valid_ns": 1e9 * base}
    worst = 0.0
    for name, data in kinds.items():
        cost, p = feed_cost(data)
        ref = pyubx2_cost(data[:200_000])
        ratio = cost / base
        worst = max(worst, ratio)
        print(f"  {name:18}: {1e9 * cost:7.0f} ns/byte  ratio {ratio:5.2f} (target <= "
              f"{TARGETS['cost_ratio']:.0f})  checksum bytes/input {p.check_bytes / len(data):.2f}"
              f"  [pyubx2 UBXReader: {ref}]", flush=True)
        out[name] = 1e9 * cost
    out["worst_ratio"] = worst
    return out


# ------------------------------------------------------------------ 2. probe replay
def bench_probe(tmp: Path, mb: float) -> dict:
    path = tmp / "junk.log"
    path.write_bytes(mixed_junk(int(mb * 1e6), seed=2))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "probe", "gnss", "--replay",
                        str(path)], capture_output=True, text=True, timeout=600)
    dt = time.perf_counter() - t0
    last = [ln for ln in p.stdout.splitlines() if ln.startswith("rejected:")]
    print(f"  probe --replay {mb:.0f} MB mixed junk: {dt:.2f} s (target <= "
          f"{TARGETS['probe_s']:.0f} s), exit {p.returncode}; {last[0] if last else p.stderr}",
          flush=True)
    return {"probe_s": dt, "exit": p.returncode}


# ------------------------------------------------------------------ 3. loop overruns
def bench_loop(tmp: Path, seconds: float, repeat: int) -> dict:
    cfg = config_mod.load()
    robot = cfg.robot
    radius = max(2.0, 1.0 * (2 * repeat * seconds + 20.0) / (2.0 * math.pi))
    peers = TimingPeers(tmp, robot, radius, plc_rt_priority=75)
    peers.set_rate(500.0)
    junk = mixed_junk(400_000, seed=4)
    junk_on = threading.Event()
    stop = threading.Event()
    sent = [0]

    def feeder() -> None:
        k, period = 0, 0.01
        chunk = int(LINE_RATE * period)
        t_next = time.monotonic()
        while not stop.is_set():
            if junk_on.is_set():
                sent[0] += peers.pty.send_bytes(junk[k:k + chunk])
                k = (k + chunk) % (len(junk) - chunk)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))

    th = threading.Thread(target=feeder, daemon=True)
    th.start()
    run_dir = tmp / "loop"
    run_dir.mkdir()
    ctl = str(run_dir / "ctl.sock")
    (run_dir / "svc.toml").write_text(f"""
[plc]
interface = "s7"
port = {peers.plc.port}
[encoder]
interface = "udp_multicast"
channel = "{CAN_GROUP}"
port = {peers.can_port}
[gnss]
port = "{peers.pty.port}"
configure = false  # a bare pty peer: it answers no UBX
origin_lat = {ORIGIN[0]}
origin_lon = {ORIGIN[1]}
origin_h = {ORIGIN[2]}
[trajectory]
circle_radius = {radius}
[sim]
duration = {2 * math.pi * radius}
[safety]
tracking_error_limit = 100.0
torque_saturation_limit = 60.0
[service]
control_socket = "{ctl}"
telemetry_socket = ""
record = false
require_recording = false
log_dir = "{run_dir / 'logs'}"
log_level = "warning"
""")
    err = open(run_dir / "service.stderr", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "tmrctl.host.cli", "run", "--config",
                             str(run_dir / "svc.toml")], stdout=err, stderr=err,
                            stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=die_with_parent())
    shares: dict[str, list[float]] = {"clean": [], "junk": []}
    try:
        try:
            _wait_state(ctl, "DISARMED", proc, 20)
        except RuntimeError as e:
            err.flush()
            tail = (run_dir / "service.stderr").read_text(errors="replace").strip()
            raise RuntimeError(f"{e}: {tail.splitlines()[-1] if tail else 'no output'}") from None
        assert _request(ctl, "arm").get("ok"), "arm refused"
        _wait_state(ctl, "ARMED", proc, 5)
        deadline = time.monotonic() + 10
        while not _request(ctl, "start", trajectory="circle").get("ok"):
            if time.monotonic() > deadline:
                raise RuntimeError("start refused")
            time.sleep(0.2)
        peers.t_start = time.monotonic()
        time.sleep(1.0)
        for i in range(repeat):
            for kind in ("clean", "junk"):
                if kind == "junk":
                    junk_on.set()
                time.sleep(0.5)  # the change settles
                a = _request(ctl, "status")["status"]
                s0 = sent[0]
                time.sleep(seconds)
                b = _request(ctl, "status")["status"]
                junk_on.clear()
                ta, tb = a["timing"], b["timing"]
                ticks = tb["ticks"] - ta["ticks"]
                skipped = tb["skipped"] - ta["skipped"]
                share = (tb["overruns"] - ta["overruns"] + skipped) / max(1, ticks + skipped)
                shares[kind].append(share)
                g = {k: b["gnss"][k] - a["gnss"][k] for k in ("bytes_read", "fixes",
                                                             "garbage_bytes")}
                print(f"  window {i + 1} {kind:5}: ticks {ticks}, missed {100 * share:.2f} %, "
                      f"junk sent {sent[0] - s0} B, read {g['bytes_read']} B, garbage "
                      f"{g['garbage_bytes']} B, fixes {g['fixes']}, state "
                      f"{b['supervisor']['state']}"
                      + ("" if b["supervisor"]["state"] == "RUNNING"
                         else f" ({b['supervisor'].get('reason', '')})"), flush=True)
    finally:
        stop.set()
        th.join(2)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        err.close()
        peers.close()
    clean = sum(shares["clean"]) / len(shares["clean"])
    dirty = sum(shares["junk"]) / len(shares["junk"])
    pp = 100 * (dirty - clean)
    print(f"  overruns: clean {100 * clean:.2f} %, junk at 115200 baud {100 * dirty:.2f} %: "
          f"{pp:+.2f} pp (target within {TARGETS['overrun_pp']:.0f} pp)", flush=True)
    return {"clean": clean, "junk": dirty, "pp": pp}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="per loop window")
    ap.add_argument("--repeat", type=int, default=3, help="clean/junk window pairs")
    ap.add_argument("--parser-kb", type=int, default=400, help="bytes per parser kind, kB")
    ap.add_argument("--probe-mb", type=float, default=10.0)
    ap.add_argument("--only", default="parser,probe,loop")
    args = ap.parse_args()
    only = set(args.only.split(","))
    print(f"bench_gnss on {os.cpu_count()} CPUs, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="bench_gnss_") as d:
        tmp = Path(d)
        if "parser" in only:
            print("1. parser cost per byte")
            bench_parser(args.parser_kb * 1000)
        if "probe" in only:
            print("2. probe replay")
            bench_probe(tmp, args.probe_mb)
        if "loop" in only:
            print("3. loop overruns, clean NMEA vs junk at line rate (same run)")
            bench_loop(tmp, args.seconds, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
