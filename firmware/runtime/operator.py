"""The operator's side of the loop: requests, trajectory starts, approaches, autostart,
commissioning.

Requests come from the control socket (polled by the loop thread between ticks) or from
``service.autostart`` (within a tick, after the supervisor): arm, disarm, reset, stop,
start, commission. A start is a request here and a field of the next tick's step input
(:attr:`~tmrctl.firmware.control.step.StepInput.start`): the controller is attached at the
start of that tick, so that a recorded run can be recomputed exactly. Nothing here
touches the file system in the loop thread (trajectory files load in
firmware/runtime/trajectory_loader.py; an approach is planned in a short-lived thread).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.control import approach as approach_mod
from tmrctl.firmware.control import reference
from tmrctl.firmware.control.step import StepInput, StepOutput
from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.io.telemetry import WARNING
from tmrctl.firmware.runtime.trajectory_loader import BUILTIN, TrajectoryLoader, lexical_check
from tmrctl.firmware.safety.commissioning import (
    TASKS,
    CommissionError,
    Commissioning,
    CommissionLimits,
)
from tmrctl.firmware.safety.device_health import plc_mismatch
from tmrctl.firmware.safety.supervisor import State, Supervisor, SupervisorInputs, SupervisorOutput

log = logging.getLogger("tmrctl.run")


class Operator:
    """Requests, trajectory starts and autostart (see the module docstring)."""

    def __init__(self, cfg: Config, sup: Supervisor, stack: Any, io: Any,
                 bc: Any, monitor: Any, field: Any, not_recording: Callable[[], str],
                 status: Callable[[], dict[str, Any]]) -> None:
        self.cfg = cfg
        self.sup, self.stack, self.io, self.bc = sup, stack, io, bc
        self.monitor, self.field = monitor, field
        self.not_recording = not_recording  # why arm/start are refused for want of a log
        self.status = status
        svc = cfg.service
        self.commission = Commissioning(CommissionLimits.from_config(cfg))
        self.t = 0.0  # loop time and clock time of the current (or last) tick
        self.now = 0.0
        self.trajectory: reference.Trajectory | None = None
        self.run_length = math.inf  # a run ends after reference.run_length(path, sim.duration)
        self.t_start = 0.0
        self._pending_start: reference.Trajectory | None = None
        # trajectory files: loaded off the loop thread (firmware/runtime/trajectory_loader.py)
        self.loader = TrajectoryLoader(svc.trajectory_dir, cfg.trajectory.speed)
        self._preloaded: dict[str, reference.Trajectory] = {}  # autostart, before the loop
        self._load_approach = (-1, False)  # the file load in flight: its seq, --approach
        self.load_outcome: dict[str, Any] | None = None  # how the last file start ended
        self._cancel_load = 0  # loads up to this seq were cancelled by stop/disarm
        self._approach_job: tuple[threading.Thread, dict[str, Any], str] | None = None
        self._after_approach = ""  # the trajectory to start once the approach is driven
        self.autostart = svc.autostart
        self._autostart_next = 0.0

    # ------------------------------------------------------------------ per tick
    def before_step(self, t: float, now: float, inp: StepInput) -> None:
        """The start requested since the last tick (if any) into this tick's input."""
        self.t, self.now = t, now
        inp.start = self._pending_start
        self._pending_start = None

    def judge(self, t: float, sin: SupervisorInputs) -> None:
        """The run's end (run length reached) into the supervisor's inputs."""
        if self.stack.ctrl is not None and self.trajectory is not None \
                and t - self.t_start > self.run_length:
            sin.trajectory_done = True

    def after_supervise(self, t: float, dt: float, inp: StepInput, cmd: SupervisorOutput
                        ) -> bool:
        """Autostart and approach (they may arm or start), then the supervisor's command
        into the step's input (mode, torque scale; a commissioning task's torques).
        Returns the brake-release flag to send."""
        if self.autostart and t >= self._autostart_next:
            self._autostart_step(t)
        if self._approach_job is not None or self._after_approach:
            self._approach_step()
        inp.mode = cmd.mode
        inp.torque_scale = cmd.torque_scale
        release = cmd.brake_release  # only while driving (Supervisor.driving)
        inp.direct = False
        if self.commission.task is not None:
            if self.sup.state is State.COMMISSIONING:
                inp.direct = True
                inp.T_direct_l, inp.T_direct_r, release = self._commission_step(t, dt, inp)
            else:  # the supervisor stopped it (e-stop, stale data...): torque is cut
                self.commission.cancel()
        return release

    def after_step(self, out: StepOutput) -> None:
        if out.detached:  # the supervisor went idle: the run is over
            self.trajectory = None

    def handle_request(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        """The control socket's handler (runs in the loop thread, between ticks)."""
        t = self.t
        if cmd == "status":
            return {"ok": True, "status": self.status()}
        no_log = self.not_recording() if cmd in ("arm", "start") else ""
        if no_log:
            ok, msg = False, no_log
        elif cmd == "arm":
            self.io.request_reset(self.now)  # clears the PLC's latched watchdog
            why = self.arm_blockers()
            ok, msg = (False, "cannot arm: " + "; ".join(why)) if why else self.sup.arm(t)
        elif cmd == "disarm":
            self._cancel_load = self.loader.seq  # a file still loading does not start
            ok, msg = self.sup.disarm(t)
            self.stack.stop()
            self.commission.cancel()
            self._after_approach = ""
        elif cmd == "reset":
            self.io.request_reset(self.now)  # clear the PLC's latches as well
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
                self.bc.telemetry.publish_event(t, "operator", f"{cmd}: {msg}")
                return {"ok": True, "message": msg, "loading": self.loader.seq}
        elif cmd == "commission":
            return self.commission_request(args)
        else:
            return {"ok": False, "error": f"unknown command {cmd!r}"}
        if ok:
            self.bc.telemetry.publish_event(t, "operator", f"{cmd}: {msg}")
        else:  # the journal and the log's events say what was refused and why
            log.warning("refused %s: %s", cmd, msg)
            self.bc.telemetry.publish_event(t, "refused", f"{cmd}: {msg}", level=WARNING)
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
        blocker = self.not_recording()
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
        self.bc.telemetry.publish_event(self.t, "operator", f"commission {what}: {started}")
        return {"ok": True, "message": started}

    def _commission_step(self, t: float, dt: float, inp: StepInput) -> tuple[float, float,
                                                                              bool]:
        """One tick of the commissioning task; ends it in the supervisor when done."""
        m = self.commission.meas
        st = self.io.plc.status
        m.w_l, m.w_r = self.stack.w_l, self.stack.w_r
        m.theta_l, m.theta_r, m.gyro = inp.theta_l, inp.theta_r, inp.gyro
        m.drive_speed_l, m.drive_speed_r = st.speed_l, st.speed_r
        m.drive_torque_l, m.drive_torque_r = st.torque_l, st.torque_r
        T_l, T_r, release = self.commission.step(t, dt)
        if self.commission.task is None:
            rep = self.commission.last_report or {}
            self.sup.end_commissioning(t, str(rep.get("ended", rep.get("aborted", "done"))))
            self.bc.telemetry.publish_event(t, "commission", json.dumps(rep, default=str)[:4000])
            log.info("commissioning %s: %s", rep.get("task"), json.dumps(rep, default=str))
        return T_l, T_r, release

    def arm_blockers(self) -> list[str]:
        """What keeps the service from arming beyond the supervisor's own checks: a
        required device that is not healthy, a PLC whose settings differ from ours."""
        self.monitor.poll(self.t)
        why = self.monitor.unhealthy()
        if self.io.plc.link_up and self.io.plc.reads:  # the STATUS block is this PLC's
            why += plc_mismatch(self.io.plc.status, self.cfg)
        return why

    def start_trajectory(self, name: str, approach: bool = False) -> tuple[bool, str]:
        """Start a built-in path now, or hand a file to the loader (the start follows
        in ``_poll_loader``; nothing here touches the file system)."""
        ok, msg = self.sup.start_check()
        if not ok:
            return False, msg
        blocker = self.not_recording()
        if blocker:
            return False, blocker
        tr = self.cfg.trajectory
        if name in self._preloaded:
            return self._start_with(self._preloaded[name], name, approach)
        if name not in BUILTIN:
            why = lexical_check(name, self.loader.trajectory_dir)
            if why is not None:
                return False, f"trajectory {name}: {why}"
            if self.loader.busy:
                return False, "a trajectory file is still loading; try again"
            self._load_approach = (self.loader.submit(name), approach)
            return True, f"loading {name}; the start follows (see status trajectory_load)"
        try:
            traj = reference.make(name, tr.speed, tr.circle_radius, tr.line_length,
                                  tr.precision)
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
        elif self.not_recording():  # the recorder may have stopped during the load
            ok, msg = False, f"{self.not_recording()} (when {res.name} loaded)"
        else:  # as asked: with --approach, the approach is planned now, from here
            seq, approach = self._load_approach
            ok, msg = self._start_with(res.trajectory, res.name, approach and seq == res.seq)
        self.load_outcome = {"seq": res.seq, "ok": ok, "message": msg,
                             "load_s": round(res.seconds, 3)}
        if ok:
            self.bc.telemetry.publish_event(self.t, "operator", f"start: {msg}")
        else:
            log.warning("start %s refused: %s", res.name, msg)

    def _start_with(self, traj: reference.Trajectory, name: str,
                    approach: bool = False) -> tuple[bool, str]:
        # from standstill, without a step
        traj = reference.soft_start(traj, self.cfg.trajectory.ramp_s)
        try:
            run_length = reference.run_length(traj, self.cfg.sim.duration)
        except reference.TrajectoryError as e:
            return False, str(e)
        x0, y0, h0 = traj.sample(0.0)[:3]
        d = math.hypot(self.stack.x - x0, self.stack.y - y0)
        limit = self.cfg.safety.start_distance
        if approach:
            return self._plan_approach(name, x0, y0, h0, d)
        if d > limit:
            return False, (f"robot is {d:.2f} m from the start of {traj.name} "
                           f"(allowed {limit:.2f} m): drive there with `tmrctl ctl start "
                           f"--trajectory {name} --approach`, or place the robot at the start")
        hlim = self.cfg.safety.start_heading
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
            self.io.sin.trajectory_done = False
            self.bc.telemetry.publish_event(self.t, "start", name)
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
        tr = self.cfg.trajectory
        args = (self.stack.x, self.stack.y, self.stack.phi, x0, y0, phi0,
                tr.approach_speed, tr.approach_accel, tr.approach_max_curvature,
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
                      f"{tr.approach_speed:g} m/s); then {name}")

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
                self.bc.telemetry.publish_event(self.t, "refused", f"start --approach: {msg}",
                                             level=WARNING)
        elif self._after_approach:
            state = self.sup.state
            if state is State.ARMED and self.trajectory is None:  # the approach is done
                name, self._after_approach = self._after_approach, ""
                ok, msg = self.start_trajectory(name)
                if not ok:
                    log.warning("refused start %s after the approach: %s", name, msg)
                    self.bc.telemetry.publish_event(self.t, "refused", f"start: {msg}",
                                                 level=WARNING)
            elif state not in (State.RUNNING, State.DEGRADED, State.CONTROLLED_STOP,
                               State.ARMED):
                self._after_approach = ""  # stopped by a fault or the operator: no run

    def _autostart_step(self, t: float) -> None:
        """Arm, then start ``service.autostart`` once the robot can (HIL demo, tests)."""
        state = self.sup.state
        gnss = self.io.gnss
        rtk_wait = (self.field.ntrip and gnss is not None  # RTK expected: wait for it
                    and (gnss.latest is None or gnss.latest.quality < Quality.FIXED))
        if state is State.DISARMED and (self.io.gnss is None or self.io.fix_t > -math.inf) \
                and not rtk_wait:
            self.handle_request("arm", {})
            self._autostart_next = t + 0.2  # let the PLC's reset pulse clear its latches
        elif state is State.ARMED and self.autostart == "arm":  # arm only: stand armed
            self.autostart = ""
        elif state is State.ARMED and not self.io.plc.status.watchdog_tripped:
            ok, msg = self.start_trajectory(self.autostart,
                                            self.cfg.service.autostart_approach)
            if ok:
                self.autostart = ""
            else:
                log.warning("autostart %s: %s", self.autostart, msg)
                self._autostart_next = t + 0.5

