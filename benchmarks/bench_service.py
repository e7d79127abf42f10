"""The loop service against its protocol peers: loop timing, tick cost, reaction times.

Measures the targets of the loop-service issue on this machine and prints each figure
with its target and a ratio against a baseline measured in the same invocation:

1. Loop timing (``tmrctl run`` as a subprocess, SCHED_FIFO where allowed, as deployed):
   the S7 peer in its own process (``python -m tmrctl.hil.peers.plc.s7``; it answers
   from SCHED_FIFO 75 threads where allowed, below the service's 80, as the HIL bench's
   PLC does: a PLC answers promptly, ``--plc-rt-priority``), the
   encoder card emulator on udp_multicast (a thread of this process, one cycle per
   inner tick) and the GNSS on a pty (10 Hz). The robot is armed and runs a circle; the
   emulated wheels turn at the circle's nominal speeds and the GNSS follows the circle
   (an open-loop "perfect robot", so the safety limits on tracking error and torque
   saturation are relaxed to keep it RUNNING for the whole run). For each rate
   (500 Hz, then 1 kHz) three configurations of ``seconds`` each: an empty
   FixedRateClock loop in a fresh process with the same real-time set-up (the
   baseline: the machine and the peers, no service), the service with logging on
   (recorder companion) and with logging off (no recorder, no telemetry publishing).
   The figures are read from the service's ``status`` over the control socket at the
   end of the run (they cover the whole run including its ~1 s start-up).
2. One inner tick's own work, in-process: ``Service`` built from the config with real
   adapters (S7 against the peer process, CAN card on udp_multicast, GNSS on the pty),
   paced by a FixedRateClock at 500 Hz; a wheel-dynamics plant closes the loop (the PLC
   command torques drive the emulated wheels, the GNSS follows the integrated pose). Own
   work = read + update + write stage costs minus the tick's wire time (the PLC adapter's
   requests and replies, as the service's own statistics count it). Baselines: the same
   ticks while ARMED (no controller), and a second run whose encoder card reads frames
   through python-can's ``recv`` instead of its socket (``encoder.direct_socket =
   false``). Then the same tick on a fake clock, back to back and with a 1.5 ms sleep
   between ticks: how much of the cost is cold caches after the loop sleeps. And a *bare
   tick*: the tick's essential components alone (the robot's socketcan frame reader on
   kernel ``can_frame`` records, the S7 jobs, the trackers, the pose propagation, the two
   speed loops, the COMMAND packing), paced the same way: the floor under the service's
   tick on this machine in this run.
3. Reaction times, exact, with ``Service.tick`` driven by a fake clock (now = t0 + k *
   period): encoder frames stop (virtual CAN bus) -> first tick commanding zero torque;
   the PLC peer process killed or SIGSTOPped (hung) -> first tick commanding zero torque.
   And the PLC program's life-counter watchdog: exactly (PlcProgram scanned at the
   peer's 1 ms cycle) and across processes (the S7 peer process; this process stops
   writing and polls the status block).

    python benchmarks/bench_service.py              # 20 s per timing run (~3 min total)
    python benchmarks/bench_service.py 5 --only timing --rates 500
    python benchmarks/bench_service.py --only tick,reaction
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import random
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from array import array
from pathlib import Path
from typing import Any

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.cli import ctl as ctl_client
from tmrctl.firmware.cli.config_check import example_text
from tmrctl.firmware.devices.base import create
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.plc.blocks import PlcCommand
from tmrctl.firmware.runtime.realtime import (
    configured_cpu_latency,
    die_with_parent,
    freeze_gc,
    release_cpu_latency,
    setup_realtime,
)
from tmrctl.firmware.runtime.service import Service, build_devices
from tmrctl.firmware.runtime.timing import FixedRateClock, TimingStats
from tmrctl.hil.fakeclock import FakeClockService, robot_plant
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator
from tmrctl.hil.peers.gnss.nmea import SimFix
from tmrctl.hil.peers.gnss.pty import PtyGnss
from tmrctl.hil.peers.plc.program import PlcProgram
from tmrctl.hil.peers.plc.s7 import PeerProcess

CAN_GROUP = "239.74.163.21"
ORIGIN = (48.0, 11.0, 500.0)
GNSS_RATE = 10.0
GNSS_LATENCY = 0.05  # the estimator's default assumption (estimator.gnss_latency)
SPEED = 1.0  # trajectory.speed default, m/s
TARGETS = {
    "overrun_share": 0.02,
    "lateness_p50_us": 150.0,
    "log_ratio": 1.2,
    "tick_work_us": 70.0,  # issue 14
    "reaction_ticks": 3,
    "plc_watchdog_s": 0.05,
}


# ---------------------------------------------------------------------------- helpers
def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else math.nan


def pctl(xs: list[float] | array, q: float) -> float:
    if not xs:
        return math.nan
    s = sorted(xs)
    return s[min(len(s) - 1, int(q / 100.0 * len(s)))]


def can_port() -> int:
    """A udp_multicast port unlikely to collide with a parallel run."""
    return 21000 + (os.getpid() * 13 + int(time.time() * 1000)) % 20000


class NominalCircle:
    """A perfect robot on the circle: wheel angles and pose as functions of time (s).

    Before ``t = 0`` it stands at the origin facing east (the circle's start).
    """

    def __init__(self, radius: float, speed: float, b: float, r: float) -> None:
        self.R, self.v = radius, speed
        self.w = speed / radius
        self.wl = (speed - self.w * b / 2.0) / r
        self.wr = (speed + self.w * b / 2.0) / r

    def wheels(self, t: float) -> tuple[float, float]:
        t = max(0.0, t)
        return self.wl * t, self.wr * t

    def pose(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, heading, speed) at time t."""
        if t <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        th = self.w * t
        return self.R * math.sin(th), self.R * (1.0 - math.cos(th)), th, self.v


def gnss_fix(ltp: LocalTangentPlane, t_utc: float, x: float, y: float, heading: float,
             speed: float) -> SimFix:
    lat, lon, h = ltp.to_geodetic(x, y, 0.0)
    return SimFix(t_utc=t_utc, lat_deg=lat, lon_deg=lon, height=h, speed_mps=round(speed, 3),
                  course_rad=heading if speed > 0.05 else None)


# ---------------------------------------------------------------- 1. loop timing runs
def encoder_card_process(rate: float, port: int, t_start: Any, stop: Any, radius: float,
                         b: float, r: float) -> None:
    """The CAN card emulator in its own process (SCHED_FIFO 70 where allowed, below the
    service's 80): one cycle per inner tick, the wheels at the circle's nominal speeds
    from ``t_start.value`` (monotonic; nan: standing)."""
    setup_realtime(priority=70, lock_memory=False)
    path = NominalCircle(radius, SPEED, b, r)
    emu = EncoderCardEmulator(interface="udp_multicast", channel=CAN_GROUP,
                              bus_kwargs={"port": port})
    period = 1.0 / rate
    nxt = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            ts = t_start.value
            th_l, th_r = path.wheels(now - ts if ts == ts else -1.0)
            emu.publish(now, th_l, th_r, None)
            nxt += period
            now = time.monotonic()
            if now - nxt > period:  # stalled: skip, never burst
                nxt = now
            if nxt > now:
                time.sleep(nxt - now)
    finally:
        emu.close()


class TimingPeers:
    """The peers of the subprocess runs: S7 process, CAN card process, GNSS pty thread."""

    def __init__(self, tmp: Path, robot: Any, radius: float, plc_rt_priority: int) -> None:
        self.tmp = tmp
        self.robot = robot
        self.radius = radius
        self.plc = PeerProcess(rt_priority=plc_rt_priority)
        self.can_port = can_port()
        self.path = NominalCircle(radius, SPEED, robot.b, robot.r)
        self._mp = mp.get_context("spawn")
        self._t_start = self._mp.Value("d", math.nan, lock=False)
        self._enc_stop = self._mp.Event()
        self._enc: Any = None
        self.pty = PtyGnss()
        self.ltp = LocalTangentPlane(*ORIGIN)
        self._stop = threading.Event()
        self._gnss = threading.Thread(target=self._gnss_main, daemon=True)
        self._gnss.start()

    @property
    def t_start(self) -> float:
        """Monotonic time the circle started (nan: the robot stands at the start)."""
        return self._t_start.value

    @t_start.setter
    def t_start(self, value: float) -> None:
        self._t_start.value = value

    def elapsed(self, now: float) -> float:
        ts = self.t_start
        return now - ts if ts == ts else -1.0

    def set_rate(self, rate: float) -> None:
        """(Re)start the encoder card process at one cycle per inner tick of ``rate``."""
        self._stop_encoders()
        self._enc_stop.clear()
        proc = self._mp.Process(
            target=encoder_card_process, daemon=True,
            args=(rate, self.can_port, self._t_start, self._enc_stop, self.radius,
                  self.robot.b, self.robot.r))
        proc.start()
        self._enc = proc

    def _stop_encoders(self) -> None:
        if self._enc is not None:
            self._enc_stop.set()
            self._enc.join(5)
            if self._enc.is_alive():
                self._enc.kill()
                self._enc.join()
            self._enc = None

    def _gnss_main(self) -> None:
        t_utc = 36000.0
        while not self._stop.is_set():
            x, y, hd, v = self.path.pose(self.elapsed(time.monotonic()) - GNSS_LATENCY)
            try:
                self.pty.send(gnss_fix(self.ltp, t_utc, x, y, hd, v))
            except OSError:
                pass
            t_utc += 1.0 / GNSS_RATE
            time.sleep(1.0 / GNSS_RATE)

    def close(self) -> None:
        self._stop.set()
        self._gnss.join(2)
        self._stop_encoders()
        self.plc.kill()
        self.pty.close()


def baseline_child(rate: float, seconds: float) -> None:
    """An empty FixedRateClock loop with the service's real-time set-up; JSON to stdout."""
    rep = setup_realtime(priority=80, cpu_latency_us=configured_cpu_latency(
        config_mod.load().service.cpu_latency_us))
    freeze_gc()
    period = 1.0 / rate
    clock = FixedRateClock(period)
    stats = TimingStats(period)
    n = int(seconds * rate)
    while clock.ticks < n:
        tk = clock.wait()
        stats.record_tick(tk)
    snap = stats.snapshot()
    print(json.dumps({"ticks": snap["ticks"], "overruns": snap["overruns"],
                      "overrun_share": snap["overrun_share"],
                      "lateness_p50_us": snap["lateness"]["p50_us"],
                      "lateness_p99_us": snap["lateness"]["p99_us"],
                      "realtime": rep.describe()}))


def run_baseline(rate: float, seconds: float) -> dict:
    out = subprocess.run([sys.executable, __file__, "--baseline-child", str(rate),
                          str(seconds)], capture_output=True, text=True,
                         timeout=seconds + 60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _request(ctl: str, cmd: str, **args: object) -> dict:
    try:
        return ctl_client.request(ctl, cmd, **args)
    except (ctl_client.ControlConnectionError, ctl_client.ControlProtocolError) as e:
        return {"ok": False, "error": str(e)}


def _wait_state(ctl: str, want: str, proc: subprocess.Popen, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    last: dict = {}
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited with {proc.returncode}")
        r = _request(ctl, "status")
        if r.get("ok"):
            last = r["status"]
            if last["supervisor"]["state"] == want:
                return last
        time.sleep(0.05)
    raise RuntimeError(f"service state {want} not reached; last status {last}")


SERVICE_SETS: list[str] = []  # --service-set: config overrides of the timing runs' service
# the timing runs place the service as the shipped example config does (the loop and the
# recorder on CPUs of their own); baselines: the idle CPUs halting (no CPU latency
# request, the kernel's default) and the package's default placement (no pinning)
_SHIPPED = tomllib.loads(example_text())["service"]
SHIPPED_SETS = tuple(f"service.{k}={_SHIPPED[k]}" for k in ("cpu", "recorder_cpu")
                     if k in _SHIPPED and _SHIPPED[k] < (os.cpu_count() or 1))
NO_LATENCY_REQUEST = (*SHIPPED_SETS, "service.cpu_latency_us=-1")


def service_run(peers: TimingPeers, rate: float, logging_on: bool, seconds: float,
                run_dir: Path, radius: float, sets: tuple[str, ...] = ()) -> dict:
    """Start ``tmrctl run``, arm, run the circle for ``seconds``, read its status, stop.
    ``sets``: config overrides of this run, after ``SERVICE_SETS``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    ctl = str(run_dir / "ctl.sock")
    tel = str(run_dir / "tel.sock") if logging_on else ""
    cfg = f"""
[controller]
inner_rate = {rate}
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
[safety]
tracking_error_limit = 100.0
torque_saturation_limit = 60.0
[service]
control_socket = "{ctl}"
telemetry_socket = "{tel}"
record = {"true" if logging_on else "false"}
require_recording = {"true" if logging_on else "false"}
log_dir = "{run_dir / 'logs'}"
log_level = "warning"
"""
    cfg_path = run_dir / "svc.toml"
    cfg_path.write_text(cfg)
    peers.t_start = math.nan  # the robot stands at the start
    time.sleep(0.3)
    err = open(run_dir / "service.stderr", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "tmrctl.host.cli", "run", "--config",
                             str(cfg_path),
                             *(a for kv in (*SERVICE_SETS, *sets) for a in ("--set", kv))],
                            stdout=err, stderr=err,
                            stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=die_with_parent())
    result: dict = {"rate": rate, "logging": logging_on}
    try:
        _wait_state(ctl, "DISARMED", proc, 20)
        if not _request(ctl, "arm").get("ok"):
            raise RuntimeError("arm refused")
        _wait_state(ctl, "ARMED", proc, 5)
        deadline = time.monotonic() + 10
        while True:
            r = _request(ctl, "start", trajectory="circle")
            if r.get("ok"):
                peers.t_start = time.monotonic()
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"start refused: {r}")
            time.sleep(0.2)
        time.sleep(seconds)
        st = _request(ctl, "status")["status"]
        result.update(st["timing"])
        result["state"] = st["supervisor"]["state"]
        result["reason"] = st["supervisor"].get("reason", "")
        result["realtime"] = st.get("realtime", "")
        result["telemetry_dropped"] = st.get("telemetry_dropped")
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        result["exit"] = proc.returncode
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        err.close()
    if logging_on:
        result.update(read_log_timing(run_dir / "logs"))
    return result


def read_log_timing(log_dir: Path) -> dict:
    """The last /timing message of the recorder's MCAP log (stage costs)."""
    from tmrctl.host.log.mcap_log import iter_messages  # host tool, only for this report

    logs = sorted(log_dir.glob("*.mcap"))
    last: dict = {}
    n_tick = 0
    for topic, _schema, _t, msg in iter_messages(logs):
        if topic == "/timing":
            last = msg
        elif topic == "/tick":
            n_tick += 1
    return {"log_ticks": n_tick, "log_timing": last}


def bench_timing(tmp: Path, seconds: float, rates: list[float], repeat: int,
                 robot: Any, plc_rt_priority: int) -> dict[float, dict[str, list[dict]]]:
    radius = max(2.0, SPEED * (seconds + 10.0) / (2.0 * math.pi))  # one lap > the run
    peers = TimingPeers(tmp, robot, radius, plc_rt_priority)
    out: dict[float, dict[str, list[dict]]] = {}
    try:
        for rate in rates:
            peers.set_rate(rate)
            runs: dict[str, list[dict]] = {"baseline": [], "on": [], "off": [], "halt": [],
                                           "free": []}
            for i in range(repeat):
                runs["baseline"].append(run_baseline(rate, seconds))
                for key, on, sets in (("on", True, SHIPPED_SETS), ("off", False, SHIPPED_SETS),
                                      ("halt", True, NO_LATENCY_REQUEST), ("free", True, ())):
                    r = service_run(peers, rate, on, seconds,
                                    tmp / f"run_{rate:.0f}_{key}_{i}", radius, sets)
                    runs[key].append(r)
                    print(f"  {rate:.0f} Hz logging {key:4}: ticks {r['ticks']}, overruns "
                          f"{r['overruns']} ({100 * r['overrun_share']:.2f} %), lateness p50 "
                          f"{r['lateness_p50_us']:.0f} us p99 {r['lateness_p99_us']:.0f} us, "
                          f"state {r['state']}"
                          + ("" if r["state"] == "RUNNING" else f" ({r['reason']})")
                          + f", exit {r['exit']}", flush=True)
                b = runs["baseline"][-1]
                print(f"  {rate:.0f} Hz baseline   : ticks {b['ticks']}, overruns "
                      f"{b['overruns']} ({100 * b['overrun_share']:.2f} %), lateness p50 "
                      f"{b['lateness_p50_us']:.0f} us p99 {b['lateness_p99_us']:.0f} us",
                      flush=True)
            out[rate] = runs
    finally:
        peers.close()
    return out


# ------------------------------------------------------------ 2. tick cost, in-process
def _tick_cost_service(plc_port: int, gnss_port: str, can_port: int, seconds: float,
                       direct: bool) -> tuple[Service, EncoderCardEmulator, dict]:
    cfg = config_mod.load(base={
        "plc": {"port": plc_port},
        "encoder": {"interface": "udp_multicast", "channel": CAN_GROUP, "port": can_port,
                    "direct_socket": direct},
        "gnss": {"port": gnss_port, "origin_lat": ORIGIN[0], "origin_lon": ORIGIN[1],
                 "origin_h": ORIGIN[2]},
        "trajectory": {"circle_radius": max(2.0, SPEED * (seconds + 5) / (2 * math.pi))},
        "service": {"control_socket": "", "telemetry_socket": "", "record": False,
                    "realtime": False, "require_recording": False},
    })
    emu = EncoderCardEmulator(interface="udp_multicast", channel=CAN_GROUP,
                              bus_kwargs={"port": can_port})
    try:
        return Service(cfg, devices=build_devices(cfg)), emu, cfg
    except BaseException:
        emu.close()
        raise


def bench_tick_cost(tmp: Path, seconds: float, idle_seconds: float = 3.0,
                    direct: bool = True) -> dict:
    """Own work of Service.tick with real adapters, paced at 500 Hz in this process.

    ``direct``: the encoder card reads python-can's socket (encoder.direct_socket), else
    python-can's recv (the baseline)."""
    plc_peer = PeerProcess()
    pty = PtyGnss()
    port = can_port() + 1
    try:
        svc, emu, cfg = _tick_cost_service(plc_peer.port, pty.port, port, seconds, direct)
    except BaseException:
        pty.close()
        plc_peer.kill()
        raise
    plant = robot_plant(cfg)

    ltp = LocalTangentPlane(*ORIGIN)
    period = svc.period
    clock = FixedRateClock(period)
    plc = svc.plc
    phases: dict[str, dict[str, array]] = {
        p: {k: array("d") for k in ("own", "read", "update", "write", "rtt", "can_recv")}
        for p in ("ARMED", "RUNNING")}
    t_utc = 36000.0
    gnss_every = int(round(1.0 / (GNSS_RATE * period)))
    phase = "STARTING"
    phase_end = math.inf
    n = 0
    can_recv = [0.0]  # perf_counter time spent receiving CAN frames, this tick
    try:
        svc.start_devices()
        reader = svc.enc.reader
        reader_recv = reader.recv
        pc = time.perf_counter

        def timed_recv() -> object:
            a = pc()
            frame = reader_recv()
            can_recv[0] += pc() - a
            return frame

        reader.recv = timed_recv  # instance attribute: the adapter calls reader.recv()
        freeze_gc()
        while True:
            tk = clock.wait()
            now = tk.now
            w0, r0 = plc.writes, plc.reads
            can_recv[0] = 0.0
            svc.step(now, tk.clamped_dt)
            r, u, w, wire = svc._last_costs
            if phase in phases and plc.writes == w0 + 1 and plc.reads == r0 + 1:
                ph = phases[phase]
                rw, rr = plc.rtt_write_s, plc.rtt_read_s  # this tick's two round trips
                ph["own"].append((r + u + w - wire) * 1e6)
                ph["read"].append((r - rr) * 1e6)
                ph["update"].append(u * 1e6)
                ph["write"].append((w - rw) * 1e6)
                ph["rtt"].append(wire * 1e6)
                ph["can_recv"].append(can_recv[0] * 1e6)
            n += 1
            if svc.sup.events:
                svc.sup.drain_events()
            # the robot: torques -> wheels -> encoder frames for the next tick, GNSS at 10 Hz
            cmd = plc.command
            plant.brake = not cmd.brake_release or not cmd.enable
            plant.step(tk.clamped_dt, cmd.torque_l, cmd.torque_r)
            emu.publish(now, plant.theta_l, plant.theta_r, None)
            if n % gnss_every == 0:
                pty.send(gnss_fix(ltp, t_utc, plant.x, plant.y, plant.phi, plant.v_x))
                t_utc += 1.0 / GNSS_RATE
            state = svc.sup.state.name
            if phase == "STARTING" and state == "DISARMED" and n > 200:
                if svc.handle_request("arm", {})["ok"]:
                    phase, phase_end = "ARMED", now + idle_seconds
            elif phase == "ARMED" and now >= phase_end:
                rep = svc.handle_request("start", {"trajectory": "circle"})
                if not rep["ok"]:
                    raise RuntimeError(f"start refused: {rep}")
                phase, phase_end = "RUNNING", now + seconds
            elif phase == "RUNNING" and (now >= phase_end or state != "RUNNING"):
                break
            elif phase == "STARTING" and n > 20 * 500:
                raise RuntimeError(f"service did not come up: {svc.status()}")
        final_state = svc.sup.state.name
        track_err = svc.sin.tracking_error_m
    finally:
        for dev in svc.devices.values():
            dev.deactivate()
            dev.cleanup()
        emu.close()
        pty.close()
        plc_peer.kill()
    running = phases["RUNNING"]
    res = {"final_state": final_state, "tracking_error_m": track_err, "reader": reader.kind,
           "own_raw": list(running["own"]), "can_raw": list(running["can_recv"])}
    for p, ph in phases.items():
        res[p] = {k: {"n": len(v), "p50": median(list(v)), "p90": pctl(v, 90),
                      "p99": pctl(v, 99)} for k, v in ph.items()}
    return res


# ------------------------------------------------- 2b. the same tick, warm and cold
def bench_tick_warmth(ticks: int = 3000, gap_s: float = 0.0015) -> dict:
    """Own work of Service.tick on a fake clock (virtual CAN bus, S7 peer process): back
    to back, and with ``gap_s`` of sleep between ticks as in the paced loop."""
    peer = PeerProcess()
    out: dict[str, float] = {}
    try:
        for name, gap in (("back to back", 0.0), (f"{gap_s * 1e3:g} ms sleep between", gap_s)):
            m = FakeClockService(peer.port, tracking_error_limit=100.0)
            try:
                m.bring_up_running(100)
                svc, own = m.svc, []
                for _ in range(ticks):
                    if gap:
                        time.sleep(gap)
                    m.tick()
                    r, u, w, wire = svc._last_costs
                    own.append((r + u + w - wire) * 1e6)
                out[name] = median(own)
                out[f"{name} state"] = m.state()
            finally:
                m.close()
    finally:
        peer.kill()
    return out


# ------------------------------------------- 2c. a bare tick: the components alone
_CAN_FRAME = struct.Struct("=IB3x8s")  # the kernel's struct can_frame (socketcan's records)


def bare_card_process(port: int, stop: Any, rate: float) -> None:
    """The card's COUNTS and STATUS frames as kernel ``can_frame`` records on a datagram
    socket (what socketcan delivers), one cycle per inner tick, 0.5 ms before it."""
    emu = EncoderCardEmulator(interface="virtual", channel=f"bare-{os.getpid()}")
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    period, t0, k = 1.0 / rate, time.monotonic(), 0
    try:
        while not stop.is_set():
            k += 1
            wait = t0 + k * period - 0.0005 - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            t = k * period
            for fid, data in emu.payloads_for(t, 10.0 * t, 11.0 * t):
                out.sendto(_CAN_FRAME.pack(fid, len(data), data), ("127.0.0.1", port))
    finally:
        emu.close()


def bench_tick_bare(seconds: float = 6.0, rate: float = 500.0) -> dict:
    """What the tick's essential parts cost with nothing around them, paced at ``rate``
    on this machine now: the robot's CAN reader (``SocketcanFrameReader``) on kernel
    ``can_frame`` records, the two frames decoded and checked, the S7 jobs against the
    peer process (their wire time subtracted), the STATUS unpacked, the two wheel-speed
    trackers, the pose propagation, the two super-twisting loops and the COMMAND packed.
    No supervisor, GNSS, PLC health, telemetry or service glue: the floor under a tick,
    in the same run as the real one (the VM's speed moves by up to 2x between runs)."""
    import snap7  # the S7 client, as the adapter's connector opens it

    from tmrctl.firmware.control.estimator import PoseEstimator, WheelSpeedTracker
    from tmrctl.firmware.control.robot import RobotParams
    from tmrctl.firmware.control.speed_loops import SuperTwistingSpeedLoop
    from tmrctl.firmware.devices.encoder.can_card import (
        COUNTS_FRAME,
        STATUS_FRAME,
        crc8_j1850,
        dbc_ids,
    )
    from tmrctl.firmware.devices.encoder.frames import SocketcanFrameReader
    from tmrctl.firmware.devices.plc.blocks import (
        COMMAND_SIZE,
        DB_COMMAND_DEFAULT,
        DB_STATUS_DEFAULT,
        PlcStatus,
        pack_command_into,
        unpack_status_into,
    )
    from tmrctl.firmware.devices.plc.s7 import S7Jobs

    p = RobotParams.from_config(config_mod.load().robot)
    ids = dbc_ids()
    id_counts, id_status = ids["counts"], ids["status"]
    peer = PeerProcess()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    card = ctx.Process(target=bare_card_process, args=(rx.getsockname()[1], stop, rate),
                       daemon=True)
    client = snap7.Client()
    own = array("d")
    try:
        card.start()
        client.connect("127.0.0.1", 0, 1, peer.port)
        client.connection.socket.settimeout(0.05)
        jobs = S7Jobs(client, DB_COMMAND_DEFAULT, DB_STATUS_DEFAULT)
        reader = SocketcanFrameReader(rx)
        trk_l, trk_r = WheelSpeedTracker(), WheelSpeedTracker()
        est = PoseEstimator(p.r, p.b, p.L, has_gyro=False)
        lower_l, lower_r = (SuperTwistingSpeedLoop(p.J, p.mu_w, p.torque_max, p.torque_lag)
                            for _ in range(2))
        cmd, status, buf = PlcCommand(), PlcStatus(), bytearray(COMMAND_SIZE)
        tau_cpr = math.tau / 8192
        count_l = count_r = 0
        pending = None
        clock = FixedRateClock(1.0 / rate)
        pc = time.perf_counter
        freeze_gc()
        end = time.monotonic() + seconds + 1.0
        while True:
            tk = clock.wait()
            if tk.now > end:
                break
            c0 = pc()
            while (frame := reader.recv()) is not None:
                fid, data = frame
                if fid == id_counts:
                    pending = data
                elif fid == id_status and pending is not None:
                    _ts, _seq, _bits, crc, _temp = STATUS_FRAME.unpack(data)
                    if crc8_j1850(pending) == crc:
                        count_l, count_r = COUNTS_FRAME.unpack(pending)
                    pending = None
            w0 = pc()
            unpack_status_into(jobs.read_status(), status)
            w1 = pc()
            dt, t = tk.clamped_dt, tk.now
            w_l = trk_l.update(dt, tau_cpr * count_l)
            w_r = trk_r.update(dt, tau_cpr * count_r)
            est.propagate(t, dt, w_l, w_r, None)
            cmd.torque_l = lower_l.update(t, dt, 10.0, 0.0, w_l)
            cmd.torque_r = lower_r.update(t, dt, 11.0, 0.0, w_r)
            cmd.pc_life = (cmd.pc_life + 1) & 0xFFFF
            cmd.seq += 1
            pack_command_into(buf, cmd)
            w2 = pc()
            jobs.write_command(buf)
            c1 = pc()
            if tk.index > rate:  # the first second is start-up
                own.append((c1 - c0 - (w1 - w0) - (c1 - w2)) * 1e6)
    finally:
        stop.set()
        card.join(5)
        if card.is_alive():
            card.kill()
        client.disconnect()
        rx.close()
        peer.kill()
    return {"n": len(own), "p50": median(list(own)), "p90": pctl(own, 90)}


# ------------------------------------------------------------- 3. reaction, fake clock
def bench_reaction(tmp: Path, trials: int) -> dict:
    res: dict[str, list] = {"enc_zero": [], "enc_stop_state": [], "plc_kill_zero": [],
                            "plc_kill_fault": [], "plc_hang_zero": [], "plc_hang_fault": []}
    rnd = random.Random(1)
    peer = PeerProcess()
    try:
        for _ in range(trials):
            m = FakeClockService(peer.port)
            try:
                m.bring_up_running(200 + rnd.randrange(100))
                m.frames_on = False  # the last fresh frame went out with the previous tick
                z, s = m.ticks_to_zero()
                res["enc_zero"].append(z)
                res["enc_stop_state"].append((s, m.svc.sup.state.name))
            finally:
                m.close()
    finally:
        peer.kill()
    for _ in range(trials):
        peer = PeerProcess()
        try:
            for how in ("hang", "kill"):
                m = FakeClockService(peer.port)
                try:
                    m.bring_up_running(200 + rnd.randrange(100))
                    if how == "hang":
                        peer.pause()
                    else:
                        peer.kill()
                    z, s = m.ticks_to_zero()
                    res[f"plc_{how}_zero"].append(z)
                    res[f"plc_{how}_fault"].append(s)
                finally:
                    m.close()
                if how == "hang":
                    peer.resume()
        finally:
            peer.kill()
    return res


def plc_watchdog_exact(watchdog_s: float = 0.05, cycle_s: float = 0.001,
                       trials: int = 5) -> list[float]:
    """PlcProgram at a fixed scan cycle: last life-counter change -> torque output 0 (s)."""
    out = []
    for trial in range(trials):
        prog = PlcProgram(watchdog_s=watchdog_s)
        cmd = PlcCommand()
        cmd.enable = cmd.brake_release = True
        cmd.torque_l = cmd.torque_r = 3.0
        t = 100.0 + trial * cycle_s / trials  # different phases of the scan grid
        for k in range(300):  # life moving; reset pulse at the start
            cmd.pc_life = (cmd.pc_life + 1) & 0xFFFF
            cmd.reset_faults = 5 <= k < 50
            prog.scan(t, cmd)
            t += cycle_s
        assert prog.torque_out_l == 3.0, "the program did not enable"
        t_change = prog.life_change_t
        while prog.torque_out_l != 0.0:
            prog.scan(t, cmd)
            t += cycle_s
        out.append(prog.last_scan_t - t_change)
    return out


def plc_watchdog_real(tmp: Path, trials: int = 5) -> dict:
    """The S7 peer process: stop writing the command -> status shows the drives cut (s)."""
    peer = PeerProcess()
    plc = create("plc", "s7", host="127.0.0.1", port=peer.port, timeout_s=0.02)
    cut, torque0 = [], []
    try:
        plc.configure()
        plc.activate()
        deadline = time.monotonic() + 10
        while not plc.link_up and time.monotonic() < deadline:
            plc.read(time.monotonic())
            time.sleep(0.01)
        for _ in range(trials):
            cmd = plc.command
            cmd.enable = cmd.brake_release = True
            cmd.torque_l = cmd.torque_r = 3.0
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.6:  # 500 Hz writes; reset pulse 20..120 ms
                el = time.monotonic() - t0
                cmd.reset_faults = 0.02 <= el < 0.12
                plc.write(time.monotonic())
                t_last = time.monotonic()  # this command write has completed
                plc.read(time.monotonic())
                time.sleep(0.002)
            st = plc.status
            if not (st.enabled and st.torque_l == 3.0):
                raise RuntimeError(f"PLC peer did not enable: flags {st.flags:#x}")
            t_cut = t_zero = math.nan
            while time.monotonic() - t_last < 1.0:
                plc.read(time.monotonic())
                now = time.monotonic()
                st = plc.status
                if t_cut != t_cut and not st.enabled and st.watchdog_tripped:
                    t_cut = now
                if st.torque_l == 0.0:
                    t_zero = now
                    break
                time.sleep(0.0002)
            cut.append(t_cut - t_last)
            torque0.append(t_zero - t_last)
    finally:
        plc.deactivate()
        plc.cleanup()
        peer.kill()
    return {"cut": cut, "torque0": torque0}


# ------------------------------------------------------------------------- reporting
def row(name: str, value: float, unit: str, target: float, le: bool, base: float,
        base_name: str) -> None:
    tol = 1e-9 * abs(target)  # float sums of scan times: 50 ms may be 50.000000001 ms
    ok = (value <= target + tol) if le else (value >= target - tol)
    if value != value:
        ok = False
    ratio = f"x{value / base:6.2f}" if base and base == base else "      "
    print(f"  {name:44} {value:10.3f} {unit:5} target <= {target:<8g} "
          f"{'MEETS' if ok else 'MISSES':6}  {ratio} vs {base_name}"
          + (f" ({base:.3g})" if base == base else ""))


def report_timing(timing: dict[float, dict[str, list[dict]]]) -> None:
    print("\nLoop timing (service subprocess vs S7 peer process; medians over repeats)")
    for rate, runs in timing.items():
        b, on, off = runs["baseline"], runs["on"], runs["off"]
        b_share = median([r["overrun_share"] for r in b])
        b_p50 = median([r["lateness_p50_us"] for r in b])
        on_share = median([r["overrun_share"] for r in on])
        on_p50 = median([r["lateness_p50_us"] for r in on])
        off_share = median([r["overrun_share"] for r in off])
        off_p50 = median([r["lateness_p50_us"] for r in off])
        on_p99 = median([r["lateness_p99_us"] for r in on])
        tag = f"{rate:.0f} Hz"
        print(f" {tag}: realtime: {on[0].get('realtime', '?')}; baseline: "
              f"{b[0].get('realtime', '?')}")
        row(f"{tag} overrun share, logging on [%]", 100 * on_share, "%",
            100 * TARGETS["overrun_share"], True, 100 * b_share, "empty loop")
        row(f"{tag} overrun share, logging off [%]", 100 * off_share, "%",
            100 * TARGETS["overrun_share"], True, 100 * b_share, "empty loop")
        row(f"{tag} lateness p50, logging on", on_p50, "us", TARGETS["lateness_p50_us"],
            True, b_p50, "empty loop")
        row(f"{tag} lateness p50, logging off", off_p50, "us", TARGETS["lateness_p50_us"],
            True, b_p50, "empty loop")
        row(f"{tag} p50 lateness ratio on/off", on_p50 / off_p50, "x", TARGETS["log_ratio"],
            True, math.nan, "(p50s are 12 %-wide histogram bins: ratios step by 1.12)")
        # the service's own statistics: work minus the PLC round trips, as deployed
        own_on = median([r["own_p50_us"] for r in on])
        own_off = median([r["own_p50_us"] for r in off])
        row(f"{tag} tick own work p50, logging on", own_on, "us", TARGETS["tick_work_us"],
            True, own_off, "logging off")
        halt = runs["halt"]
        own_halt = median([r["own_p50_us"] for r in halt])
        row(f"{tag} ... idle CPUs halting (no latency request)", own_halt, "us",
            TARGETS["tick_work_us"], True, own_on, "with the request")
        print(f"  {tag} without the request: overruns "
              f"{100 * median([r['overrun_share'] for r in halt]):.3f} %, lateness p50 "
              f"{median([r['lateness_p50_us'] for r in halt]):.0f} us; realtime: "
              f"{halt[0].get('realtime', '?')}")
        free = runs["free"]
        row(f"{tag} ... not pinned (package defaults)",
            median([r["own_p50_us"] for r in free]), "us", TARGETS["tick_work_us"], True,
            own_on, "pinned")
        print(f"  {tag} placement of the runs above: {' '.join(SHIPPED_SETS) or 'none'} "
              "(the shipped example config's)")
        print(f"  {tag} own work p99 {median([r['own_p99_us'] for r in on]):.0f} us; PLC "
              f"wire p50 {median([r['wire_p50_us'] for r in on]):.0f} us a tick (service "
              "status, whole run, 12 %-wide bins)")
        print(f"  {tag} lateness p99 on {on_p99:.0f} us (baseline "
              f"{median([r['lateness_p99_us'] for r in b]):.0f} us); final states "
              f"{sorted({r['state'] for r in on + off})}; exit codes "
              f"{sorted({r['exit'] for r in on + off})}; telemetry dropped "
              f"{[r['telemetry_dropped'] for r in on]}")
        lt = on[-1].get("log_timing") or {}
        if lt:
            print(f"  {tag} MCAP /timing (last): work p50 {lt.get('cost_total_p50_us', 0):.0f}"
                  f" us p99 {lt.get('cost_total_p99_us', 0):.0f} us (incl. PLC wire), read "
                  f"{lt.get('cost_read_us', 0):.0f} us, write {lt.get('cost_write_us', 0):.0f}"
                  f" us; /tick messages {on[-1].get('log_ticks')} for {on[-1]['ticks']} ticks")


def report_tick(tick: dict, base: dict, halt: dict, held: str) -> None:
    print("\nOne inner tick's own work, in-process at 500 Hz (S7 wire time subtracted)")
    print(f"    the service's CPU latency request held ({held}) for all below but the "
          "second line")
    run, idle = tick["RUNNING"], tick["ARMED"]
    row("tick own work p50, circle RUNNING", run["own"]["p50"], "us",
        TARGETS["tick_work_us"], True, idle["own"]["p50"], "ARMED idle tick")
    h = halt["RUNNING"]["own"]["p50"]
    row("... idle CPUs halting (no latency request)", h, "us", TARGETS["tick_work_us"],
        True, run["own"]["p50"], "with the request")
    print(f"    frames read by: {tick['reader']}; baseline run with {base['reader']}: own "
          f"work p50 {base['RUNNING']['own']['p50']:.1f} us (x "
          f"{run['own']['p50'] / base['RUNNING']['own']['p50']:.2f}), CAN receive p50 "
          f"{base['RUNNING']['can_recv']['p50']:.1f} us")
    own_firmware = [o - c for o, c in zip(tick["own_raw"], tick["can_raw"], strict=True)]
    print(f"    own work minus the CAN receive: p50 {median(own_firmware):.1f} us; the "
          f"receive itself p50 {run['can_recv']['p50']:.1f} us (udp_multicast, the "
          "socketcan stand-in)")
    for k in ("read", "update", "write"):
        print(f"    {k:7} p50 {run[k]['p50']:6.1f} us  p90 {run[k]['p90']:6.1f}  p99 "
              f"{run[k]['p99']:6.1f}   (idle p50 {idle[k]['p50']:.1f})")
    print(f"    own     p90 {run['own']['p90']:.1f} us  p99 {run['own']['p99']:.1f} us over "
          f"{run['own']['n']} ticks; S7 write+read wire p50 {run['rtt']['p50']:.0f} us p99 "
          f"{run['rtt']['p99']:.0f} us; end state {tick['final_state']}, tracking error "
          f"{tick['tracking_error_m'] * 100:.1f} cm")


def report_bare(bare: dict, tick: dict) -> None:
    print("\nA bare tick: the essential components alone, paced at 500 Hz (see bench_tick_bare)")
    real = tick["RUNNING"]["own"]["p50"]
    print(f"    own work p50 {bare['p50']:.1f} us, p90 {bare['p90']:.1f} us over {bare['n']} "
          f"ticks; the service's tick above is x {real / bare['p50']:.2f} of it")


def report_warmth(w: dict) -> None:
    print("\nThe same tick warm and cold (fake clock, virtual CAN bus, S7 peer process)")
    for k, v in w.items():
        if not k.endswith("state"):
            print(f"    own work p50 {k:24} {v:6.1f} us   (state {w[k + ' state']})")


def report_reaction(rx: dict, exact: list[float], real: dict, stale_ticks: int) -> None:
    print("\nReaction to a lost device (fake clock, exact; medians over trials)")
    enc = [z for z in rx["enc_zero"] if z > 0]
    enc_med = median(enc) if len(enc) == len(rx["enc_zero"]) else math.nan
    row("stale encoders: first missing frame -> zero T", enc_med - 1, "ticks",
        TARGETS["reaction_ticks"], True, stale_ticks, "encoder_stale_ticks")
    print(f"    = {enc_med:.0f} ticks after the last fresh frame (trials {rx['enc_zero']};"
          f" state then {sorted({s[1] for s in rx['enc_stop_state']})})")
    for how, what in (("kill", "PLC peer killed"), ("hang", "PLC peer hung (SIGSTOP)")):
        z = rx[f"plc_{how}_zero"]
        zm = median(z) if all(v > 0 for v in z) else math.nan
        row(f"{what} -> zero T", zm, "ticks", TARGETS["reaction_ticks"], True, 1,
            "the next tick")
        print(f"    trials {z}; supervisor left RUNNING after {rx[f'plc_{how}_fault']} ticks "
              f"(FAULT once no exchange worked for plc.link_grace)")
    wd = TARGETS["plc_watchdog_s"]
    row("PLC program: life counter stops -> T out 0", median(exact) * 1e3, "ms", wd * 1e3,
        True, wd * 1e3, "watchdog")
    print(f"    exact, 1 ms scans: {[round(x * 1e3, 3) for x in exact]} ms "
          "(from the scan that saw the last change)")
    row("S7 peer process: last write -> drives cut", median(real["cut"]) * 1e3, "ms",
        wd * 1e3, True, wd * 1e3, "watchdog")
    print(f"    across processes: cut {[round(x * 1e3, 1) for x in real['cut']]} ms, measured "
          f"torque 0 {[round(x * 1e3, 1) for x in real['torque0']]} ms (status polled "
          "at ~0.3 ms; the PLC sees the last change at its next 1 ms scan)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", type=float, nargs="?", default=20.0,
                    help="duration of each loop-timing run (s)")
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--repeat", type=int, default=1, help="timing runs per configuration")
    ap.add_argument("--tick-seconds", type=float, default=10.0,
                    help="RUNNING time of the in-process tick-cost run (s)")
    ap.add_argument("--trials", type=int, default=5, help="reaction trials")
    ap.add_argument("--service-set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the timing runs' service, e.g. "
                         "service.cpu=1 (repeatable)")
    ap.add_argument("--plc-rt-priority", type=int, default=75,
                    help="SCHED_FIFO priority of the S7 peer's client threads in the timing "
                         "runs, below the service's 80 (a PLC answers promptly; 0: normal)")
    ap.add_argument("--only", default="timing,tick,reaction",
                    help="comma list of: timing, tick, reaction")
    ap.add_argument("--baseline-child", nargs=2, type=float, metavar=("RATE", "SECONDS"),
                    help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.baseline_child:
        baseline_child(*a.baseline_child)
        return 0
    parts = set(a.only.split(","))
    SERVICE_SETS.extend(a.service_set)
    cfg = config_mod.load()
    tmp = Path(tempfile.mkdtemp(prefix="bench_service_"))
    print(f"bench_service: {os.cpu_count()} CPUs, python {sys.version.split()[0]}, "
          f"host {socket.gethostname()}; {a.seconds:g} s per timing run; load average "
          f"{os.getloadavg()[0]:.2f} (other processes share this machine)", flush=True)
    try:
        timing = tick = rx = None
        if "timing" in parts:
            print(f"loop timing runs (S7 peer's client threads: "
                  f"{f'SCHED_FIFO {a.plc_rt_priority}' if a.plc_rt_priority else 'normal'}"
                  " where allowed):", flush=True)
            timing = bench_timing(tmp, a.seconds, a.rates, a.repeat, cfg.robot,
                                  a.plc_rt_priority)
        if "tick" in parts:
            print("tick cost run ...", flush=True)
            tick_halt = bench_tick_cost(tmp, a.tick_seconds)  # the kernel's idle as it is
            # then as the service runs (service.realtime)
            held = setup_realtime(None, False, None,
                                  configured_cpu_latency(cfg.service.cpu_latency_us))
            try:
                tick = bench_tick_cost(tmp, a.tick_seconds)
                tick_base = bench_tick_cost(tmp, a.tick_seconds, direct=False)
                warmth = bench_tick_warmth()
                bare = bench_tick_bare()
            finally:
                release_cpu_latency()
        if "reaction" in parts:
            print("reaction trials ...", flush=True)
            rx = bench_reaction(tmp, a.trials)
            exact = plc_watchdog_exact(cfg.plc.watchdog, trials=a.trials)
            real = plc_watchdog_real(tmp, a.trials)
        if timing:
            report_timing(timing)
        if tick:
            report_tick(tick, tick_base, tick_halt, held.describe())
            report_bare(bare, tick)
            report_warmth(warmth)
        if rx:
            report_reaction(rx, exact, real, cfg.safety.encoder_stale_ticks)
        print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
