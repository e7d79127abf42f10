"""The chained controller: slip observer + upper kinematic law feeding two wheel-speed loops.

As in ros2_control's chained controllers, the upper controller's outputs (sprocket speed
references and their feed-forward derivatives) are the lower controllers' reference
interfaces. The lower loops and the observer run every inner tick; the upper controller
runs every ``outer_every``-th tick. Between outer ticks the speed reference is advanced
along its feed-forward derivative and passed through a first-order smoother with the
outer period as time constant, so the lower loops see no 50 Hz staircase.
"""

from __future__ import annotations

import math

from tmrctl.firmware.config import Config
from tmrctl.firmware.control.kinematic import (
    IntegralSlidingModeKinematics,
    KinematicController,
    PidKinematics,
)
from tmrctl.firmware.control.observer import SlipObserver
from tmrctl.firmware.control.reference import Trajectory
from tmrctl.firmware.control.robot import RobotParams
from tmrctl.firmware.control.speed_loops import PiSpeedLoop, SpeedLoop, SuperTwistingSpeedLoop


class ChainedController:
    """Observer + upper + lower_l + lower_r, stepped at the inner rate."""

    __slots__ = ("upper", "lower_l", "lower_r", "observer", "trajectory", "outer_every",
                 "tick", "t_outer", "ref", "w_l_ref", "w_r_ref", "T_l", "T_r", "_started")

    def __init__(self, upper: KinematicController, lower_l: SpeedLoop, lower_r: SpeedLoop,
                 observer: SlipObserver | None, trajectory: Trajectory, outer_every: int
                 ) -> None:
        self.upper, self.lower_l, self.lower_r = upper, lower_l, lower_r
        self.observer = observer
        self.trajectory = trajectory
        self.outer_every = max(1, outer_every)
        self.reset()

    def reset(self) -> None:
        self.tick = 0
        self.t_outer = 0.0
        self.ref = self.trajectory.sample(0.0)
        self.w_l_ref = self.w_r_ref = 0.0
        self.T_l = self.T_r = 0.0
        self._started = False
        self.upper.reset()
        self.lower_l.reset()
        self.lower_r.reset()
        if self.observer is not None:
            self.observer.reset()

    def update(self, t: float, dt: float, x: float, y: float, phi: float, w_l: float,
               w_r: float, v_meas: float, w_meas: float, v_obs: float = math.nan
               ) -> tuple[float, float]:
        """One inner tick. Pose (m, rad), sprocket speeds (rad/s), encoder-independent
        body speed and yaw rate (the upper law's lag detection; and the observer's, unless
        ``v_obs`` gives the observer a forward speed of its own: with RTK the estimator's
        speed of now, docs/model.md 5). Returns torque commands (N m)."""
        up, ll, lr = self.upper, self.lower_l, self.lower_r
        obs = self.observer
        if obs is not None:
            s_l, s_r = obs.update(t, dt, w_l, w_r, v_meas if v_obs != v_obs else v_obs,
                                  w_meas, ll.saturated or lr.saturated or up.limited
                                  or up.yaw_lagging or up.speed_lagging)
        else:
            s_l = s_r = 0.0
        if self.tick % self.outer_every == 0:
            self.ref = self.trajectory.sample(t)
            up.update(t, dt * self.outer_every, x, y, phi, self.ref, s_l, s_r, w_meas, v_meas)
            self.t_outer = t
        self.tick += 1
        h = t - self.t_outer
        wl_ref = up.w_l_ref + up.dw_l_ref * h
        wr_ref = up.w_r_ref + up.dw_r_ref * h
        if self._started:
            a = 1.0 / self.outer_every
            wl_ref = self.w_l_ref + up.dw_l_ref * dt + a * (wl_ref - self.w_l_ref)
            wr_ref = self.w_r_ref + up.dw_r_ref * dt + a * (wr_ref - self.w_r_ref)
        self._started = True
        self.w_l_ref, self.w_r_ref = wl_ref, wr_ref
        self.T_l = ll.update(t, dt, wl_ref, up.dw_l_ref, w_l)
        self.T_r = lr.update(t, dt, wr_ref, up.dw_r_ref, w_r)
        return self.T_l, self.T_r


def build_controller(cfg: Config, trajectory: Trajectory, kappa: float | None = None,
                     robot: RobotParams | None = None) -> ChainedController:
    """Build the chained controller named by controller.type from a validated config;
    ``robot``: the RobotParams of cfg.robot when the caller holds them already."""
    p = RobotParams.from_config(cfg.robot) if robot is None else robot
    c, o = cfg.controller, cfg.observer
    upper: KinematicController
    lower: tuple[SpeedLoop, SpeedLoop]
    observer: SlipObserver | None = None
    # crab-angle feed-forward (eqs 2, 8) on the nominal lateral friction; the reference's
    # sprocket acceleration is bounded to what half the torque range can produce
    crab = {"L": p.L if c.crab_feedforward else 0.0, "mu_t": c.mu_t,
            "wheel_accel_max": 0.5 * p.torque_max / p.J}
    if c.type == "smc":
        upper = IntegralSlidingModeKinematics(
            p.r, p.b, p.wheel_speed_max, lambda1=c.lambda1, k_y=c.k_y,
            alpha1=c.alpha1, alpha2=c.alpha2, k_a0=c.k_a0, k_b0=c.k_b0,
            k_a_max=c.k_a_max, k_b_max=c.k_b_max, dead_zone=c.dead_zone,
            leakage=c.leakage, slip_compensation=c.slip_compensation,
            k_yaw_rate=c.k_yaw_rate, **crab)
        lower = tuple(SuperTwistingSpeedLoop(  # type: ignore[assignment]
            p.J, p.mu_w, p.torque_max, p.torque_lag, mu1=c.mu1, mu2=c.mu2,
            mu3=c.mu3, mu4=c.mu4, delta_s=c.delta_s,
            delta_i=c.delta_i) for _ in range(2))
        observer = SlipObserver(o.kappa if kappa is None else kappa, p.r, p.b,
                                o.hold_speed, o.s_min, o.s_max,
                                o.freeze_on_saturation)
    else:
        upper = PidKinematics(p.r, p.b, p.wheel_speed_max, kp=c.kp, ki=c.ki,
                              k_y=c.k_y, **crab)
        lower = tuple(PiSpeedLoop(  # type: ignore[assignment]
            p.J, p.mu_w, p.torque_max, p.torque_lag, kp=c.inner_kp, ki=c.inner_ki)
            for _ in range(2))
    outer_every = max(1, int(math.floor(c.inner_rate / c.outer_rate + 0.5)))
    return ChainedController(upper, lower[0], lower[1], observer, trajectory, outer_every)
