"""`tmrctl run`: the robot-side loop service.

One fixed-rate control thread (this process's main thread) runs, every inner tick, as
ros2_control's controller manager does:

    read   encoder card (CAN), PLC status block (S7 or Modbus), newest GNSS fix
    update estimator -> supervisor -> observer + chained controller (when running)
    write  PLC command block (enable, torques, life counter, sequence)

then publishes the tick's telemetry (a few microseconds, never blocking), polls the
operator control socket and pings the systemd watchdog while the loop runs on time
(whatever the robot's state: the watchdog watches the loop). The MCAP recorder
is a separate process (``tmrctl record``) started as a companion; serialising logs in
this process would cost the loop milliseconds through the GIL.

Real-time set-up (SCHED_FIFO for this thread only, mlockall, timer slack, gc.freeze) is
tried and reported at start; the service runs without it. Device threads (GNSS port keeper,
PLC reconnector) are started before SCHED_FIFO is set, so they do not inherit it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from typing import Any

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.args import seconds
from tmrctl.firmware.config import Config
from tmrctl.firmware.control.step import ControlStack
from tmrctl.firmware.devices.base import DeviceError, create_from_config
from tmrctl.firmware.devices.gnss.field import GnssField, check_ntrip_config, configure_at_start
from tmrctl.firmware.io.control_socket import ControlSocketServer
from tmrctl.firmware.io.telemetry import TelemetryPublisher
from tmrctl.firmware.runtime.broadcaster import Broadcaster, shout
from tmrctl.firmware.runtime.lockstep import SocketLockstepClock, stale_socket_problem
from tmrctl.firmware.runtime.operator import Operator
from tmrctl.firmware.runtime.realtime import (
    configured_cpu_latency,
    die_with_parent,
    freeze_gc,
    pin_to_cpu,
    release_cpu_latency,
    setup_realtime,
)
from tmrctl.firmware.runtime.recorder_monitor import RecorderMonitor
from tmrctl.firmware.runtime.robot_io import RobotIO
from tmrctl.firmware.runtime.sdnotify import SdNotifier
from tmrctl.firmware.runtime.timing import FixedRateClock, LoopClock, TimingStats
from tmrctl.firmware.runtime.trajectory_loader import BUILTIN, LoadError, TrajectoryLoader
from tmrctl.firmware.safety.device_health import DeviceMonitor
from tmrctl.firmware.safety.supervisor import (
    Event,
    SafetyLimits,
    Supervisor,
    SupervisorInputs,
)

log = logging.getLogger("tmrctl.run")
_perf_counter = time.perf_counter

def build_devices(cfg: Config, clock: Any = time.monotonic,
                  lockstep: bool = False) -> dict[str, Any]:
    """The hardware components named by the config (DeviceError on a bad one): each
    backend gets its config section as keyword arguments (``create_from_config``).

    In lockstep the wall-clock I/O timeout of the PLC exchange means nothing (simulated
    time stands still while the machine is busy), so it is raised to 0.5 s there."""
    p, robot = cfg.plc, cfg.robot
    if lockstep:
        p = dataclasses.replace(p, timeout=max(p.timeout, 0.5))
    devices = {"plc": create_from_config("plc", p.interface, p),
               "encoder": create_from_config("encoder", "can_card", cfg.encoder,
                                             counts_per_rev=robot.counts_per_rev,
                                             max_wheel_speed=robot.wheel_speed_max)}
    if cfg.gnss.enabled:
        devices["gnss"] = create_from_config("gnss", "nmea_serial", cfg.gnss, clock=clock)
    return devices


def safety_limits(cfg: Config) -> SafetyLimits:
    s = cfg.safety
    return SafetyLimits(encoder_stale_ticks=s.encoder_stale_ticks,
                        gnss_degraded_timeout_s=max(1e-3, s.gnss_degraded_timeout),
                        tracking_error_limit_m=s.tracking_error_limit,
                        torque_saturation_limit_s=s.torque_saturation_limit,
                        controlled_stop_decel=s.controlled_stop_decel,
                        standstill_speed_mps=s.standstill_speed,
                        standstill_hold_s=s.standstill_hold,
                        stop_timeout_s=s.stop_timeout,
                        brake_confirm_s=s.brake_confirm,
                        loop_stall_limit_s=s.loop_stall_limit,
                        max_correction_age_s=s.max_correction_age)


class Service:
    """The loop service: devices, supervisor, control stack, telemetry, operator socket."""

    def __init__(self, cfg: Config, clock: LoopClock | None = None,
                 devices: dict[str, Any] | None = None) -> None:
        self.cfg = cfg
        c = cfg.controller
        self.period = 1.0 / c.inner_rate
        svc = cfg.service
        self.lockstep = clock is None and bool(svc.lockstep_socket)
        if clock is None and not self.lockstep:
            clock = FixedRateClock(self.period)
        self.clock: Any = clock  # lockstep: bound in run(), once the devices listen
        self.now = 0.0  # the loop's clock: monotonic, or simulated time in lockstep
        self._own_devices = devices is None  # configure the receiver only then
        self.field = GnssField(cfg)  # receiver configuration check, NTRIP corrections
        self.devices = (devices if devices is not None
                        else build_devices(cfg, self._now if self.lockstep else time.monotonic,
                                           self.lockstep))
        self.io = RobotIO(cfg, self.devices, self.period, self.lockstep, self.field)
        self.plc = self.io.plc
        self.enc = self.io.enc
        self.gnss = self.io.gnss
        self.monitor = DeviceMonitor(self.devices)
        self._monitor_every = max(1, int(0.1 / self.period))
        self.limits = safety_limits(cfg)
        self.sup = Supervisor(self.limits)
        self.stack = ControlStack(cfg, 0.0, 0.0, 0.0, pose_known=False)
        self.stats = TimingStats(self.period)
        udp = None
        if svc.telemetry_udp:
            host, _, port = svc.telemetry_udp.rpartition(":")
            udp = (host, int(port))
        self._telemetry_args = (svc.telemetry_socket or None, udp)
        self.notifier = SdNotifier()
        self.broadcaster = Broadcaster(cfg, self.io, self.notifier)
        self.ctl: ControlSocketServer | None = None
        self.recorder: subprocess.Popen[bytes] | None = None
        self.recmon = RecorderMonitor("service.record is false" if not svc.record
                                      else "no telemetry socket" if not svc.telemetry_socket
                                      else "recorder not started yet")
        self.operator = Operator(cfg, self.sup, self.stack, self.io, self.broadcaster,
                                 self.monitor, self.field, self._not_recording, self.status)
        self.t0_clock: float | None = None
        self.t = 0.0
        self.stop_requested = False
        self.exit_code = 0
        self._status_every = max(1, int(svc.status_period / self.period))
        self._last_costs = (0.0, 0.0, 0.0, 0.0)
        self._prev_now = math.nan  # clock time of the previous tick
        # a tick more than 3 periods after the previous one is reported as a loop stall
        self._stall_report_s = 3.0 * self.period
        self._stall_event_t = -math.inf
        self.loop_stalls = 0
        self.loop_stall_max_s = 0.0
        self.rt_report = ""
        self.cpu_report = ""  # CPU affinity as set at start (service.cpu)
        self._cpus: set[int] | None = None  # CPUs allowed before pinning (the recorder's)

    # the parts' state under the names the tests, the bench and the tools read
    @property
    def telemetry(self) -> TelemetryPublisher:
        return self.broadcaster.telemetry

    @telemetry.setter
    def telemetry(self, pub: TelemetryPublisher) -> None:
        self.broadcaster.telemetry = pub

    @property
    def sin(self) -> SupervisorInputs:
        return self.io.sin

    @property
    def commission(self) -> Any:
        return self.operator.commission

    @property
    def link_grace(self) -> float:
        return self.io.link_grace

    @property
    def trajectory(self) -> Any:
        return self.operator.trajectory

    @property
    def loader(self) -> TrajectoryLoader:
        return self.operator.loader

    def _now(self) -> float:
        return self.now

    # ------------------------------------------------------------------ start-up
    def start_devices(self) -> None:
        """Configure and activate every device. One that is not there yet (no such CAN
        interface or serial port) is started anyway and retried with back-off by its
        adapter: the service comes up degraded, ``status`` says what is missing, and
        arming waits until it is healthy."""
        if self._own_devices and self.gnss is not None:
            check_ntrip_config(self.cfg)
            port = self.cfg.gnss.port
            if os.path.exists(port):
                configure_at_start(self.cfg)  # before the reader opens the port
            elif self.cfg.gnss.configure:  # degraded start: the port comes later
                log.warning("gnss: %s is not there at start: the receiver is not configured "
                            "over UBX (it runs with its saved configuration when it appears)",
                            port)
        for name, dev in self.devices.items():
            try:
                dev.configure()
                dev.activate()
            except DeviceError as e:
                retry = getattr(dev, "retry_in_background", None)
                if retry is None:
                    raise DeviceError(f"{name}: {e}") from None
                log.warning("device %s not available at start: %s; retrying with back-off",
                            name, e)
                retry(str(e))
        self.monitor.poll(0.0)
        if self._own_devices and self.gnss is not None:
            self.field.start()

    def start_recorder(self, wait: bool = True) -> None:
        """Start the MCAP recorder; ``wait``: until it has bound (else: await_recorder)."""
        svc = self.cfg.service
        if not svc.record or not svc.telemetry_socket:
            _take_preloaded_recorder(drop=True)
            if svc.telemetry_udp:  # no local recorder: it records elsewhere
                self.recmon.elsewhere(f"udp {svc.telemetry_udp}")
            return
        rec = self.cfg.record
        preloaded = _take_preloaded_recorder()
        status_r, status_w = preloaded[1:] if preloaded else os.pipe()
        os.makedirs(svc.log_dir, exist_ok=True)
        meta = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
        json.dump({f"config.{k}": {kk: json.dumps("***" if k == "gnss.ntrip" and kk == "user"
                                                  and vv else vv) for kk, vv in v.items()}
                   for k, v in config_mod.as_dict(self.cfg).items()}, meta)
        meta.close()
        args = ["--socket", svc.telemetry_socket,
                "--out", svc.log_dir, "--rotate-mb", str(svc.rotate_mb),
                "--metadata", meta.name, "--min-free-mb", str(rec.min_free_mb),
                "--keep-mb", str(rec.keep_mb), "--status-fd", str(status_w),
                # telemetry_udp: the recorder forwards the stream (and the config) as well
                *(["--forward", svc.telemetry_udp] if svc.telemetry_udp else [])]
        if preloaded:  # imported while the service waited for its arguments
            self.recorder = preloaded[0]
            try:
                self.recorder.stdin.write(json.dumps(args).encode() + b"\n")  # type: ignore[union-attr]
                self.recorder.stdin.close()  # type: ignore[union-attr]
            except OSError:  # it died importing: the monitor reports it (EOF)
                pass
        else:
            self.recorder = _spawn_recorder(
                [sys.executable, "-m", "tmrctl.host.recorder.record", *args], status_w,
                subprocess.DEVNULL)
        os.close(status_w)  # the recorder holds the only write end: EOF when it dies
        self.recmon.attach(self.recorder, status_r)
        log.info("recorder started (pid %d) -> %s; %s", self.recorder.pid, svc.log_dir,
                 pin_to_cpu(svc.recorder_cpu, self.recorder.pid, self._cpus))
        self._meta_file = meta.name
        if wait:
            self.await_recorder()

    def await_recorder(self) -> None:
        """Wait (up to 5 s) for the recorder started to bind its socket."""
        svc = self.cfg.service
        if self.recorder is None:
            return
        deadline = time.monotonic() + 5.0  # let it bind before the loop publishes
        while not os.path.exists(svc.telemetry_socket) and time.monotonic() < deadline:
            if self.recorder.poll() is not None:
                break
            time.sleep(0.02)
        self._check_recorder()
        # the recorder reads its metadata before it binds: no temp file is left behind
        # (a recorder still not bound has it removed at shutdown)
        if os.path.exists(svc.telemetry_socket) or self.recorder.poll() is not None:
            self._remove_meta()

    def _stop_recorder(self) -> None:
        """SIGTERM: it finishes its log and exits (killed after 10 s)."""
        if self.recorder is not None:
            self.recorder.send_signal(signal.SIGTERM)
            if not _wait_exit(self.recorder, 10.0):
                self.recorder.kill()
        self._remove_meta()

    def _remove_meta(self) -> None:
        path, self._meta_file = getattr(self, "_meta_file", ""), ""
        if path:
            try:
                os.unlink(path)
            except OSError:
                pass

    def start_control_socket(self) -> None:
        path = self.cfg.service.control_socket
        if path:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            self.ctl = ControlSocketServer(path, handler=self.handle_request)

    # ------------------------------------------------------------------ operator
    def handle_request(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        """The control socket's handler (runs in the loop thread, between ticks)."""
        return self.operator.handle_request(cmd, args)

    def _not_recording(self) -> str:
        """Why arm / start are refused for want of a log ("" if they are not)."""
        self._check_recorder()
        if self.recmon.recording or not self.cfg.service.require_recording:
            return ""
        return (f"nothing records ({self.recmon.reason}); service.require_recording "
                "refuses a run that cannot be reviewed")

    def _check_recorder(self) -> None:
        """Report at once a recorder that stopped (log, event, sd_notify STATUS)."""
        tel = self.telemetry
        reason = self.recmon.poll(self.t, tel.sent, tel.records)
        if not reason:
            return
        if self.recmon.recording:  # a stalled recorder got going again
            log.warning("%s", reason)
            self.telemetry.publish_event(self.t, "recorder", reason)
            return
        log.error("%s; the loop goes on without a log", reason)
        st = self.sup.state
        self.sup.events.append(Event(self.t, st, st, reason))
        self.notifier.status(f"{st.value}; {shout(reason)}")


    def status(self) -> dict[str, Any]:
        """The control socket's ``status`` reply (built by the broadcaster)."""
        return self.broadcaster.status(self)

    # ------------------------------------------------------------------ the tick
    def step(self, now: float, dt: float) -> None:
        """One tick of the loop at clock time ``now``: the loop time (``t``, from the
        first tick's clock time; 0 in lockstep), then :meth:`tick`."""
        self.now = now
        if self.t0_clock is None:
            self.t0_clock = 0.0 if self.lockstep else now
        self.t = now - self.t0_clock
        prev = self._prev_now
        gap = now - prev if prev == prev else 0.0
        self._prev_now = now
        self.io.sin.loop_gap_s = gap  # (self.sin, without the property call)
        if gap > self._stall_report_s:
            self._loop_stall(gap)
        self.tick(now, dt)

    def _loop_stall(self, gap: float) -> None:
        """A loop stall: a timing event of its own (the supervisor's rule cuts the torque
        beyond ``safety.loop_stall_limit``); never blamed on a device."""
        self.loop_stalls += 1
        self.loop_stall_max_s = max(self.loop_stall_max_s, gap)
        if self.t - self._stall_event_t >= 0.1:  # at most 10 events a second in the log
            self._stall_event_t = self.t
            text = (f"loop stall: tick {gap * 1e3:.1f} ms after the previous one "
                    f"(period {self.period * 1e3:.1f} ms; {self.loop_stalls} stalls so far)")
            self.telemetry.publish_event(self.t, "timing", text)
            log.warning("t=%.3f %s", self.t, text)

    def tick(self, now: float, dt: float) -> None:
        """One inner tick: read -> supervise -> step -> write -> publish.

        The supervisor judges this tick's estimate (the step's first half): a NaN pose
        cuts the torque in this very tick. Necessarily one tick old in its inputs: the
        tracking error and the torque saturation, outputs of the control it permits. A
        NaN the controllers produce from a finite estimate is zeroed by the step's guard
        and judged by the supervisor in the same tick as well."""
        pc = _perf_counter
        c0 = pc()
        io = self.io
        stack = self.stack
        sup = self.sup
        op = self.operator
        t = self.t
        plc = io.plc
        wire0 = plc.wire_s
        inp, sin = io.read(now, t, dt, self.t0_clock, sup.output.enable)     # read
        op.before_step(t, now, inp)
        c1 = pc()
        est = stack.estimate(inp)  # this tick's estimate, for the supervisor to judge
        if est.fix_rejected:
            io.fix_refused(t)
        sin.track_speed_mps = est.track_speed
        sin.any_nan = not (est.est_x == est.est_x and est.est_phi == est.est_phi)
        sin.tracking_error_m = est.tracking_error  # the last control's (one tick old)
        sin.torque_saturated = est.ctl_saturated  # (one tick old)
        op.judge(t, sin)
        cmd = sup.step(t, sin)                                                 # supervise
        release = op.after_supervise(t, dt, inp, cmd)
        out = stack.control(inp)                                               # step
        if out.nan:
            sin.any_nan = True
            sup.nan_in_step(t)
        op.after_step(out)
        c2 = pc()
        io.write(now, out, cmd.enable, release)                                # write
        c3 = pc()
        self.broadcaster.publish(t, inp, out, sup.state)                       # publish
        self._last_costs = (c1 - c0, c2 - c1, c3 - c2, plc.wire_s - wire0)

    def _drain_events(self) -> None:
        self.broadcaster.drain_events(self.sup)

    def _poll_field(self) -> None:
        """The NTRIP companion's news (a non-blocking pipe read) into events."""
        field = self.field
        field.poll(self.t)
        if field.events:
            self.broadcaster.field_events(self.t, field)

    def _publish_timing(self) -> None:
        self.broadcaster.publish_timing(self.t, self.stats, self.field, self.sup.state,
                                        self.monitor, self.recmon)

    # ------------------------------------------------------------------ main loop
    def run(self, max_ticks: int | None = None) -> int:
        """Run until SIGTERM/SIGINT (or max_ticks); returns the exit code."""
        # before any thread starts, so that they all inherit it
        self._cpus = os.sched_getaffinity(0)  # before pinning: the recorder's choice
        self.cpu_report = pin_to_cpu(self.cfg.service.cpu)
        log.info("service: %s", self.cpu_report)
        op = self.operator
        if op.autostart and op.autostart not in (*BUILTIN, "arm"):
            try:  # before the loop runs: the only load that may wait
                op._preloaded[op.autostart] = op.loader.load_now(op.autostart)
            except LoadError as e:
                raise DeviceError(f"service.autostart: {e}") from None
        self.start_recorder(wait=False)  # it starts up while the devices do
        try:
            self.start_devices()
        except BaseException:
            self._stop_recorder()
            raise
        self.await_recorder()
        if self.lockstep:
            self.field.await_first_state(5.0)
        if self.clock is None:  # bind only now: the bench starts stepping when we exist
            self.clock = SocketLockstepClock(self.cfg.service.lockstep_socket,
                                             self.period)
        self.io.clock = self.clock
        path, udp = self._telemetry_args
        # large batches, sent at least every 0.1 s: the kernel queues only ~11 datagrams
        # per Unix socket, so this gives the recorder about a second of slack
        if udp is not None and self.recorder is None:
            # no local recorder (service.record = false): straight to the one elsewhere
            log.warning("telemetry only to %s:%d: no local log (service.record is false)",
                        *udp)
            self.telemetry = TelemetryPublisher(None, udp=udp, max_delay_s=0.1)
        else:
            self.telemetry = TelemetryPublisher(path, batch_bytes=60000, max_delay_s=0.1,
                                                block_s=1.0 if self.lockstep else 0.0)
        self.start_control_socket()
        prev = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        svc = self.cfg.service
        try:
            if svc.realtime:
                # in lockstep a tick waits for the bench, not for a deadline: no CPUs kept
                # polling for it
                rep = setup_realtime(priority=svc.rt_priority, cpu_latency_us=None
                                     if self.lockstep
                                     else configured_cpu_latency(svc.cpu_latency_us))
                self.rt_report = rep.describe()
            else:
                self.rt_report = "real-time set-up disabled in config"
            log.info("real-time: %s", self.rt_report)
            freeze_gc()
            self.notifier.ready(f"running at {1 / self.period:.0f} Hz, "
                                f"{self.sup.state.value}")
            self._loop(max_ticks)
        finally:
            self._shutdown()
            for s, h in prev.items():
                signal.signal(s, h)
        return self.exit_code

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop_requested = True

    def _loop(self, max_ticks: int | None) -> None:
        clock, stats = self.clock, self.stats
        n = 0
        shutting = False
        self._last_costs = (0.0, 0.0, 0.0, 0.0)
        while True:
            tk = clock.wait()
            if tk is None:  # lockstep clock closed
                break
            self.step(tk.now, tk.clamped_dt)
            r, u, w, wire = self._last_costs
            stats.record(tk.lateness, r, u, w, tk.skipped, wire)
            n += 1
            if self.sup.events:
                self._drain_events()
            if self.ctl is not None and n % 5 == 0:
                self.ctl.poll()
                self.operator._poll_loader()
            if n % 50 == 25:
                self._check_recorder()
            if self.field.ntrip:  # every tick: the age is then right to a tick
                self._poll_field()
            if n % self._monitor_every == 0:
                self.monitor.poll(self.t)
            if n % self._status_every == 0:
                self._publish_timing()
            # the watchdog is the loop's health, not the robot's state: pinged while the
            # loop runs on time, also latched in SAFE_STOP or FAULT and while shutting down
            if self.io.sin.loop_gap_s <= self.limits.loop_stall_limit_s:
                self.notifier.watchdog()
            if self.stop_requested and not shutting:
                shutting = True
                self.sup.shutdown(self.t)
                self.notifier.stopping("ramping torque to zero")
                log.info("stop requested: ramping torque to zero")
            if shutting and self.sup.shutdown_done:
                break
            if max_ticks is not None and n >= max_ticks:
                break

    def summary(self) -> dict[str, Any]:
        """What the run's report needs (built by the broadcaster)."""
        return self.broadcaster.summary(self)

    def device_counters(self) -> dict[str, dict[str, Any]]:
        return self.broadcaster.device_counters(self)

    def _shutdown(self) -> None:
        self.notifier.stopping()
        self.field.stop()
        try:
            self.plc.command.make_safe()
            for _ in range(3):
                self.plc.write(time.monotonic())
        except Exception as e:  # noqa: BLE001 - shutting down: report, keep going
            log.error("final safe command failed: %s", e)
        self._drain_events()
        self._publish_timing()
        self.telemetry.flush()
        path = self.cfg.service.summary_file
        if path:
            tmp = f"{path}.part"  # renamed when complete: never a half-written summary
            try:
                with open(tmp, "w") as f:
                    json.dump(self.summary(), f, indent=1, default=str)
                os.replace(tmp, path)
            except OSError as e:
                log.error("cannot write %s: %s", path, e)
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
        for dev in self.devices.values():
            try:
                dev.deactivate()
                dev.cleanup()
            except Exception as e:  # noqa: BLE001
                log.error("device shutdown: %s", e)
        if self.ctl is not None:
            self.ctl.close()
        self.loader.close()
        self.telemetry.close()
        self._stop_recorder()
        if self.clock is not None:
            self.clock.close()
        release_cpu_latency()  # the loop no longer runs: the CPUs may halt again


def _wait_exit(p: subprocess.Popen[bytes], timeout: float) -> bool:
    """Wait for a child's exit; False after ``timeout`` s. Woken by the exit itself (a
    pidfd), not by Popen.wait's polling."""
    try:
        fd = os.pidfd_open(p.pid)
    except (AttributeError, OSError):  # before Linux 5.3, or the child is gone
        try:
            p.wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False
    try:
        import select

        if not select.select([fd], [], [], timeout)[0]:
            return False
    finally:
        os.close(fd)
    p.wait()
    return True


_RECORDER: list[tuple[subprocess.Popen[bytes], int, int]] = []  # preload()'s, its pipe


def _spawn_recorder(cmd: list[str], status_w: int, stdin: int) -> subprocess.Popen[bytes]:
    """The recorder's process: not under systemd's notify socket, its status pipe passed,
    SIGTERM when the service's main thread ends."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    return subprocess.Popen(cmd, env=env, stdin=stdin, pass_fds=(status_w,),
                            preexec_fn=die_with_parent(signal.SIGTERM))


def _take_preloaded_recorder(drop: bool = False
                             ) -> tuple[subprocess.Popen[bytes], int, int] | None:
    """The recorder preload() started (importing, its arguments to come on stdin) and
    its status pipe; ``drop``: it is not needed (EOF: it ends by itself)."""
    if not _RECORDER:
        return None
    proc, status_r, status_w = _RECORDER.pop()
    if not drop:
        return proc, status_r, status_w
    for fd in (status_r, status_w):
        os.close(fd)
    try:
        proc.stdin.close()  # type: ignore[union-attr]
    except OSError:
        pass
    return None


def preload() -> None:
    """``tmrctl --preload run``: import now what a start would import on first use (the
    default PLC backend, the encoder card's, python-can's interfaces, the card's DBC),
    and start the recorder's imports (``tmrctl --preload record``)."""
    import importlib

    status_r, status_w = os.pipe()
    _RECORDER.append((_spawn_recorder(
        [sys.executable, "-m", "tmrctl.host.cli", "--preload", "record"], status_w,
        subprocess.PIPE), status_r, status_w))

    from tmrctl.firmware.devices.base import BUILTIN as DEVICES
    from tmrctl.firmware.devices.encoder import can_card

    for key in (("plc", "s7"), ("encoder", "can_card"), ("gnss", "nmea_serial")):
        importlib.import_module(DEVICES[key])
    for name in ("can.interfaces.socketcan", "can.interfaces.udp_multicast"):
        try:
            importlib.import_module(name)
        except ImportError:  # loaded (and reported) by the bus when it is used
            pass
    try:
        can_card.dbc_ids()
    except DeviceError:  # said again, in its place, when the card is configured
        pass


def main(argv: list[str] | None = None) -> int:
    ap = cliargs.ArgumentParser(prog="tmrctl run", description="the robot-side loop service")
    ap.add_argument("--config", required=True, metavar="FILE.toml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--duration", type=seconds, help="stop after this many seconds")
    a = ap.parse_args(argv)
    try:
        cfg = config_mod.load(a.config, overrides=a.set)
    except config_mod.ConfigError as e:
        for line in e.problems:
            print(f"tmrctl run: config error: {line}", file=sys.stderr)
        return 2
    bad = stale_socket_problem(cfg.service.lockstep_socket, "service.lockstep_socket")
    if bad:  # before any device starts
        print(f"tmrctl run: config error: {bad}", file=sys.stderr)
        return 2
    logging.basicConfig(level=cfg.service.log_level.upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    if cfg.service.log_level != "debug":  # one line per link change is ours to log
        logging.getLogger("snap7").setLevel(logging.ERROR)
    try:
        svc = Service(cfg)
        max_ticks = None
        if a.duration is not None:
            max_ticks = int(a.duration * cfg.controller.inner_rate)
        return svc.run(max_ticks)
    except DeviceError as e:
        print(f"tmrctl run: device error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - the loop cannot run: systemd must see it
        log.critical("the control loop cannot run: %s: %s", type(e).__name__, e)
        return 1
