"""The robot's control step: sensing -> estimation -> observer + chained controller.

``ControlStack`` is the whole per-tick firmware computation, a pure function of its inputs
and its state: the loop service, the simulator and the replay tool's re-run all call it,
so a recorded run can be recomputed exactly from its recorded inputs.

Inputs per inner tick (``StepInput``): the time and measured dt, both sprocket angles (from
the encoder counter card) and the card-clock step of that sample (``theta_dt``: 0 when the
tick brought no new sample, NaN when unknown), the gyro yaw rate if any, the GNSS fix
delivered this tick if any (its arrival time; the estimator subtracts the configured
latency), and, in simulation with ideal sensing only, the true state instead.

The estimator runs all the time (the robot must know where it is before it is started);
a controller is attached when a trajectory starts and runs on the trajectory's own time.
"""

from __future__ import annotations

import math
from typing import Any

from tmrctl.firmware.controller import ChainedController, build_controller
from tmrctl.firmware.estimator import PoseEstimator, WheelSpeedTracker
from tmrctl.firmware.reference import Trajectory
from tmrctl.firmware.robot import RobotParams


class StepInput:
    """One tick's inputs, reused every tick (no allocation in the loop)."""

    FIELDS = ("t", "dt", "theta_l", "theta_r", "gyro", "fix", "fix_t", "fix_e", "fix_n",
              "fix_ve", "fix_vn", "fix_heading", "ideal", "x", "y", "phi", "w_l", "w_r",
              "v_x", "w", "theta_dt")
    __slots__ = FIELDS

    def __init__(self) -> None:
        for f in self.FIELDS:
            setattr(self, f, 0.0)
        self.gyro = None
        self.fix = False
        self.fix_ve = self.fix_vn = self.fix_heading = None
        self.ideal = False
        self.theta_dt = math.nan  # unknown: the speed trackers take dt

    def as_dict(self) -> dict[str, Any]:
        d = {f: getattr(self, f) for f in self.FIELDS}
        if d["theta_dt"] != d["theta_dt"]:
            d["theta_dt"] = None  # unknown (NaN is no JSON)
        return d

    def load(self, d: dict[str, Any]) -> StepInput:
        for f in self.FIELDS[:-1]:
            setattr(self, f, d[f])
        v = d.get("theta_dt")  # logs from before it was recorded: unknown
        self.theta_dt = math.nan if v is None else v
        return self


class ControlStack:
    """Estimator + (when a trajectory runs) slip observer + upper and lower controllers."""

    __slots__ = ("p", "cfg", "ctrl", "t0", "est", "trk_l", "trk_r", "x", "y", "phi", "w_l",
                 "w_r", "v_meas", "w_meas", "T_l", "T_r", "v_enc")

    def __init__(self, cfg: dict[str, dict[str, Any]], x0: float, y0: float, phi0: float,
                 trajectory: Trajectory | None = None, kappa: float | None = None,
                 pose_known: bool = True) -> None:
        self.cfg = cfg
        self.p = p = RobotParams.from_config(cfg["robot"])
        e = cfg["estimator"]
        self.est = PoseEstimator(p.r, p.b, p.L, cfg["sensors"]["gyro"], 0.5, e["pos_gain"],
                                 e["speed_gain"], e["heading_gain"], e["bias_gain"],
                                 e["gnss_latency"], e["min_course_speed"],
                                 history_s=e["gnss_latency"] + 2.0 / cfg["sensors"]["gnss_rate"],
                                 rate=cfg["controller"]["inner_rate"])
        self.est.reset(x0, y0, phi0, heading_known=pose_known)
        self.trk_l = WheelSpeedTracker(e["speed_bandwidth"])
        self.trk_r = WheelSpeedTracker(e["speed_bandwidth"])
        self.x, self.y, self.phi = x0, y0, phi0
        self.w_l = self.w_r = self.v_meas = self.w_meas = 0.0
        self.v_enc = math.nan  # encoder speed at the GNSS velocity's time (observer)
        self.T_l = self.T_r = 0.0
        self.ctrl: ChainedController | None = None
        self.t0 = 0.0
        if trajectory is not None:
            self.start(trajectory, 0.0, kappa)

    def start(self, trajectory: Trajectory, t0: float, kappa: float | None = None
              ) -> ChainedController:
        """Attach a fresh chained controller following ``trajectory`` from time t0."""
        self.ctrl = build_controller(self.cfg, trajectory, kappa)
        self.t0 = t0
        return self.ctrl

    def stop(self) -> None:
        """Detach the controller (the estimator keeps running)."""
        self.ctrl = None
        self.T_l = self.T_r = 0.0

    def estimate(self, i: StepInput) -> None:
        """Update the pose, sprocket speeds and observer measurements from one tick."""
        if i.ideal:
            self.x, self.y, self.phi = i.x, i.y, i.phi
            self.w_l, self.w_r, self.v_meas, self.w_meas = i.w_l, i.w_r, i.v_x, i.w
            return
        dt = i.dt
        wl = self.trk_l.update(dt, i.theta_l, i.theta_dt)
        wr = self.trk_r.update(dt, i.theta_r, i.theta_dt)
        est = self.est
        gy = i.gyro
        est.propagate(i.t, dt, wl, wr, gy)
        if i.fix:
            est.correct_gnss(i.fix_t - est.latency, i.fix_e, i.fix_n, i.fix_ve, i.fix_vn,
                             i.fix_heading)
        self.x, self.y, self.phi = est.x, est.y, est.phi
        self.w_l, self.w_r = wl, wr
        self.v_meas = est.gnss_v_x if est.fixes else est.v_x
        self.v_enc = est.gnss_v_enc if est.fixes else math.nan
        self.w_meas = gy - est.gyro_bias if gy is not None else est.w

    def control(self, i: StepInput) -> tuple[float, float]:
        """Torque commands (N m) for this tick; zero when no trajectory runs."""
        c = self.ctrl
        if c is None:
            self.T_l = self.T_r = 0.0
        else:
            self.T_l, self.T_r = c.update(i.t - self.t0, i.dt, self.x, self.y, self.phi,
                                          self.w_l, self.w_r, self.v_meas, self.w_meas,
                                          self.v_enc)
        return self.T_l, self.T_r

    def step(self, i: StepInput) -> tuple[float, float]:
        """One inner tick: estimate, then control; returns the torque commands (N m)."""
        self.estimate(i)
        return self.control(i)
