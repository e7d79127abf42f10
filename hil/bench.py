"""`tmrctl hil`: the hardware-in-the-loop bench.

The simulated robot (terrain or prescribed-slip plant, stepped at sim.plant_rate >= 1 kHz)
sits behind emulated devices that speak the robot's real protocols on loopback:

- the PLC (S7 via a real snap7 server, or Modbus TCP), running the PLC program of
  docs/plc/tmrctl_plc.scl (life-counter watchdog, enable, e-stop, clamp); its torque
  outputs drive the plant, whose drives add their own lag and limit;
- the encoder counter card on a CAN bus (python-can udp_multicast): counts computed from
  the plant's sprocket angles (8192 counts/rev, 32-bit wrap, card timestamp), and the gyro;
- the u-blox receiver on a pty: NMEA GGA/RMC/VTG/GST (dual-antenna heading as UBX-NAV-RELPOSNED,
  or HDT while that is not configured)
  at the GNSS rate, with the simulator's RTK noise and latency, around the configured
  origin.

Time is real by default: the bench runs on its own fixed-rate clock. In lockstep the
bench drives the service tick by tick over a Unix socket (tmrctl.firmware.runtime.lockstep).

The bench prints where each device listens and writes it to ``endpoints.json`` in its
workdir, and beside it ``service.toml``: the bench's own config with the device keys
pointed at the bench, which ``tmrctl run --config service.toml`` takes as it is. It binds
127.0.0.1 only. Ports are fixed when ``bench.plc_port`` / ``bench.can_port`` are set (0:
ephemeral), and the GNSS pty is reached through a fixed symlink (``bench.gnss_link``,
default ``workdir/gnss``), so a restarted bench comes back where the service expects it
and the service's adapters reconnect by themselves.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.args import output_dir_problem, output_file_problem, seconds
from tmrctl.firmware.config import Config
from tmrctl.firmware.devices.encoder.frames import open_bus
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.runtime.timing import FixedRateClock
from tmrctl.hil import sim
from tmrctl.hil.bench_api import (  # noqa: F401 - the bench's API, also from here
    CAN_GROUP,
    FAULTS,
    LOCKSTEP_INERT,
    NTRIP_FAULTS,
    BenchError,
    Fault,
    check_faults,
    service_overrides,
)
from tmrctl.hil.benchtiming import BenchTiming
from tmrctl.hil.lockstep import BenchLockstep
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator
from tmrctl.hil.peers.encoder.card_clock import CardClock
from tmrctl.hil.peers.gnss import nmea as nmea_emitter
from tmrctl.hil.peers.gnss.f9p import F9pEmulator
from tmrctl.hil.peers.gnss.ntrip_caster import BenchCaster
from tmrctl.hil.peers.gnss.pty import PtyGnss
from tmrctl.hil.peers.gnss.rtcm_base import BaseStation
from tmrctl.hil.peers.plc.program import PlcProgram
from tmrctl.hil.plant import LiftedPlant
from tmrctl.hil.sensors import GnssFixSim, SimSensors
from tmrctl.hil.truthlog import TruthWriter


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Bench:
    """The simulated robot behind its emulated devices."""

    def __init__(self, cfg: Config, faults: list[Fault] | None = None,
                 lockstep: bool = False, workdir: str | None = None) -> None:
        self.cfg = cfg
        self.faults = faults or []
        self.lockstep = lockstep
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="tmrctl-hil-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        try:
            self.scenario = sim.build(cfg)
        except sim.ScenarioError as e:
            raise BenchError(str(e)) from None
        self.plant = self.scenario.plant
        if cfg.sim.lifted:  # on stands: the torque test of tmrctl commission
            pl = self.plant
            self.plant = LiftedPlant(pl.p, pl.terrain, pl.x, pl.y, pl.phi)
        self.sensors = SimSensors(cfg.sensors, cfg.robot.counts_per_rev, cfg.sim.seed)
        g = cfg.gnss
        self.ltp = LocalTangentPlane(g.origin_lat, g.origin_lon, g.origin_h)
        self.inner_dt = 1.0 / cfg.controller.inner_rate
        self.nsub = max(1, math.ceil(cfg.sim.plant_rate * self.inner_dt - 1e-9))
        # the card on its own clock (hil/cardclock.py), or one cycle latched with each tick
        rate = cfg.sim.encoder_rate
        self.card = CardClock(rate) if rate > 0 else None
        self.plc_kind = cfg.plc.interface
        self.peer: Any = None
        self.bus: can.BusABC | None = None
        self.emu: EncoderCardEmulator | None = None
        self.pty: PtyGnss | None = None
        sm = cfg.sim
        self.f9p = F9pEmulator(
            corrections="port" if sm.gnss_corrections == "ntrip" else "radio",
            float_after_s=sm.rtk_float_after, dgps_after_s=sm.rtk_dgps_after,
            single_after_s=sm.rtk_single_after, converge_s=sm.rtk_converge,
            factory_default=sm.gnss_receiver == "factory", seed=sm.seed + 7)
        self._pty_thread: threading.Thread | None = None
        self.caster: BenchCaster | None = None
        if sm.gnss_corrections != "ntrip":
            bad = [f.name for f in self.faults if f.name in NTRIP_FAULTS]
            if bad:
                raise BenchError(f"--fault {bad[0]} needs the bench's NTRIP caster: "
                                 'set sim.gnss_corrections="ntrip"')
        self.can_port = 0
        self.enc_samples = 0
        self._enc_cycles = 0
        self.gnss_epochs = 0
        self.t = 0.0
        self.running = False
        self.plc_dead = False
        self.truth: TruthWriter | None = None  # stream_truth(): rows go to disk as they come
        self.timing = BenchTiming(self.inner_dt, cfg.sim.bench_max_late,
                                  cfg.sim.bench_late_share)
        self._measure = False  # real time: the bench times its own emissions
        svc_prio = cfg.service.rt_priority
        self.rt_priority = max(1, svc_prio - 10)  # plant and emulators: below the service
        self.rt_report = ""
        self.t0_monotonic = math.nan
        self.stopped_by = ""
        self.ticks = 0  # lockstep ticks the service completed
        self.loop_wall_s = math.nan  # wall time of the lockstep loop
        self._utc0 = 36000.0  # 10:00:00 UTC at bench t = 0

    # ----------------------------------------------------------------- devices
    def start(self) -> dict[str, Any]:
        """Open every device; returns the endpoints (also written to endpoints.json)."""
        prog = PlcProgram(watchdog_s=self.cfg.plc.watchdog,
                          torque_limit_nm=self.cfg.robot.torque_max)
        prog.dc_bus_v = 48.0
        if self.plc_kind == "s7":
            from tmrctl.hil.peers.plc.s7 import S7Peer

            self.peer = S7Peer(prog, port=self.cfg.bench.plc_port, drive=self._drive)
            # real time: answer promptly, below the service's control thread. Lockstep:
            # above it, so that pipelined jobs (plc.one_exchange) are both answered
            # before the service runs again: one hand-over each way instead of two
            svc_prio = self.cfg.service.rt_priority
            self.peer.rt_priority = (min(99, svc_prio + 5) if self.lockstep
                                     else max(1, svc_prio - 5))
            self.peer.start()
        else:
            from tmrctl.hil.peers.plc.modbus import ModbusPeer

            self.peer = ModbusPeer(prog, port=self.cfg.bench.plc_port,
                                   drive=self._drive).start()
        if self.lockstep:
            self.peer.frozen = True
        self.can_port = self.cfg.bench.can_port or free_udp_port()
        # confined to loopback: the group joined on lo, TTL 0 (can_frames.open_bus)
        self.bus = open_bus("udp_multicast", CAN_GROUP, {"port": self.can_port})
        wrap = any(f.name == "counter-wrap" for f in self.faults)
        rev = self.cfg.sim.encoder_reversed  # a miswired encoder, for tmrctl commission
        self.emu = EncoderCardEmulator(self.bus, counts_offset=(2**31 - 2000) if wrap else 0,
                                       sign_l=-1 if rev == "left" else 1,
                                       sign_r=-1 if rev == "right" else 1)
        self.pty = PtyGnss()
        self.gnss_link = self._link_pty(self.pty.port)
        self._pty_thread = threading.Thread(target=self._serve_pty, name="bench-f9p-rx",
                                            daemon=True)
        self._pty_thread.start()
        if self.cfg.sim.gnss_corrections == "ntrip":
            g = self.cfg.gnss
            base = BaseStation(g.origin_lat, g.origin_lon, g.origin_h,
                               seed=self.cfg.sim.seed)
            self.caster = BenchCaster(base, rate=self.cfg.sim.ntrip_rate,
                                      position=(g.origin_lat, g.origin_lon))
        ep = self.endpoints()
        (self.workdir / "endpoints.json").write_text(json.dumps(ep, indent=2) + "\n")
        write_service_toml(self.workdir / "service.toml", self.cfg, ep)
        return ep

    def _link_pty(self, port: str) -> str:
        """Group and mode of the pty as configured (the service runs as its own user),
        and a fixed symlink to it (the pty's name changes when the bench restarts)."""
        b = self.cfg.bench
        try:
            mode = int(b.pty_mode, 8)
        except ValueError:
            raise BenchError(f"bench.pty_mode: got {b.pty_mode!r}; allowed: an octal "
                             "mode such as \"0660\"") from None
        try:
            if b.pty_group:
                import grp

                os.chown(port, -1, grp.getgrnam(b.pty_group).gr_gid)
            os.chmod(port, mode & 0o777)
        except (KeyError, OSError) as e:
            raise BenchError(f"bench.pty_group/pty_mode on {port}: {e}") from None
        link = Path(b.gnss_link or self.workdir / "gnss")
        tmp = link.with_name(link.name + ".new")
        try:
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            os.symlink(port, tmp)
            os.replace(tmp, link)  # atomic: the service never sees no link
        except OSError as e:
            raise BenchError(f"bench.gnss_link {link}: {e}") from None
        return str(link)

    def _serve_pty(self) -> None:
        """What the service writes to the receiver (UBX configuration, RTCM3), in bench
        time; answers (ACK/NAK) go back on the same port. Runs until close()."""
        pty = self.pty
        while pty is not None and not pty.closed:
            data = pty.receive(0.05)
            if data:
                answer = self.f9p.feed(data, self.t)
                if answer and not pty.closed:
                    pty.send_bytes(answer)

    def endpoints(self) -> dict[str, Any]:
        return {"plc": {"interface": self.plc_kind, "host": "127.0.0.1",
                        "port": self.peer.port},
                "encoder": {"interface": "udp_multicast", "channel": CAN_GROUP,
                            "port": self.can_port},
                "gnss": {"port": self.gnss_link if self.pty else "",
                         "pty": self.pty.port if self.pty else ""},
                "lockstep": str(self.workdir / "bench.sock") if self.lockstep else "",
                **({"ntrip": {"host": "127.0.0.1", "port": self.caster.port,
                              "mountpoint": self.caster.mountpoint}} if self.caster else {})}

    def close(self) -> None:
        """Release every device; safe on every exit path."""
        self.running = False
        for closer in (lambda: self.peer and self.peer.stop(),
                       lambda: self.bus and self.bus.shutdown(),
                       lambda: self.pty and self.pty.close(),
                       lambda: self.caster and self.caster.close(),
                       lambda: self._pty_thread and self._pty_thread.join(1.0)):
            try:
                closer()
            except Exception:  # noqa: BLE001 - close the rest whatever happens
                pass
        self.peer = self.bus = self.pty = None

    # ----------------------------------------------------------------- physics
    def _drive(self, program: PlcProgram, t: float) -> None:
        """Drive model seen by the PLC: measured torques and speeds from the plant."""
        p = self.plant
        program.meas_torque_l, program.meas_torque_r = p.T_l, p.T_r
        program.meas_speed_l, program.meas_speed_r = p.w_l, p.w_r

    def _torques(self) -> tuple[float, float]:
        prog = self.peer.program
        # spring-applied brakes: held whenever the PLC does not release them (or is dead)
        self.plant.brake = self.plc_dead or prog.brake_engaged
        if self.plc_dead or not prog.drive_enable:
            return 0.0, 0.0
        return prog.torque_out_l, prog.torque_out_r

    def _faulty(self, name: str) -> bool:
        if not self.faults:
            return False
        t = self.t
        return any(f.name == name and f.active(t) for f in self.faults)

    def _apply_faults(self) -> None:
        peer = self.peer
        peer.estop = self._faulty("estop")
        peer.slow_s = 0.03 if self._faulty("plc-slow") else 0.0
        kill = self._faulty("plc-kill")
        if kill and not self.plc_dead and hasattr(peer, "kill"):
            peer.kill()
            self.plc_dead = True
        elif not kill and self.plc_dead:
            peer.restart()
            if self.lockstep:
                peer.frozen = True
            self.plc_dead = False
        self.emu.silence = self._faulty("can-silence")
        if self.caster is not None:
            self.caster.set_down(self._faulty("ntrip-down"))
            self.caster.garbage = self._faulty("rtcm-garbage")

    def publish_sensors(self) -> None:
        """Encoder (and gyro) frames now (unless the card runs on its own clock); a GNSS
        epoch when one is delivered."""
        p = self.plant
        if self.card is None:
            self._card_cycle(self.t, p.theta_l, p.theta_r)
        if self.caster is not None:
            self.caster.tick(self.t)
        fix = self.sensors.gnss(self.t, p)
        if fix is not None:
            self._send_fix(fix)

    def _card_cycle(self, t: float, theta_l: float, theta_r: float) -> None:
        """One cycle of the encoder card latched at ``t`` (bench time) and these angles."""
        emu = self.emu
        # encoder-loss: every other cycle is lost on the wire (by cycle number: counting
        # delivered samples instead would stop advancing and lose every cycle)
        self._enc_cycles += 1
        lost = self._faulty("encoder-loss") and (self._enc_cycles % 2 == 0)
        if lost:
            emu.drop_next(1)
        if self._faulty("encoder-dup"):
            emu.duplicate_next(1)
        gyro = self.sensors.gyro(self.plant)
        if not emu.silence:
            emu.publish(t, theta_l, theta_r, gyro)
            if self._measure:
                self.timing.can_sent(time.monotonic())
            if not lost:
                self.enc_samples += 1
        elif self._measure:
            self.timing.can_paused()

    def _send_fix(self, fix: GnssFixSim) -> None:
        if self._faulty("gnss-silence"):
            return
        f9p = self.f9p
        if not f9p.due(fix.t_meas):  # the receiver's own navigation rate
            return
        forced = None
        if self._faulty("gnss-float"):
            forced = Quality.FLOAT
        if self._faulty("gnss-single"):
            forced = Quality.SINGLE
        sol = f9p.solution(self.t, forced)
        e, n = fix.east + sol.err_east, fix.north + sol.err_north
        if self._faulty("gnss-jump"):
            e += 1.0
        lat, lon, h = self.ltp.to_geodetic(e, n, 0.0)
        speed = math.hypot(fix.v_east, fix.v_north)
        noise = max(self.cfg.sensors.gnss_noise, sol.sigma)
        sf = nmea_emitter.SimFix(
            t_utc=self._utc0 + fix.t_meas, lat_deg=lat, lon_deg=lon, height=h,
            quality=sol.quality, std_east=noise, std_north=noise, std_up=2 * noise,
            speed_mps=speed,
            course_rad=math.atan2(fix.v_north, fix.v_east) if speed > 0.05 else None,
            heading_rad=fix.heading, diff_age=sol.diff_age, diff_station=sol.station)
        lines = f9p.sentences(sf)
        if self._faulty("gnss-garbage"):
            lines = [nmea_emitter.corrupt_checksum(ln) for ln in lines]
            self.pty.send_bytes(nmea_emitter.garbage(64, int(self.t * 1000)))
            self.pty.send_lines(lines)
            return
        self.pty.send_lines(lines)
        if self._measure:
            self.timing.nmea_sent(time.monotonic() - self.t0_monotonic - fix.t_arrival)
        self.gnss_epochs += 1

    def step_plant(self, dt: float) -> None:
        T_l, T_r = self._torques()
        sub = dt / self.nsub
        if self.card is not None:  # the card's cycles fall between the ticks
            for i in range(self.nsub):
                self._plant_step(self.t + i * sub, sub, T_l, T_r)
            return
        for _ in range(self.nsub):
            self.plant.step(sub, T_l, T_r)

    def _plant_step(self, t: float, h: float, T_l: float, T_r: float) -> None:
        """One plant step from bench time t, with the card cycles latched within it."""
        p = self.plant
        before = (p.theta_l, p.theta_r)
        p.step(h, T_l, T_r)
        self.card.span(t, before, t + h, (p.theta_l, p.theta_r), self._card_cycle)

    def stream_truth(self, path: Path) -> None:
        """Stream the true plant state to ``path`` (.npz at the end; OSError now if the
        file cannot be created)."""
        self.truth = TruthWriter(path)

    def record_truth(self) -> None:
        p, tr = self.plant, self.truth
        if tr is not None:  # the order of truthlog.FIELDS
            tr.append((self.t, p.x, p.y, p.phi, p.w_l, p.w_r, p.s_l, p.s_r, p.T_l, p.T_r,
                       p.theta_l, p.theta_r))

    # ----------------------------------------------------------------- running
    def run_lockstep(self, duration: float, service_sock: str) -> None:
        """Drive the service tick by tick until duration, STOP, or the service is gone."""
        ls = BenchLockstep(service_sock, str(self.workdir / "bench.sock"))
        try:
            if not ls.wait_for_service():
                self.stopped_by = "service never opened its lockstep socket"
                return
            self.running = True
            n = int(round(duration / self.inner_dt))
            w0 = time.perf_counter()
            for k in range(n):
                if not self.running:
                    break
                self.t = k * self.inner_dt
                self._apply_faults()
                self.publish_sensors()
                self.record_truth()
                if not ls.step(k, self.t, self.enc_samples, self.gnss_epochs):
                    self.stopped_by = f"service stopped answering at t={self.t:.3f}"
                    break
                if not self.plc_dead:
                    self.peer.scan(self.t)
                self.step_plant(self.inner_dt)
                self.ticks += 1
            else:
                self.stopped_by = "duration"
            self.loop_wall_s = time.perf_counter() - w0
            ls.stop()
        finally:
            ls.close()

    def run_realtime(self, duration: float) -> None:
        """Run on the bench's own clock at the plant rate until duration or a signal."""
        dt_p = self.inner_dt / self.nsub
        from tmrctl.firmware.runtime.realtime import setup_realtime

        # below the service's control thread, above everything at normal priority
        self.rt_report = setup_realtime(priority=self.rt_priority).describe()
        clock = FixedRateClock(dt_p)
        enc_every = self.nsub  # encoder frames at the inner rate
        self.running = True
        self._measure = True
        timing = self.timing
        k = 0
        t0 = None
        plant_t = 0.0  # the time the plant has been integrated to
        try:
            while self.running:
                tk = clock.wait()
                if tk is None:
                    break
                if t0 is None:
                    t0 = tk.now
                    self.t0_monotonic = t0
                else:
                    timing.plant_step(tk.lateness, tk.skipped, dt_p)
                    # the plant up to now first: the card latches the counts at the
                    # time it stamps them (docs/realtime.md)
                    plant_t += self._advance_plant(plant_t, tk.now - t0 - plant_t, dt_p)
                self.t = tk.now - t0
                if self.t >= duration:
                    self.stopped_by = "duration"
                    break
                if k % enc_every == 0:
                    self._apply_faults()
                    self.publish_sensors()
                    self.record_truth()
                k += 1
        finally:
            clock.close()

    def _advance_plant(self, t: float, elapsed: float, dt_p: float) -> float:
        """Integrate the plant over the wall time since its last step (steps of at most
        2 plant periods), so that its angles are those of the time the card stamps; a
        stall of more than 50 periods is caught up to that much only. Returns the time
        integrated."""
        if elapsed <= 0.0:
            return 0.0
        n = min(50, math.ceil(elapsed / (2.0 * dt_p) - 1e-9))
        h = min(elapsed / n, 2.0 * dt_p)
        T_l, T_r = self._torques()
        if self.card is not None:
            for i in range(n):
                self._plant_step(t + i * h, h, T_l, T_r)
        else:
            step = self.plant.step
            for _ in range(n):
                step(h, T_l, T_r)
        return n * h if n * h < elapsed else elapsed

    def save_truth(self) -> str:
        """Finish the truth stream (the .npz); "" or why it could not be written."""
        if self.truth is None:
            return ""
        self.truth.finish(self.t0_monotonic)
        return self.truth.error

    def gnss_report(self) -> dict[str, Any]:
        """The emulated receiver's and caster's story: configuration, quality changes,
        corrections received (good, corrupt), what the caster sent."""
        f = self.f9p
        out: dict[str, Any] = {
            "acks": f.acks, "naks": f.naks, "rate_ms": f.config["CFG_RATE_MEAS"],
            "highprec": f.highprec,
            "quality_log": [[round(t, 3), q.name.lower()] for t, q in f.quality_log],
            "rtcm_frames": f.corr.frames, "rtcm_corrupt": f.corr.corrupt,
            "rtcm_returns": [round(t, 4) for t in f.corr.returns],
            "rtcm_types": {str(k): v for k, v in sorted(f.corr.types.items())}}
        if self.caster is not None:
            c = self.caster
            out["caster"] = {"epochs": c.epochs, "bytes": c.bytes_sent,
                             "corrupted": c.corrupted, "lost": c.lost}
        return out

    def end_report(self) -> dict[str, Any]:
        """The bench's last stdout line: how it stopped, and its own timing."""
        out = {"stopped": self.stopped_by or "signal", "t": self.t, "ticks": self.ticks,
               "loop_wall_s": self.loop_wall_s, "t0_monotonic": self.t0_monotonic}
        if self._measure:
            out["bench_timing"] = {**self.timing.report(), "rt": self.rt_report}
        out["gnss"] = self.gnss_report()
        return out


def _rt_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{text!r} is not a SCHED_FIFO priority (1..99)")
    return value


def service_config(cfg: Config, ep: dict[str, Any]) -> Config:
    """The service's config for this bench: ``cfg`` with the device keys pointed at the
    bench's endpoints (the rest, e.g. robot, controller and service keys, as given)."""
    changes = {"plc.interface": ep["plc"]["interface"], "plc.host": ep["plc"]["host"],
               "plc.port": ep["plc"]["port"], "encoder.interface": "udp_multicast",
               "encoder.channel": ep["encoder"]["channel"], "encoder.port": ep["encoder"]["port"],
               "gnss.port": ep["gnss"]["port"]}
    if ep.get("lockstep"):
        changes["service.lockstep_socket"] = str(Path(ep["lockstep"]).with_name("svc.sock"))
    try:
        return config_mod.replace(cfg, changes, "bench endpoints")
    except config_mod.ConfigError as e:
        raise BenchError(f"service config: {e.problems[0]}") from None


def write_service_toml(path: Path, cfg: Config, ep: dict[str, Any]) -> None:
    """service.toml beside endpoints.json: ``tmrctl run --config`` takes it as it is."""
    body = config_mod.to_toml(service_config(cfg, ep),
                              header="service config for the HIL bench in this directory "
                              "(written by tmrctl hil)")
    path.write_text(body)


def main(argv: list[str] | None = None) -> int:
    ap = cliargs.ArgumentParser(prog="tmrctl hil", description="the HIL bench")
    ap.add_argument("--config", metavar="FILE.toml", help="bench + service config")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--duration", type=seconds, default=None, help="seconds (default one lap "
                    "plus 5 s)")
    ap.add_argument("--lockstep", action="store_true", help="drive the service tick by tick")
    ap.add_argument("--fault", action="append", default=[], metavar="NAME@T[:DURATION]")
    ap.add_argument("--workdir", metavar="DIR", help="where endpoints.json and sockets go")
    ap.add_argument("--truth", metavar="FILE.npz", help="save the true plant state here")
    ap.add_argument("--cpu", type=int, default=-1, metavar="N",
                    help="pin the bench to CPU N (default: no pinning)")
    ap.add_argument("--rt-priority", type=_rt_priority, metavar="N",
                    help="SCHED_FIFO priority of the plant and emulators (default "
                    "service.rt_priority - 10: below the service's loop)")
    a = ap.parse_args(argv)
    if a.cpu >= 0:
        from tmrctl.firmware.runtime.realtime import pin_to_cpu

        print(f"tmrctl hil: {pin_to_cpu(a.cpu)}", file=sys.stderr)
    try:
        bad = [f"--workdir {output_dir_problem(a.workdir)}"] if a.workdir and \
            output_dir_problem(a.workdir) else []
        if a.truth and output_file_problem(a.truth):
            bad.append(f"--truth {output_file_problem(a.truth)}")
        if bad:  # said now, not after the run
            raise BenchError("\n".join(bad))
        cfg = config_mod.load(a.config, overrides=a.set)
        faults = [Fault.parse(f) for f in a.fault]
        check_faults(faults, a.lockstep)
        bench = Bench(cfg, faults, a.lockstep, a.workdir)
        if a.rt_priority is not None:
            bench.rt_priority = a.rt_priority
        duration = a.duration if a.duration is not None else bench.scenario.duration + 5.0
        if cfg.sim.plant == "prescribed":  # the bench may run past the scenario's end
            sim.check_slip(cfg, duration)
        if a.truth:
            bench.stream_truth(Path(a.truth))
    except OSError as e:
        print(f"tmrctl hil: error: --truth {a.truth}: {e.strerror or e}", file=sys.stderr)
        return 2
    except (config_mod.ConfigError, BenchError, sim.ScenarioError) as e:
        for line in str(e).splitlines():
            print(f"tmrctl hil: error: {line}", file=sys.stderr)
        return 2

    def on_signal(signum: int, frame: Any) -> None:
        bench.running = False
        bench.stopped_by = signal.Signals(signum).name

    prev = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            ep = bench.start()
        except BenchError as e:
            for line in str(e).splitlines():
                print(f"tmrctl hil: error: {line}", file=sys.stderr)
            return 2
        print(json.dumps({"endpoints": ep, "file": str(bench.workdir / "endpoints.json")}),
              flush=True)
        if a.lockstep:
            svc_sock = str(Path(ep["lockstep"]).with_name("svc.sock"))
            bench.run_lockstep(duration, svc_sock)
        else:
            bench.run_realtime(duration)
        end = bench.end_report()
        truth_error = bench.save_truth()
        if truth_error:
            end["truth_error"] = truth_error
            print(f"tmrctl hil: {truth_error}", file=sys.stderr)
        try:
            print(json.dumps(end), flush=True)
        except BrokenPipeError:  # whoever started the bench is gone: the run still ends
            with contextlib.suppress(OSError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    finally:
        bench.close()
        for s, h in prev.items():
            signal.signal(s, h)
        for f in ("endpoints.json", "bench.sock"):
            try:
                os.unlink(bench.workdir / f)
            except OSError:
                pass
    return 0
