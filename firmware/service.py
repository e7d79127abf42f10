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

import collections
import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from tmrctl.firmware import approach as approach_mod
from tmrctl.firmware import cliargs, reference
from tmrctl.firmware import config as config_mod
from tmrctl.firmware.cliargs import seconds
from tmrctl.firmware.commissioning import TASKS, CommissionError, Commissioning, CommissionLimits
from tmrctl.firmware.ctlsock import ControlSocketServer
from tmrctl.firmware.devhealth import DeviceMonitor, plc_mismatch
from tmrctl.firmware.devices.base import DeviceError, Health, create
from tmrctl.firmware.gnss_field import GnssField, check_ntrip_config, configure_at_start
from tmrctl.firmware.lockstep import SocketLockstepClock, stale_socket_problem
from tmrctl.firmware.recorder_monitor import RecorderMonitor
from tmrctl.firmware.rt import die_with_parent, freeze_gc, pin_to_cpu, setup_realtime
from tmrctl.firmware.sdnotify import SdNotifier
from tmrctl.firmware.stack import ControlStack, StepInput
from tmrctl.firmware.stopping import SpeedRampStop
from tmrctl.firmware.supervisor import (
    Event,
    Mode,
    SafetyLimits,
    State,
    Supervisor,
    SupervisorInputs,
)
from tmrctl.firmware.telemetry import (
    RAW_CAN,
    RAW_NMEA,
    RAW_PLC,
    WARNING,
    TelemetryPublisher,
)
from tmrctl.firmware.timing import FixedRateClock, LoopClock, TimingStats
from tmrctl.firmware.trajectory_loader import BUILTIN, LoadError, TrajectoryLoader, lexical_check

log = logging.getLogger("tmrctl.run")

# GnssFix.quality (ordinal) -> NMEA GGA quality code, as the supervisor ranks them
GGA_CODE = (0, 1, 2, 5, 4)
STATE_CODE = {s: i for i, s in enumerate(State)}
"""Supervisor state -> the integer carried by telemetry (documented in docs/telemetry.md)."""

FLAG_SATURATED = 1
FLAG_RUNNING = 2
FLAG_GNSS_FIX = 4
FLAG_SPEED_LIMITED = 8  # the upper command was at the wheel-speed limit


def build_devices(cfg: dict[str, dict[str, Any]], clock: Any = time.monotonic,
                  lockstep: bool = False) -> dict[str, Any]:
    """The hardware components named by the config (DeviceError on a bad one).

    In lockstep the wall-clock I/O timeout of the PLC exchange means nothing (simulated
    time stands still while the machine is busy), so it is raised to 0.5 s there."""
    p, e, g = dict(cfg["plc"]), cfg["encoder"], cfg["gnss"]
    if lockstep:
        p["timeout"] = max(p["timeout"], 0.5)
    if p["interface"] == "s7":
        plc = create("plc", "s7", host=p["host"], port=p["port"], rack=p["rack"],
                     slot=p["slot"], db_command=p["db_command"], db_status=p["db_status"],
                     timeout_s=p["timeout"], pipeline=p["one_exchange"])
    else:
        plc = create("plc", "modbus", host=p["host"], port=p["port"], device_id=p["unit"],
                     timeout_s=p["timeout"], fc23=p["one_exchange"])
    bus_kwargs: dict[str, Any] = {}
    if e["interface"] == "udp_multicast":
        bus_kwargs = {"port": e["port"]}
    enc = create("encoder", "can_card", interface=e["interface"], channel=e["channel"],
                 counts_per_rev=cfg["robot"]["counts_per_rev"], bus_kwargs=bus_kwargs,
                 stale_after_s=e["stale_after"], direct_socket=e["direct_socket"],
                 sign_l=-1 if e["left_direction"] == "reversed" else 1,
                 sign_r=-1 if e["right_direction"] == "reversed" else 1,
                 gyro_sign=-1 if e["gyro_direction"] == "reversed" else 1,
                 max_wheel_speed=cfg["robot"]["wheel_speed_max"])
    devices = {"plc": plc, "encoder": enc}
    if g["enabled"]:
        devices["gnss"] = create("gnss", "nmea_serial", port=g["port"], baudrate=g["baudrate"],
                                 origin=(g["origin_lat"], g["origin_lon"], g["origin_h"]),
                                 min_quality=g["min_quality"], clock=clock,
                                 max_bytes_per_tick=g["max_bytes_per_tick"],
                                 max_speed=g["max_speed"])
    return devices


def safety_limits(cfg: dict[str, dict[str, Any]]) -> SafetyLimits:
    s, r = cfg["safety"], cfg["robot"]
    return SafetyLimits(encoder_stale_ticks=s["encoder_stale_ticks"],
                        gnss_degraded_timeout_s=max(1e-3, s["gnss_degraded_timeout"]),
                        tracking_error_limit_m=s["tracking_error_limit"],
                        torque_saturation_limit_s=s["torque_saturation_limit"],
                        max_wheel_speed=r["wheel_speed_max"],
                        max_wheel_accel=s["max_wheel_accel"], max_torque=r["torque_max"],
                        controlled_stop_decel=s["controlled_stop_decel"],
                        standstill_speed_mps=s["standstill_speed"],
                        standstill_hold_s=s["standstill_hold"],
                        stop_timeout_s=s["stop_timeout"],
                        brake_confirm_s=s["brake_confirm"],
                        loop_stall_limit_s=s["loop_stall_limit"],
                        max_correction_age_s=s["max_correction_age"])


class Service:
    """The loop service: devices, supervisor, control stack, telemetry, operator socket."""

    def __init__(self, cfg: dict[str, dict[str, Any]], clock: LoopClock | None = None,
                 devices: dict[str, Any] | None = None) -> None:
        self.cfg = cfg
        c = cfg["controller"]
        self.period = 1.0 / c["inner_rate"]
        svc = cfg["service"]
        self.lockstep = clock is None and bool(svc["lockstep_socket"])
        if clock is None and not self.lockstep:
            clock = FixedRateClock(self.period)
        self.clock: Any = clock  # lockstep: bound in run(), once the devices listen
        self.now = 0.0  # the loop's clock: monotonic, or simulated time in lockstep
        self._own_devices = devices is None  # configure the receiver only then
        self.field = GnssField(cfg)  # receiver configuration check, NTRIP corrections
        self.devices = (devices if devices is not None
                        else build_devices(cfg, self._now if self.lockstep else time.monotonic,
                                           self.lockstep))
        self.plc = self.devices["plc"]
        self.enc = self.devices["encoder"]
        self.gnss = self.devices.get("gnss")
        self.monitor = DeviceMonitor(self.devices)
        self._monitor_every = max(1, int(0.1 / self.period))
        self.limits = safety_limits(cfg)
        self.sup = Supervisor(self.limits)
        self.sin = SupervisorInputs()
        self.sin.inner_period_s = self.period
        self.stack = ControlStack(cfg, 0.0, 0.0, 0.0, pose_known=False)
        self.commission = Commissioning(CommissionLimits.from_config(cfg))
        p = self.stack.p
        self.stopper = SpeedRampStop(p.r, self.limits.controlled_stop_decel,
                                     1.0 + p.m * p.r * p.r / (2.0 * p.J))
        self.inp = StepInput()
        self.stats = TimingStats(self.period)
        udp = None
        if svc["telemetry_udp"]:
            host, _, port = svc["telemetry_udp"].rpartition(":")
            udp = (host, int(port))
        self._telemetry_args = (svc["telemetry_socket"] or None, udp)
        self.telemetry = TelemetryPublisher(None)  # replaced once the recorder listens
        self.ctl: ControlSocketServer | None = None
        self.notifier = SdNotifier()
        self.recorder: subprocess.Popen[bytes] | None = None
        self.recmon = RecorderMonitor("service.record is false" if not svc["record"]
                                      else "no telemetry socket" if not svc["telemetry_socket"]
                                      else "recorder not started yet")
        self.trajectory: reference.Trajectory | None = None
        self.run_length = math.inf  # a run ends after reference.run_length(path, sim.duration)
        self.t_start = 0.0
        self.t0_clock: float | None = None
        self.t = 0.0
        self.stop_requested = False
        self.gnss_seq = -1
        self.exit_code = 0
        self._status_every = max(1, int(svc["status_period"] / self.period))
        self.link_grace = cfg["plc"]["link_grace"]
        self.min_quality = ("single", "dgps", "float", "fixed").index(
            cfg["gnss"]["min_quality"]) + 1
        self._fix_t = -math.inf
        self._pending_start: reference.Trajectory | None = None
        # trajectory files: loaded off the loop thread (firmware/trajectory_loader.py)
        self.loader = TrajectoryLoader(svc["trajectory_dir"], cfg["trajectory"]["speed"])
        self._preloaded: dict[str, reference.Trajectory] = {}  # autostart, before the loop
        self.load_outcome: dict[str, Any] | None = None  # how the last file start ended
        self._cancel_load = 0  # loads up to this seq were cancelled by stop/disarm
        self._approach_job: tuple[threading.Thread, dict[str, Any], str] | None = None
        self._after_approach = ""  # the trajectory to start once the approach is driven
        self.barrier_waits = 0
        self.barrier_timeouts = 0
        self._t_ctl = (0.0, 0.0)
        self.log_raw = svc["log_raw"]
        self._raw_idle_every = cfg["record"]["idle_raw_decimation"]
        self._raw_k = 0
        self._can_raw: list[tuple[int, bytes]] = []
        self._nmea_raw: collections.deque[bytes] = collections.deque(maxlen=256)
        self._nmea_buf = bytearray()
        if self.log_raw:
            self.enc.raw_tap = self._can_raw
            if self.gnss is not None:
                self.gnss.raw_tap = self._nmea_raw
        self.autostart = svc["autostart"]
        self._all_events: list[Any] = []
        self._autostart_next = 0.0
        self._plc_up_t = -math.inf
        self._plc_fail_t = -math.inf  # first failed exchange since the last good one
        self._enc_samples_seen = -1
        self._enc_empty_reads = 0
        self._prev_now = math.nan  # clock time of the previous tick
        # a tick more than 3 periods after the previous one is reported as a loop stall
        self._stall_report_s = 3.0 * self.period
        self._stall_event_t = -math.inf
        self.loop_stalls = 0
        self.loop_stall_max_s = 0.0
        self._reset_until = -math.inf
        self._reset_grace_until = -math.inf  # arm/reset: the PLC's latch may take a while
        self.rt_report = ""
        self.cpu_report = ""  # CPU affinity as set at start (service.cpu)
        self._cpus: set[int] | None = None  # CPUs allowed before pinning (the recorder's)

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
            port = self.cfg["gnss"]["port"]
            if os.path.exists(port):
                configure_at_start(self.cfg)  # before the reader opens the port
            elif self.cfg["gnss"]["configure"]:  # degraded start: the port comes later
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

    def start_recorder(self) -> None:
        svc = self.cfg["service"]
        if not svc["record"] or not svc["telemetry_socket"]:
            if svc["telemetry_udp"]:  # no local recorder: it records elsewhere
                self.recmon.elsewhere(f"udp {svc['telemetry_udp']}")
            return
        rec = self.cfg["record"]
        status_r, status_w = os.pipe()
        os.makedirs(svc["log_dir"], exist_ok=True)
        meta = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
        json.dump({f"config.{k}": {kk: json.dumps("***" if k == "gnss.ntrip" and kk == "user"
                                                  and vv else vv) for kk, vv in v.items()}
                   for k, v in self.cfg.items()}, meta)
        meta.close()
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        self.recorder = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.host.record", "--socket", svc["telemetry_socket"],
             "--out", svc["log_dir"], "--rotate-mb", str(svc["rotate_mb"]),
             "--metadata", meta.name, "--min-free-mb", str(rec["min_free_mb"]),
             "--keep-mb", str(rec["keep_mb"]), "--status-fd", str(status_w),
             # telemetry_udp: the recorder forwards the stream (and the config) as well
             *(["--forward", svc["telemetry_udp"]] if svc["telemetry_udp"] else [])],
            env=env, stdin=subprocess.DEVNULL, pass_fds=(status_w,),
            preexec_fn=die_with_parent(signal.SIGTERM))
        os.close(status_w)  # the recorder holds the only write end: EOF when it dies
        self.recmon.attach(self.recorder, status_r)
        log.info("recorder started (pid %d) -> %s; %s", self.recorder.pid, svc["log_dir"],
                 pin_to_cpu(svc["recorder_cpu"], self.recorder.pid, self._cpus))
        deadline = time.monotonic() + 5.0  # let it bind before the loop publishes
        while not os.path.exists(svc["telemetry_socket"]) and time.monotonic() < deadline:
            if self.recorder.poll() is not None:
                break
            time.sleep(0.02)
        self._check_recorder()
        # the recorder reads its metadata before it binds: no temp file is left behind
        # (a recorder still not bound has it removed at shutdown)
        self._meta_file = meta.name
        if os.path.exists(svc["telemetry_socket"]) or self.recorder.poll() is not None:
            self._remove_meta()

    def _remove_meta(self) -> None:
        path, self._meta_file = getattr(self, "_meta_file", ""), ""
        if path:
            try:
                os.unlink(path)
            except OSError:
                pass

    def start_control_socket(self) -> None:
        path = self.cfg["service"]["control_socket"]
        if path:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            self.ctl = ControlSocketServer(path, handler=self.handle_request)

    # ------------------------------------------------------------------ operator
    def handle_request(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        """The control socket's handler (runs in the loop thread, between ticks)."""
        t = self.t
        if cmd == "status":
            return {"ok": True, "status": self.status()}
        no_log = self._not_recording() if cmd in ("arm", "start") else ""
        if no_log:
            ok, msg = False, no_log
        elif cmd == "arm":
            # the PLC latches its watchdog (it is tripped at power-up and after a lost
            # link): a reset pulse while arming clears it
            self._reset_until = self.now + 0.1
            self._reset_grace_until = self.now + 1.0
            why = self.arm_blockers()
            ok, msg = (False, "cannot arm: " + "; ".join(why)) if why else self.sup.arm(t)
        elif cmd == "disarm":
            self._cancel_load = self.loader.seq  # a file still loading does not start
            ok, msg = self.sup.disarm(t)
            self.stack.stop()
            self.commission.cancel()
            self._after_approach = ""
        elif cmd == "reset":
            self._reset_until = self.now + 0.1  # clear the PLC's latches as well
            self._reset_grace_until = self.now + 1.0
            ok, msg = self.sup.reset(t)
        elif cmd == "stop":
            self._cancel_load = self.loader.seq  # a file still loading does not start
            if self.commission.task is not None:
                self.commission.task.abort("stop requested by operator")
                ok, msg = True, f"stopping {self.commission.task.name}"
            else:
                ok, msg = self.sup.stop(t)
            self._after_approach = ""
        elif cmd == "start":
            seq = self.loader.seq
            ok, msg = self.start_trajectory(str(args.get("trajectory", "figure8")),
                                            bool(args.get("approach", False)))
            if ok and self.loader.seq != seq:  # a file: the start follows its load
                self.telemetry.publish_event(t, "operator", f"{cmd}: {msg}")
                return {"ok": True, "message": msg, "loading": self.loader.seq}
        elif cmd == "commission":
            return self.commission_request(args)
        else:
            return {"ok": False, "error": f"unknown command {cmd!r}"}
        if ok:
            self.telemetry.publish_event(t, "operator", f"{cmd}: {msg}")
        else:  # the journal and the log's events say what was refused and why
            log.warning("refused %s: %s", cmd, msg)
            self.telemetry.publish_event(t, "refused", f"{cmd}: {msg}", level=WARNING)
        return {"ok": ok, "message": msg} if ok else {"ok": False, "error": msg}

    def commission_request(self, args: dict[str, Any]) -> dict[str, Any]:
        """`tmrctl commission`: start a task, refresh a jog, or fetch the last report."""
        what = args.get("task")
        task = self.commission.task
        if what == "report":
            return {"ok": True, "running": task.name if task else None,
                    "report": self.commission.last_report}
        if what == "jog" and task is not None and task.name == "jog":
            try:
                return {"ok": True, "message": task.command(self.t, args)}  # deadman refresh
            except CommissionError as e:
                return {"ok": False, "error": str(e)}
        if task is not None:
            return {"ok": False, "error": f"{task.name} is running; stop it first"}
        if what not in TASKS:
            return {"ok": False, "error": f"unknown commissioning task {what!r}; one of "
                    + ", ".join((*TASKS, "report"))}
        if self.sup.state is not State.ARMED:
            return {"ok": False, "error": f"commissioning needs ARMED (state "
                    f"{self.sup.state.name}): arm first"}
        blocker = self._not_recording()
        if blocker:  # a commissioning drive is reviewed like any other
            return {"ok": False, "error": blocker}
        try:
            _, started = self.commission.begin(str(what), self.t, args)
        except CommissionError as e:
            return {"ok": False, "error": str(e)}
        ok, msg = self.sup.begin_commissioning(self.t, str(what))
        if not ok:
            self.commission.cancel()
            return {"ok": False, "error": msg}
        self.telemetry.publish_event(self.t, "operator", f"commission {what}: {started}")
        return {"ok": True, "message": started}

    def _commission_step(self, t: float, dt: float, inp: StepInput) -> tuple[float, float,
                                                                              bool]:
        """One tick of the commissioning task; ends it in the supervisor when done."""
        m = self.commission.meas
        st = self.plc.status
        m.w_l, m.w_r = self.stack.w_l, self.stack.w_r
        m.theta_l, m.theta_r, m.gyro = inp.theta_l, inp.theta_r, inp.gyro
        m.drive_speed_l, m.drive_speed_r = st.speed_l, st.speed_r
        m.drive_torque_l, m.drive_torque_r = st.torque_l, st.torque_r
        T_l, T_r, release = self.commission.step(t, dt)
        if self.commission.task is None:
            rep = self.commission.last_report or {}
            self.sup.end_commissioning(t, str(rep.get("ended", rep.get("aborted", "done"))))
            self.telemetry.publish_event(t, "commission", json.dumps(rep, default=str)[:4000])
            log.info("commissioning %s: %s", rep.get("task"), json.dumps(rep, default=str))
        return T_l, T_r, release

    def _not_recording(self) -> str:
        """Why arm / start are refused for want of a log ("" if they are not)."""
        self._check_recorder()
        if self.recmon.recording or not self.cfg["service"]["require_recording"]:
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
        self.notifier.status(f"{st.value}; {_shout(reason)}")


    def arm_blockers(self) -> list[str]:
        """What keeps the service from arming beyond the supervisor's own checks: a
        required device that is not healthy, a PLC whose settings differ from ours."""
        self.monitor.poll(self.t)
        why = self.monitor.unhealthy()
        if self.plc.link_up and self.plc.reads:  # the STATUS block is this PLC's
            why += plc_mismatch(self.plc.status, self.cfg)
        return why

    def start_trajectory(self, name: str, approach: bool = False) -> tuple[bool, str]:
        """Start a built-in path now, or hand a file to the loader (the start follows
        in ``_poll_loader``; nothing here touches the file system)."""
        ok, msg = self.sup.start_check()
        if not ok:
            return False, msg
        blocker = self._not_recording()
        if blocker:
            return False, blocker
        tr = self.cfg["trajectory"]
        if name in self._preloaded:
            return self._start_with(self._preloaded[name], name, approach)
        if name not in BUILTIN:
            why = lexical_check(name, self.loader.trajectory_dir)
            if why is not None:
                return False, f"trajectory {name}: {why}"
            if self.loader.busy:
                return False, "a trajectory file is still loading; try again"
            self.loader.submit(name)
            return True, f"loading {name}; the start follows (see status trajectory_load)"
        try:
            traj = reference.make(name, tr["speed"], tr["circle_radius"], tr["line_length"],
                                  tr["precision"])
            if isinstance(traj, reference.SampledTrajectory):
                p = self.stack.p
                reference.check_feasible(traj, p.r, p.b, p.wheel_speed_max)
        except reference.TrajectoryError as e:
            return False, str(e)
        return self._start_with(traj, name, approach)

    def _poll_loader(self) -> None:
        """A finished file load (from the loop, never blocking): start it, or say why not."""
        res = self.loader.poll()
        if res is None:
            return
        if res.trajectory is None:
            ok, msg = False, res.error
        elif res.seq <= self._cancel_load:
            ok, msg = False, f"{res.name} loaded after a stop or disarm: not started"
        elif not self.sup.start_check()[0]:
            ok, msg = False, f"{self.sup.start_check()[1]} (when {res.name} loaded)"
        elif self._not_recording():  # the recorder may have stopped during the load
            ok, msg = False, f"{self._not_recording()} (when {res.name} loaded)"
        else:
            ok, msg = self._start_with(res.trajectory, res.name)
        self.load_outcome = {"seq": res.seq, "ok": ok, "message": msg,
                             "load_s": round(res.seconds, 3)}
        if ok:
            self.telemetry.publish_event(self.t, "operator", f"start: {msg}")
        else:
            log.warning("start %s refused: %s", res.name, msg)

    def _start_with(self, traj: reference.Trajectory, name: str,
                    approach: bool = False) -> tuple[bool, str]:
        # from standstill, without a step
        traj = reference.soft_start(traj, self.cfg["trajectory"]["ramp_s"])
        try:
            run_length = reference.run_length(traj, self.cfg["sim"]["duration"])
        except reference.TrajectoryError as e:
            return False, str(e)
        x0, y0, h0 = traj.sample(0.0)[:3]
        d = math.hypot(self.stack.x - x0, self.stack.y - y0)
        limit = self.cfg["safety"]["start_distance"]
        if approach:
            return self._plan_approach(name, x0, y0, h0, d)
        if d > limit:
            return False, (f"robot is {d:.2f} m from the start of {traj.name} "
                           f"(allowed {limit:.2f} m): drive there with `tmrctl ctl start "
                           f"--trajectory {name} --approach`, or place the robot at the start")
        hlim = self.cfg["safety"]["start_heading"]
        dh = abs(math.remainder(self.stack.phi - h0, math.tau))
        if self.stack.est.heading_known and dh > hlim:
            return False, (f"robot heading {self.stack.phi:.2f} rad differs from the start "
                           f"heading of {traj.name}, {h0:.2f} rad, by {dh:.2f} rad "
                           f"(allowed {hlim:.2f} rad): turn it, or `tmrctl ctl start "
                           f"--trajectory {name} --approach`")
        return self._begin(traj, name, run_length)

    def _begin(self, traj: reference.Trajectory, name: str, run_length: float
               ) -> tuple[bool, str]:
        ok, msg = self.sup.start(self.t)
        if ok:
            # the controller is attached at the start of the next tick (the "start" input
            # of that tick), so that a recorded run can be recomputed exactly
            self._pending_start = traj
            self.trajectory = traj
            self.run_length = run_length
            self.t_start = self.t
            self.sin.trajectory_done = False
            self.telemetry.publish_event(self.t, "start", name)
            log.info("started %s at t=%.3f", traj.name, self.t)
        return ok, msg

    def _plan_approach(self, name: str, x0: float, y0: float, phi0: float, d: float
                       ) -> tuple[bool, str]:
        """start --approach: plan the path to the start in a short-lived thread (tens of
        ms of numpy: never in the loop thread); :meth:`_approach_step` drives it, then
        the trajectory."""
        if self._approach_job is not None or self._after_approach:
            return False, "an approach is planned or driven already"
        if not self.stack.est.heading_known:
            return False, ("cannot plan an approach: the heading is not known yet (no "
                           "dual-antenna heading, and the robot has not driven): place the "
                           "robot at the start facing along the path instead")
        tr = self.cfg["trajectory"]
        args = (self.stack.x, self.stack.y, self.stack.phi, x0, y0, phi0,
                tr["approach_speed"], tr["approach_accel"], tr["approach_max_curvature"],
                f"approach:{name}")
        job: dict[str, Any] = {}

        def work() -> None:
            try:
                job["path"] = approach_mod.plan(*args)
            except Exception as e:  # noqa: BLE001 - any failure: the operator is told
                job["error"] = str(e)

        th = threading.Thread(target=work, name="approach-plan", daemon=True)
        th.start()
        self._approach_job = (th, job, name)
        return True, (f"planning an approach to the start of {name} ({d:.2f} m away, at "
                      f"{tr['approach_speed']:g} m/s); then {name}")

    def _approach_step(self) -> None:
        """Between ticks: take a finished plan and drive it; after it, start the run."""
        job = self._approach_job
        if job is not None and not job[0].is_alive():
            self._approach_job = None
            _, res, name = job
            path = res.get("path")
            ok, msg = (False, res.get("error", "no plan")) if path is None else (
                self._begin(path, path.name, path.duration))
            if ok:
                self._after_approach = name
                log.info("approach to %s: %.2f m, %.1f s", name, path.length, path.duration)
            else:
                log.warning("refused start --approach %s: %s", name, msg)
                self.telemetry.publish_event(self.t, "refused", f"start --approach: {msg}",
                                             level=WARNING)
        elif self._after_approach:
            state = self.sup.state
            if state is State.ARMED and self.trajectory is None:  # the approach is done
                name, self._after_approach = self._after_approach, ""
                ok, msg = self.start_trajectory(name)
                if not ok:
                    log.warning("refused start %s after the approach: %s", name, msg)
                    self.telemetry.publish_event(self.t, "refused", f"start: {msg}",
                                                 level=WARNING)
            elif state not in (State.RUNNING, State.DEGRADED, State.CONTROLLED_STOP,
                               State.ARMED):
                self._after_approach = ""  # stopped by a fault or the operator: no run

    def status(self) -> dict[str, Any]:
        st = self.sup.status()
        snap = self.stats.snapshot()
        return {
            "supervisor": st, "t": self.t, "pose": [self.stack.x, self.stack.y, self.stack.phi],
            "trajectory": self.trajectory.name if self.trajectory else None,
            "devices": {n: Health(d.health).name for n, d in self.devices.items()},
            "device_health": self.monitor.report(self.t),
            "missing": self.monitor.unhealthy(),
            "timing": {"ticks": snap["ticks"], "overruns": snap["overruns"],
                       "skipped": snap["skipped"],
                       # overruns / ticks; skipped deadlines apart (both: missed_share)
                       "overrun_share": snap["tick_overrun_share"],
                       "skipped_share": snap["skipped_share"],
                       "missed_share": snap["overrun_share"],
                       "lateness_p50_us": snap["lateness"]["p50_us"],
                       "lateness_p99_us": snap["lateness"]["p99_us"],
                       "own_p50_us": snap["stages"]["own"]["p50_us"],
                       "own_p99_us": snap["stages"]["own"]["p99_us"],
                       "wire_p50_us": snap["stages"]["wire"]["p50_us"],
                       "loop_stalls": self.loop_stalls,
                       "loop_stall_max_ms": round(self.loop_stall_max_s * 1e3, 3)},
            "telemetry_dropped": self.telemetry.dropped, "realtime": self.rt_report,
            # the GNSS adapter's counters: sentences, frames, refusals by reason
            "gnss": {**dict(getattr(self.gnss, "counters", None) or {}),
                     **self.field.status(self.t)},
            "recorder": self.recmon.status(),
            "trajectory_load": {**self.loader.status(), "outcome": self.load_outcome},
        }

    # ------------------------------------------------------------------ the tick
    def step(self, now: float, dt: float) -> None:
        """One tick of the loop at clock time ``now``: the loop time (``t``, from the
        first tick's clock time; 0 in lockstep), then :meth:`tick`."""
        self.now = now
        if self.t0_clock is None:
            self.t0_clock = 0.0 if self.lockstep else now
        self.t = now - self.t0_clock
        gap = now - self._prev_now if self._prev_now == self._prev_now else 0.0
        self._prev_now = now
        self.sin.loop_gap_s = gap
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
        """One inner tick: read -> update -> write (+ telemetry)."""
        pc = time.perf_counter
        c0 = pc()
        plc, enc, gnss = self.plc, self.enc, self.gnss
        wire0 = plc.wire_s
        enc.read(now)
        plc.read(now)
        if self.lockstep:
            self._barrier(now)
        inp, sin, stack = self.inp, self.sin, self.stack
        t = self.t
        inp.t, inp.dt = t, dt
        inp.theta_l, inp.theta_r = enc.theta_l, enc.theta_r
        inp.theta_dt = enc.take_sample()  # the card's clock, not the tick's (realtime.md)
        inp.gyro = enc.yaw_rate if enc.gyro_fresh(now) else None
        inp.fix = False
        fix_t_before = self._fix_t
        if gnss is not None:
            gnss.read(now)
            fix = gnss.latest
            if fix is not None:
                sin.gnss_quality = GGA_CODE[fix.quality]
                if gnss.new_fix:
                    self.field.on_fix(fix.t_utc, fix.lat_deg, fix.lon_deg,
                                      getattr(fix, "diff_age", None))
                    # arrival in loop time (in lockstep: this tick, deterministically)
                    self._fix_t = t if self.lockstep else min(t, fix.t_arrival - self.t0_clock)
                    if fix.quality >= self.min_quality:
                        inp.fix = True
                        inp.fix_t = self._fix_t
                        inp.fix_e, inp.fix_n = fix.east, fix.north
                        inp.fix_ve, inp.fix_vn = fix.v_east, fix.v_north
                        inp.fix_heading = fix.heading_rad
                elif gnss.new_heading and fix.quality >= self.min_quality:
                    # the epoch's heading came after its GGA (a serial line delivers an
                    # epoch over several ticks): the same fix again, now with its heading
                    # (the estimator takes only the heading of a fix time it has seen)
                    inp.fix = True
                    inp.fix_t = self._fix_t
                    inp.fix_e, inp.fix_n = fix.east, fix.north
                    inp.fix_ve, inp.fix_vn = fix.v_east, fix.v_north
                    inp.fix_heading = fix.heading_rad
                sin.gnss_age_s = t - self._fix_t
        else:
            sin.gnss_quality, sin.gnss_age_s = 4, 0.0  # no GNSS fitted: odometry only
        c1 = pc()
        started = self._pending_start
        heading0 = math.nan
        if started is not None:
            self._pending_start = None
            if not stack.est.heading_known:
                # no heading source yet (no dual antenna, not moved): the robot stands at
                # the start facing along the path, as the operator placed it
                heading0 = started.sample(0.0)[2]
                stack.est.set_heading(heading0)
            stack.start(started, t)
        stack.estimate(inp)
        if inp.fix and stack.est.rejected_in_row:
            # the estimator's innovation gate refused this fix (a multipath outlier): it
            # gives no position, so it does not refresh the GNSS age; a run of outliers
            # degrades like a silent receiver (DEGRADED, then a controlled stop)
            self._fix_t = fix_t_before
            sin.gnss_age_s = t - fix_t_before
        if self.field.ntrip:
            sin.correction_age_s = self.field.age(t)
        st = plc.status
        sin.encoder_age_s = self._encoder_age(now)
        sin.encoder_distrusted = enc.distrusted(now)
        # the link counts as lost when the exchanges failed for link_grace (a reconnect
        # after one slow reply is not a loss; time the loop was away, trying nothing, does
        # not count), or when the PLC's own watchdog cut the drives while we were driving
        # (outside the reset pulse that arming sends)
        if plc.link_up:
            self._plc_up_t = now
            self._plc_fail_t = math.inf
        elif self._plc_fail_t == math.inf:
            self._plc_fail_t = now
        resetting = now < self._reset_until
        if st.watchdog_tripped and now < self._reset_grace_until and not resetting \
                and now >= self._reset_until + 0.05:
            # the PLC takes a reset only on a rising edge and with a moving life counter: a
            # first pulse it did not see (a loaded PC, a PLC just back) is sent again
            self._reset_until = now + 0.05
            resetting = True
        tripped = (st.watchdog_tripped and not resetting and now >= self._reset_grace_until
                   and self.sup.state in (State.ARMED, State.RUNNING, State.DEGRADED,
                                          State.CONTROLLED_STOP, State.COMMISSIONING))
        sin.plc_link_up = now - self._plc_fail_t <= self.link_grace and not tripped
        sin.plc_estop = st.estop_active
        sin.plc_drive_ready = st.drive_ready
        sin.brake_engaged = st.brake_engaged
        wl, wr = abs(stack.w_l), abs(stack.w_r)
        sin.track_speed_mps = stack.p.r * (wl if wl > wr else wr)
        ctrl = stack.ctrl
        if ctrl is not None:
            up = ctrl.upper
            sin.tracking_error_m = math.hypot(up.e_x, up.e_y)
            sin.torque_saturated = ctrl.lower_l.saturated or ctrl.lower_r.saturated
            if self.trajectory is not None and t - self.t_start > self.run_length:
                sin.trajectory_done = True
        else:
            sin.tracking_error_m = 0.0
            sin.torque_saturated = False
        out = self.sup.step(t, sin)
        if self.autostart and t >= self._autostart_next:
            self._autostart_step(t)
        if self._approach_job is not None or self._after_approach:
            self._approach_step()
        T_l = T_r = 0.0
        ran = out.mode == Mode.RUN and ctrl is not None
        stopper = self.stopper
        if ran:
            T_l, T_r = stack.control(inp)
            self._t_ctl = (T_l, T_r)
            k = out.torque_scale
            T_l *= k
            T_r *= k
        elif out.mode == Mode.RAMP_DOWN and ctrl is not None:
            # the controlled stop: the speed loops take the references down to zero
            if not stopper.active:
                stopper.begin(t, ctrl.w_l_ref, ctrl.w_r_ref, stack.v_meas)
            T_l, T_r = stopper.torques(ctrl, t, dt, stack.w_l, stack.w_r)
        elif ctrl is not None and self.sup.state in (State.DISARMED, State.ARMED,
                                                     State.SAFE_STOP, State.FAULT):
            stack.stop()
            self.trajectory = None
        if stopper.active and out.mode != Mode.RAMP_DOWN:
            stopper.end()
        release = out.brake_release  # only while driving (Supervisor.driving)
        if self.commission.task is not None:
            if self.sup.state is State.COMMISSIONING:
                T_l, T_r, release = self._commission_step(t, dt, inp)
            else:  # the supervisor stopped it (e-stop, stale data...): torque is cut
                self.commission.cancel()
        if not plc.link_up:  # nothing reaches the drives: command zero at once
            T_l = T_r = 0.0
        bad = not (T_l == T_l and T_r == T_r and stack.x == stack.x and stack.phi == stack.phi)
        sin.any_nan = bad
        if bad:
            T_l = T_r = 0.0
        tm = self.limits.max_torque
        T_l = tm if T_l > tm else (-tm if T_l < -tm else T_l)
        T_r = tm if T_r > tm else (-tm if T_r < -tm else T_r)
        c2 = pc()
        cmd = plc.command
        cmd.enable = out.enable
        cmd.brake_release = release
        cmd.reset_faults = resetting
        cmd.torque_l, cmd.torque_r = T_l, T_r
        plc.write(now)
        c3 = pc()
        self._publish(t, T_l, T_r, ctrl if ran else None, inp.fix)
        nan = math.nan
        gy, hd, ve, vn = inp.gyro, inp.fix_heading, inp.fix_ve, inp.fix_vn
        tl, tr = self._t_ctl if ran else (nan, nan)
        self.telemetry.publish_input(
            t, inp.dt, inp.theta_l, inp.theta_r, nan if gy is None else gy, inp.fix,
            inp.fix_t, inp.fix_e, inp.fix_n, nan if ve is None else ve,
            nan if vn is None else vn, nan if hd is None else hd, ran,
            started is not None, heading0, tl, tr, inp.theta_dt)
        if self.log_raw:
            # disarmed nothing is driven: every Nth tick's PLC blocks and CAN frames tell
            # the same story at a tenth of the log (/tick and /input, which the replay
            # tools re-run from, stay at the full rate)
            self._raw_k += 1
            self._publish_raw(t, self.sup.state is not State.DISARMED
                              or self._raw_k % self._raw_idle_every == 0)
        self._last_costs = (c1 - c0, c2 - c1, c3 - c2, plc.wire_s - wire0)

    def _encoder_age(self, now: float) -> float:
        """Encoder data age judged by arrival: the reads that brought no new sample, in
        periods, not the wall time since the last sample (a loop that was away, or woke
        before the card's next frame, did not see the card fall silent). Never more than
        the wall-clock age. The card's timestamps are not used here: read without the
        kernel's receive time, a timestamp's host-side age would include the time the
        loop was away, the very thing not to blame on the card."""
        enc = self.enc
        n = enc.samples
        if n == 0:
            return enc.age(now)  # nothing arrived yet (inf)
        if n != self._enc_samples_seen:
            self._enc_samples_seen = n
            self._enc_empty_reads = 0
        else:
            self._enc_empty_reads += 1
        age = enc.age(now)
        seen = self._enc_empty_reads * self.period
        return seen if seen < age else age

    def _autostart_step(self, t: float) -> None:
        """Arm, then start ``service.autostart`` once the robot can (HIL demo, tests)."""
        state = self.sup.state
        rtk_wait = (self.field.ntrip and self.gnss is not None  # RTK expected: wait for it
                    and (self.gnss.latest is None or self.gnss.latest.quality < 4))
        if state is State.DISARMED and (self.gnss is None or self._fix_t > -math.inf) \
                and not rtk_wait:
            self.handle_request("arm", {})
            self._autostart_next = t + 0.2  # let the PLC's reset pulse clear its latches
        elif state is State.ARMED and self.autostart == "arm":  # arm only: stand armed
            self.autostart = ""
        elif state is State.ARMED and not self.plc.status.watchdog_tripped:
            ok, msg = self.start_trajectory(self.autostart,
                                            self.cfg["service"]["autostart_approach"])
            if ok:
                self.autostart = ""
            else:
                log.warning("autostart %s: %s", self.autostart, msg)
                self._autostart_next = t + 0.5

    def _barrier(self, now: float) -> None:
        """Lockstep: wait until the adapters hold the data the bench sent for this tick."""
        clk, enc, gnss = self.clock, self.enc, self.gnss
        want_e, want_g = clk.enc_samples, clk.gnss_epochs
        deadline = time.monotonic() + 0.5
        while (enc.samples < want_e or (gnss is not None and gnss.parser.seq < want_g)) \
                and time.monotonic() < deadline:
            time.sleep(0.0001)
            enc.read(now)
            if gnss is not None:
                gnss.poll(now)  # the loop reads the port itself (no reader thread)
            self.barrier_waits += 1
        if time.monotonic() >= deadline:
            self.barrier_timeouts += 1

    def _publish(self, t: float, T_l: float, T_r: float, ctrl: Any, fix: bool) -> None:
        s = self.stack
        tel = self.telemetry
        nan = math.nan
        if ctrl is not None:
            up, ref = ctrl.upper, ctrl.ref
            obs = ctrl.observer
            sl, sr = (obs.s_l, obs.s_r) if obs is not None else (nan, nan)
            flags = FLAG_RUNNING | (FLAG_SATURATED if ctrl.lower_l.saturated
                                    or ctrl.lower_r.saturated else 0) \
                | (FLAG_SPEED_LIMITED if up.limited else 0)
            tel.publish_tick(t, s.x, s.y, s.phi, ref[0], ref[1], ref[2], ref[3], ref[4],
                             up.e_x, up.e_y, up.e_phi, s.w_l, s.w_r, ctrl.w_l_ref,
                             ctrl.w_r_ref, T_l, T_r, sl, sr,
                             supervisor=STATE_CODE[self.sup.state],
                             flags=flags | (FLAG_GNSS_FIX if fix else 0))
        else:
            tel.publish_tick(t, s.x, s.y, s.phi, nan, nan, nan, nan, nan, nan, nan, nan,
                             s.w_l, s.w_r, nan, nan, T_l, T_r, nan, nan,
                             supervisor=STATE_CODE[self.sup.state],
                             flags=FLAG_GNSS_FIX if fix else 0)

    def _publish_raw(self, t: float, blocks: bool = True) -> None:
        """This tick's device traffic: PLC blocks and CAN frames (unless ``blocks`` is
        False), complete NMEA sentences."""
        tel, plc = self.telemetry, self.plc
        can_raw = self._can_raw
        if blocks:
            tel.publish_raw(t, RAW_PLC, plc.command_raw, tx=True)
            tel.publish_raw(t, RAW_PLC, plc.status_raw)
            for fid, data in can_raw:
                tel.publish_raw(t, RAW_CAN, data, aux=fid)
        can_raw.clear()
        q = self._nmea_raw
        if q:
            buf = self._nmea_buf
            while q:
                buf += q.popleft()
            *lines, rest = bytes(buf).split(b"\n")
            self._nmea_buf = bytearray(rest[-512:])
            for line in lines:
                if line.strip():
                    tel.publish_raw(t, RAW_NMEA, line)

    def _drain_events(self) -> None:
        for ev in self.sup.drain_events():
            self._all_events.append(ev)
            reason = ev.reason
            self.telemetry.publish_event(ev.t, "state", reason, ev.from_state.value,
                                         ev.to_state.value)
            log.warning("t=%.3f %s -> %s: %s", ev.t, ev.from_state.value, ev.to_state.value,
                        reason)

    def _poll_field(self) -> None:
        """The NTRIP companion's news (a non-blocking pipe read) into events."""
        field = self.field
        field.poll(self.t)
        if field.events:
            self._field_events()

    def _field_events(self) -> None:
        field = self.field
        while field.events:
            kind, text, level = field.events.popleft()
            self.telemetry.publish_event(self.t, kind, text, level=level)

    def _publish_timing(self) -> None:
        if self.field.events:  # the start-up fix check's verdict, without NTRIP too
            self._field_events()
        if self.field.ntrip:  # the correction age etc. into the log every status period
            self.telemetry.publish_event(self.t, "gnss_corrections",
                                         self.field.status_line(self.t))
        snap = self.stats.snapshot()
        lat, stg = snap["lateness"], snap["stages"]
        self.telemetry.publish_timing(
            self.t, snap["period_s"], snap["ticks"], snap["overruns"], lat["p50_us"],
            lat["p99_us"], lat["max_us"], stg["read"]["p50_us"], stg["update"]["p50_us"],
            stg["write"]["p50_us"], stg["wire"]["p50_us"], stg["own"]["p50_us"],
            stg["own"]["p99_us"], stg["work"]["p50_us"], stg["work"]["p99_us"])
        rec = "" if self.recmon.recording else f"{_shout(self.recmon.reason)}; "
        self.notifier.status(f"{self.sup.state.value}; {self.monitor.summary()}; {rec}"
                             f"overruns {snap['overruns']}; "
                             f"lateness p50 {lat['p50_us']:.0f} us; tick work p50 "
                             f"{stg['own']['p50_us']:.0f} us + PLC wire "
                             f"{stg['wire']['p50_us']:.0f} us")

    # ------------------------------------------------------------------ main loop
    def run(self, max_ticks: int | None = None) -> int:
        """Run until SIGTERM/SIGINT (or max_ticks); returns the exit code."""
        # before any thread starts, so that they all inherit it
        self._cpus = os.sched_getaffinity(0)  # before pinning: the recorder's choice
        self.cpu_report = pin_to_cpu(self.cfg["service"]["cpu"])
        log.info("service: %s", self.cpu_report)
        if self.autostart and self.autostart not in (*BUILTIN, "arm"):
            try:  # before the loop runs: the only load that may wait
                self._preloaded[self.autostart] = self.loader.load_now(self.autostart)
            except LoadError as e:
                raise DeviceError(f"service.autostart: {e}") from None
        self.start_devices()
        self.start_recorder()
        if self.clock is None:  # bind only now: the bench starts stepping when we exist
            self.clock = SocketLockstepClock(self.cfg["service"]["lockstep_socket"],
                                             self.period)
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
        svc = self.cfg["service"]
        try:
            if svc["realtime"]:
                rep = setup_realtime(priority=svc["rt_priority"])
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
                self._poll_loader()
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
            if self.sin.loop_gap_s <= self.limits.loop_stall_limit_s:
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
        """What the run's report needs: timing, stops, events, drops, clocks."""
        snap = self.stats.snapshot()
        return {"t": self.t, "t0_clock": self.t0_clock, "lockstep": self.lockstep,
                "timing": snap, "t_start": self.t_start,
                "stops": [s._asdict() for s in self.sup.stops],
                "events": [{"t": e.t, "from": e.from_state.value, "to": e.to_state.value,
                            "reason": e.reason} for e in self._all_events],
                "telemetry": {"records": self.telemetry.records, "dropped": self.telemetry.dropped},
                "barrier_waits": self.barrier_waits,
                "loop_stalls": self.loop_stalls, "loop_stall_max_s": self.loop_stall_max_s,
                "barrier_timeouts": self.barrier_timeouts, "realtime": self.rt_report,
                "cpu": self.cpu_report, "devices": self.device_counters(),
                "recorder": self.recmon.status(),
                "gnss": self.field.summary()}

    def device_counters(self) -> dict[str, dict[str, Any]]:
        """The adapters' and the estimator's counters (copies; for reports, not per tick)."""
        def pick(dev: Any, names: tuple[str, ...]) -> dict[str, Any]:
            return {n: getattr(dev, n) for n in names if hasattr(dev, n)}

        est = self.stack.est
        out = {"plc": pick(self.plc, ("writes", "reads", "errors", "command_errors",
                                      "connects", "connect_failures", "last_error")),
               "encoder": pick(self.enc, ("frames", "samples", "lost", "duplicates",
                                          "unpaired", "bad_frames", "card_resets",
                                          "bus_errors", "resyncs", "bad_bursts",
                                          "drain_limited")),
               "estimator": {"fixes": est.fixes, "rejected": est.rejected}}
        if isinstance(getattr(self.enc, "bad_by_reason", None), dict):
            out["encoder"]["bad_by_reason"] = dict(self.enc.bad_by_reason)
        counters = getattr(self.gnss, "counters", None)
        if isinstance(counters, dict):
            out["gnss"] = dict(counters)
        return out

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
        path = self.cfg["service"]["summary_file"]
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
        if self.recorder is not None:
            self.recorder.send_signal(signal.SIGTERM)
            try:
                self.recorder.wait(10)
            except subprocess.TimeoutExpired:
                self.recorder.kill()
        self._remove_meta()
        if self.clock is not None:
            self.clock.close()


def _shout(reason: str) -> str:
    """"recorder stopped: why" as STATUS shows it: the first words in capitals."""
    head, sep, rest = reason.partition(": ")
    return head.upper() + sep + rest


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
    bad = stale_socket_problem(cfg["service"]["lockstep_socket"], "service.lockstep_socket")
    if bad:  # before any device starts
        print(f"tmrctl run: config error: {bad}", file=sys.stderr)
        return 2
    logging.basicConfig(level=cfg["service"]["log_level"].upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    if cfg["service"]["log_level"] != "debug":  # one line per link change is ours to log
        logging.getLogger("snap7").setLevel(logging.ERROR)
    try:
        svc = Service(cfg)
        max_ticks = None
        if a.duration is not None:
            max_ticks = int(a.duration * cfg["controller"]["inner_rate"])
        return svc.run(max_ticks)
    except DeviceError as e:
        print(f"tmrctl run: device error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - the loop cannot run: systemd must see it
        log.critical("the control loop cannot run: %s: %s", type(e).__name__, e)
        return 1
