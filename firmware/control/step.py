"""The robot's control step: sensing -> estimation -> observer + chained controller.

``ControlStack.step(inp) -> StepOutput`` is the whole per-tick firmware computation, a
pure function of its inputs and its state: the loop service, the simulator and the replay
tool's re-run all call it, so a recorded run can be recomputed exactly from its recorded
inputs. In order: the start of a trajectory (a field of the input), estimation, then the
observer, the reference, the upper and both lower controllers (or the controlled stop's
speed ramp), the supervisor's torque scale, the NaN guard and the torque clamp.

Inputs per inner tick (``StepInput``): the time and measured dt, both sprocket angles
(from the encoder counter card) and the card-clock step of that sample (``theta_dt``: 0
when the tick brought no new sample, NaN when unknown), the gyro yaw rate if any, the GNSS
fix delivered this tick if any (its arrival time; the estimator subtracts the configured
latency), and, in simulation with ideal sensing only, the true state instead; then the
command part: a trajectory to start with its initial heading, the supervisor's mode and
torque scale, whether the drives are reachable, and direct torques (commissioning).

The step is two halves, :meth:`ControlStack.estimate` and :meth:`ControlStack.control`,
``step`` being both: the loop service calls the supervisor between them, so that it
judges this tick's estimate (a NaN pose, the track speed, a refused fix) before the
controllers run; the simulator and the re-run call ``step``.

The estimator runs all the time (the robot must know where it is before it is started);
a controller is attached when a trajectory starts and runs on the trajectory's own time.
"""

from __future__ import annotations

import math
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.control.chained import ChainedController, build_controller
from tmrctl.firmware.control.estimator import PoseEstimator, WheelSpeedTracker
from tmrctl.firmware.control.reference import Trajectory
from tmrctl.firmware.control.robot import RobotParams
from tmrctl.firmware.safety.stopping import SpeedRampStop

# the supervisor's modes (tmrctl.firmware.safety.supervisor.Mode), as plain ints per tick
ZERO_TORQUE, RAMP_DOWN, RUN = 0, 1, 2
NAN = math.nan


class StepInput:
    """One tick's inputs, reused every tick (no allocation in the loop).

    ``FIELDS`` are the sensed inputs, recorded as ``/input`` and re-run from; the command
    part (``start`` .. ``T_direct_r``) is set by the loop (the simulator leaves it at
    its defaults: run, scale 1, drives reachable)."""

    FIELDS = ("t", "dt", "theta_l", "theta_r", "gyro", "fix", "fix_t", "fix_e", "fix_n",
              "fix_ve", "fix_vn", "fix_heading", "ideal", "x", "y", "phi", "w_l", "w_r",
              "v_x", "w", "theta_dt", "fix_std")
    COMMAND = ("start", "heading0", "mode", "torque_scale", "drives_reachable", "direct",
               "T_direct_l", "T_direct_r")
    __slots__ = FIELDS + COMMAND

    def __init__(self) -> None:
        for f in self.FIELDS:
            setattr(self, f, 0.0)
        self.gyro = None
        self.fix = False
        self.fix_ve = self.fix_vn = self.fix_heading = None
        self.ideal = False
        self.theta_dt = NAN  # unknown: the speed trackers take dt
        self.fix_std = NAN  # the fix's own 1-sigma horizontal error, m (NaN: not given)
        self.start: Trajectory | None = None  # a trajectory to start at this tick
        self.heading0 = NAN  # its initial heading (NaN: the estimate's, or the path's)
        self.mode = RUN  # the supervisor's Mode
        self.torque_scale = 1.0
        self.drives_reachable = True  # False: nothing reaches the drives, command zero
        self.direct = False  # T_direct_* instead of the controllers (commissioning)
        self.T_direct_l = self.T_direct_r = 0.0

    def as_dict(self) -> dict[str, Any]:
        d = {f: getattr(self, f) for f in self.FIELDS}
        for f in ("theta_dt", "fix_std"):
            if d[f] != d[f]:
                d[f] = None  # unknown (NaN is no JSON)
        return d

    def load(self, d: dict[str, Any]) -> StepInput:
        for f in self.FIELDS[:-2]:
            setattr(self, f, d[f])
        for f in ("theta_dt", "fix_std"):  # logs from before they were recorded: unknown
            v = d.get(f)
            setattr(self, f, NAN if v is None else v)
        return self


class StepOutput:
    """One tick's outputs, reused every tick: what the supervisor, the telemetry, the
    simulator and the re-run read. ``est_*`` is the step's estimate (the true pose is the
    simulator's, never here); NaN where a controller quantity does not exist this tick."""

    __slots__ = ("t", "est_x", "est_y", "est_phi", "w_l", "w_r", "v_meas", "fix_rejected",
                 "track_speed", "tracking_error", "ctl_saturated",
                 "x_d", "y_d", "phi_d", "v_d", "w_d", "e_x", "e_y", "e_phi",
                 "w_l_ref", "w_r_ref", "s_l_hat", "s_r_hat", "kappa", "saturated",
                 "speed_limited", "running", "started", "heading0", "detached",
                 "T_ctl_l", "T_ctl_r", "T_l", "T_r", "nan")

    def __init__(self) -> None:
        self.t = 0.0
        self.est_x = self.est_y = self.est_phi = 0.0  # pose estimate, m, m, rad
        self.w_l = self.w_r = 0.0  # estimated sprocket speeds, rad/s
        self.v_meas = 0.0  # encoder-independent body speed (observer), m/s
        self.fix_rejected = False  # this tick's fix refused by the innovation gate
        self.track_speed = 0.0  # max |r w| of the two tracks, m/s
        self.tracking_error = 0.0  # |e| of the controller's last step, m (0: none)
        self.ctl_saturated = False  # a lower loop at its limit in the last step
        self.x_d = self.y_d = self.phi_d = self.v_d = self.w_d = NAN  # reference
        self.e_x = self.e_y = self.e_phi = NAN  # tracking errors, m, m, rad
        self.w_l_ref = self.w_r_ref = NAN  # sprocket speed references, rad/s
        self.s_l_hat = self.s_r_hat = NAN  # slip estimates
        self.kappa = NAN  # observer gain
        self.saturated = False  # a lower loop hit its torque limit
        self.speed_limited = False  # the upper command was at the wheel-speed limit
        self.running = False  # the controller was stepped this tick
        self.started = False  # a trajectory was started at this tick
        self.heading0 = NAN  # the heading set at that start (NaN: the estimate kept)
        self.detached = False  # the controller was detached at this tick (idle mode)
        self.T_ctl_l = self.T_ctl_r = NAN  # the controller's torques (running only), N m
        self.T_l = self.T_r = 0.0  # the torque command, N m: scaled, guarded, clamped
        self.nan = False  # a NaN in the estimate or the torques: command zero


class ControlStack:
    """Estimator + (when a trajectory runs) slip observer + upper and lower controllers."""

    __slots__ = ("p", "cfg", "ctrl", "t0", "est", "trk_l", "trk_r", "x", "y", "phi", "w_l",
                 "w_r", "v_meas", "w_meas", "T_l", "T_r", "v_obs", "out", "stopper",
                 "torque_max", "_filled", "_r")

    def __init__(self, cfg: Config, x0: float, y0: float, phi0: float,
                 trajectory: Trajectory | None = None, kappa: float | None = None,
                 pose_known: bool = True, robot: RobotParams | None = None) -> None:
        self.cfg = cfg
        # robot: the caller's RobotParams of cfg.robot, built once per run
        self.p = p = RobotParams.from_config(cfg.robot) if robot is None else robot
        e = cfg.estimator
        self.est = PoseEstimator(p.r, p.b, p.L, cfg.sensors.gyro, 0.5,
                                 **{k: getattr(e, k) for k in PoseEstimator.NOISE_KEYS},
                                 J=p.J, mu_w=p.mu_w,
                                 latency=e.gnss_latency,
                                 min_course_speed=e.min_course_speed,
                                 history_s=e.gnss_latency + 2.0 / cfg.sensors.gnss_rate,
                                 rate=cfg.controller.inner_rate)
        self.est.reset(x0, y0, phi0, heading_known=pose_known)
        self.trk_l = WheelSpeedTracker(e.speed_bandwidth)
        self.trk_r = WheelSpeedTracker(e.speed_bandwidth)
        self.x, self.y, self.phi = x0, y0, phi0
        self.w_l = self.w_r = self.v_meas = self.w_meas = 0.0
        self.v_obs = math.nan  # the observer's forward speed (RTK: the estimator's)
        self.T_l = self.T_r = 0.0
        self.torque_max = p.torque_max  # the clamp: the PLC's torque range
        self._r = p.r
        # the controlled stop (Mode.RAMP_DOWN): the speed loops ramp to zero
        self.stopper = SpeedRampStop(p.r, cfg.safety.controlled_stop_decel,
                                     1.0 + p.m * p.r * p.r / (2.0 * p.J))
        self.out = StepOutput()
        self._filled: ChainedController | None = None  # the controller out's fields are of
        self.out.est_x, self.out.est_y, self.out.est_phi = x0, y0, phi0
        self.ctrl: ChainedController | None = None
        self.t0 = 0.0
        if trajectory is not None:
            self.start(trajectory, 0.0, kappa)

    def start(self, trajectory: Trajectory, t0: float, kappa: float | None = None
              ) -> ChainedController:
        """Attach a fresh chained controller following ``trajectory`` from time t0."""
        self.ctrl = build_controller(self.cfg, trajectory, kappa, self.p)
        self.t0 = t0
        return self.ctrl

    def stop(self) -> None:
        """Detach the controller (the estimator keeps running)."""
        self.ctrl = None
        self.T_l = self.T_r = 0.0

    def step(self, i: StepInput) -> StepOutput:
        """One inner tick: :meth:`estimate`, then :meth:`control`."""
        self.estimate(i)
        return self.control(i)

    def estimate(self, i: StepInput) -> StepOutput:
        """Start ``i.start`` if given, then update the pose, sprocket speeds and observer
        measurements from one tick; the output's estimate part is this tick's."""
        out = self.out
        out.t = i.t
        traj = i.start
        out.started = traj is not None
        out.heading0 = NAN
        if traj is not None:
            est = self.est
            h0 = i.heading0
            if h0 == h0:  # given (a re-run of a recorded start)
                est.set_heading(h0)
                out.heading0 = h0
            elif not est.heading_known:
                # no heading source yet (no dual antenna, not moved): the robot stands at
                # the start facing along the path, as the operator placed it
                out.heading0 = h0 = traj.sample(0.0)[2]
                est.set_heading(h0)
            self.start(traj, i.t)
        if i.ideal:
            self.x, self.y, self.phi = i.x, i.y, i.phi
            self.w_l, self.w_r, self.v_meas, self.w_meas = i.w_l, i.w_r, i.v_x, i.w
            out.fix_rejected = False
        else:
            dt = i.dt
            wl = self.trk_l.update(dt, i.theta_l, i.theta_dt)
            wr = self.trk_r.update(dt, i.theta_r, i.theta_dt)
            est = self.est
            gy = i.gyro
            # odometry at the trackers' lag-free rates; the torque the drives got since the
            # last tick (the slip model's force)
            est.propagate(i.t, dt, self.trk_l.rate, self.trk_r.rate, gy, out.T_l, out.T_r)
            if i.fix:
                est.correct_gnss(i.fix_t - est.latency, i.fix_e, i.fix_n, i.fix_ve, i.fix_vn,
                                 i.fix_heading, std=i.fix_std)
                out.fix_rejected = est.rejected_in_row > 0
            else:
                out.fix_rejected = False
            self.x, self.y, self.phi = est.x, est.y, est.phi
            self.w_l, self.w_r = wl, wr
            fixes = est.fixes
            self.v_meas = est.gnss_v_x if fixes else est.v_x
            self.v_obs = est.v_x  # of now, GNSS-anchored, with its slip model
            self.w_meas = gy - est.gyro_bias if gy is not None else est.w
        out.est_x, out.est_y, out.est_phi = self.x, self.y, self.phi
        wl, wr = self.w_l, self.w_r
        out.w_l, out.w_r, out.v_meas = wl, wr, self.v_meas
        # for the supervisor: the track speed, and the controller's tracking error and
        # saturation as of its last step (one tick old here: the control comes after)
        wl, wr = abs(wl), abs(wr)
        out.track_speed = self._r * (wl if wl > wr else wr)
        c = self.ctrl
        if c is None:
            out.tracking_error, out.ctl_saturated = 0.0, False
        else:
            up = c.upper
            out.tracking_error = math.hypot(up.e_x, up.e_y)
            out.ctl_saturated = c.lower_l.saturated or c.lower_r.saturated
        return out

    def control(self, i: StepInput) -> StepOutput:
        """This tick's torque commands (N m) from ``i.mode``: RUN steps the controller (its
        torques times ``i.torque_scale``), RAMP_DOWN ramps the speed loops to zero,
        ZERO_TORQUE detaches the controller; ``i.direct`` takes the given torques instead.
        Then zero if the drives are unreachable or anything is NaN, and the clamp."""
        out = self.out
        c = self.ctrl
        mode = i.mode
        stopper = self.stopper
        out.running = out.detached = False
        T_l = T_r = 0.0
        if c is not None:
            if mode == RUN:
                T_l, T_r = c.update(i.t - self.t0, i.dt, self.x, self.y, self.phi, self.w_l,
                                    self.w_r, self.v_meas, self.w_meas, self.v_obs)
                out.running = True
                out.T_ctl_l, out.T_ctl_r = T_l, T_r
                k = i.torque_scale
                T_l *= k
                T_r *= k
            elif mode == RAMP_DOWN:
                if not stopper.active:
                    stopper.begin(i.t, c.w_l_ref, c.w_r_ref, self.v_meas)
                T_l, T_r = stopper.torques(c, i.t, i.dt, self.w_l, self.w_r)
            else:
                self.stop()
                out.detached = True
        self.T_l, self.T_r = T_l, T_r
        if stopper.active and mode != RAMP_DOWN:
            stopper.end()
        if out.running:
            ll, lr = c.lower_l, c.lower_r  # type: ignore[union-attr]
            out.w_l_ref, out.w_r_ref = c.w_l_ref, c.w_r_ref  # type: ignore[union-attr]
            out.saturated = ll.saturated or lr.saturated
            obs = c.observer  # type: ignore[union-attr]
            if obs is not None:
                out.s_l_hat, out.s_r_hat = obs.s_l, obs.s_r
            if self._filled is not c or (c.tick - 1) % c.outer_every == 0:  # type: ignore[union-attr]
                # what changes at the outer rate only: the reference, the errors, the limit
                self._filled = c
                up, ref = c.upper, c.ref  # type: ignore[union-attr]
                out.x_d, out.y_d, out.phi_d, out.v_d, out.w_d = ref[:5]
                out.e_x, out.e_y, out.e_phi = up.e_x, up.e_y, up.e_phi
                out.speed_limited = up.limited
                out.kappa = obs.kappa if obs is not None else NAN
                if obs is None:
                    out.s_l_hat = out.s_r_hat = NAN
        elif self._filled is not None:
            self._filled = None
            out.x_d = out.y_d = out.phi_d = out.v_d = out.w_d = NAN
            out.e_x = out.e_y = out.e_phi = out.w_l_ref = out.w_r_ref = NAN
            out.s_l_hat = out.s_r_hat = out.kappa = out.T_ctl_l = out.T_ctl_r = NAN
            out.saturated = out.speed_limited = False
        if i.direct:
            T_l, T_r = i.T_direct_l, i.T_direct_r
        if not i.drives_reachable:  # nothing reaches the drives: command zero at once
            T_l = T_r = 0.0
        bad = not (T_l == T_l and T_r == T_r and self.x == self.x and self.phi == self.phi)
        out.nan = bad
        if bad:
            T_l = T_r = 0.0
        tm = self.torque_max
        out.T_l = tm if T_l > tm else (-tm if T_l < -tm else T_l)
        out.T_r = tm if T_r > tm else (-tm if T_r < -tm else T_r)
        return out
