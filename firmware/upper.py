"""Upper (kinematic) controllers: pose error -> left/right sprocket speed references.

``IntegralSlidingModeKinematics`` implements eqs 32-39 as corrected in docs/model.md;
``PidKinematics`` is the baseline of Table 2 with the same error signals and the same
reference feed-forward. Both are chained into the lower wheel-speed loops: their outputs
(w_l*, w_r*, and the feed-forward derivatives w_l*', w_r*') are the lower loops' inputs.
"""

from __future__ import annotations

import math

from tmrctl.firmware.reference import RefState
from tmrctl.firmware.robot import wrap_angle


class KinematicController:
    """Common part: body-frame errors (eq 32), the folded heading surface, wheel mapping."""

    __slots__ = ("r", "b", "k_y", "w_max", "int_limit", "e_x", "e_y", "e_phi", "sigma",
                 "v_cmd", "w_cmd", "w_l_ref", "w_r_ref", "dw_l_ref", "dw_r_ref", "int_ex",
                 "int_sigma", "limited", "s_comp_min", "s_comp_max")

    def __init__(self, r: float, b: float, k_y: float, wheel_speed_max: float) -> None:
        self.r, self.b, self.k_y, self.w_max = r, b, k_y, wheel_speed_max
        self.int_limit = 2.0
        self.s_comp_min, self.s_comp_max = -0.3, 0.4
        self.reset()

    def reset(self) -> None:
        self.e_x = self.e_y = self.e_phi = self.sigma = 0.0
        self.v_cmd = self.w_cmd = 0.0
        self.w_l_ref = self.w_r_ref = self.dw_l_ref = self.dw_r_ref = 0.0
        self.int_ex = self.int_sigma = 0.0
        self.limited = False

    def _errors(self, x: float, y: float, phi: float, ref: RefState) -> None:
        """Eq 32: errors robot minus reference in the robot frame; eq 33's sigma."""
        dx, dy = x - ref[0], y - ref[1]
        c, s = math.cos(phi), math.sin(phi)
        self.e_x = c * dx + s * dy
        self.e_y = -s * dx + c * dy
        self.e_phi = wrap_angle(phi - ref[2])
        at = math.atan(self.k_y * self.e_y)
        self.sigma = self.e_phi + (at if ref[3] >= 0.0 else -at)

    def _feedforward(self, ref: RefState) -> tuple[float, float]:
        """Reference feed-forward of (v*, w*) that cancels the error kinematics."""
        v_d, w_d = ref[3], ref[4]
        e_y, k_y = self.e_y, self.k_y
        v = v_d * math.cos(self.e_phi) - w_d * e_y
        w = w_d - k_y * abs(v_d) * math.sin(self.e_phi) / (1.0 + k_y * k_y * e_y * e_y)
        return v, w

    def _to_wheels(self, v: float, w: float, ref: RefState, s_l: float, s_r: float) -> None:
        """Eq 39 with slip compensation: body (v*, w*) -> sprocket speeds, limited.

        The slip used for compensation is clipped to [s_comp_min, s_comp_max]: dividing by
        (1 - s) is positive feedback when the slip comes from the load, so it is bounded.
        """
        hb = 0.5 * self.b
        lo, hi = self.s_comp_min, self.s_comp_max
        s_l = lo if s_l < lo else (hi if s_l > hi else s_l)
        s_r = lo if s_r < lo else (hi if s_r > hi else s_r)
        cl = self.r * (1.0 - s_l)
        cr = self.r * (1.0 - s_r)
        wl = (v - hb * w) / cl
        wr = (v + hb * w) / cr
        big = abs(wl) if abs(wl) > abs(wr) else abs(wr)
        self.limited = big > self.w_max
        if self.limited:  # scale both: keep the curvature, respect the limit
            k = self.w_max / big
            wl *= k
            wr *= k
        self.v_cmd, self.w_cmd = v, w
        self.w_l_ref, self.w_r_ref = wl, wr
        dv, dw = ref[5], ref[6]
        self.dw_l_ref = (dv - hb * dw) / cl
        self.dw_r_ref = (dv + hb * dw) / cr

    def _integrate(self, dt: float) -> None:
        """Integrate the errors, except while the last command hit the speed limit."""
        if self.limited:
            return
        lim = self.int_limit
        ix = self.int_ex + self.e_x * dt
        isg = self.int_sigma + self.sigma * dt
        self.int_ex = lim if ix > lim else (-lim if ix < -lim else ix)
        self.int_sigma = lim if isg > lim else (-lim if isg < -lim else isg)


class IntegralSlidingModeKinematics(KinematicController):
    """Integral sliding-mode kinematic law with bounded adaptive gains (eqs 32-39).

    Surfaces (eq 33): s_1 = e_x + lambda_1 int e_x, s_3 = sigma + lambda_1 int sigma,
    sigma = e_phi + atan(k_y e_y) sgn(v_d). Switching terms (eq 37, "sin" read as sign,
    cross terms dropped): u_i = -k_a |s_i|^(1/2) sign(s_i) - k_b s_i, the first term
    smoothed within the dead zone d as s_i / sqrt(|s_i| + d). Adaptation (eq 38) with the
    dead zone, sigma-modification leakage toward k_0 and a cap.
    """

    __slots__ = ("lam", "alpha1", "alpha2", "k_a0", "k_b0", "k_a_max", "k_b_max", "dead",
                 "leak", "slip_comp", "k1", "k2", "k5", "k6", "s1", "s3")

    def __init__(self, r: float, b: float, wheel_speed_max: float, lambda1: float = 3.0,
                 k_y: float = 2.0, alpha1: float = 10.0, alpha2: float = 5.0,
                 k_a0: float = 0.5, k_b0: float = 2.0, k_a_max: float = 5.0,
                 k_b_max: float = 20.0, dead_zone: float = 0.01, leakage: float = 0.5,
                 slip_compensation: bool = True) -> None:
        self.lam, self.alpha1, self.alpha2 = lambda1, alpha1, alpha2
        self.k_a0, self.k_b0, self.k_a_max, self.k_b_max = k_a0, k_b0, k_a_max, k_b_max
        self.dead, self.leak, self.slip_comp = dead_zone, leakage, slip_compensation
        super().__init__(r, b, k_y, wheel_speed_max)

    def reset(self) -> None:
        super().reset()
        self.k1 = self.k5 = self.k_a0
        self.k2 = self.k6 = self.k_b0
        self.s1 = self.s3 = 0.0

    def _adapt(self, s: float, ka: float, kb: float, dt: float) -> tuple[float, float]:
        """Eq 38 with dead zone, leakage and cap."""
        a = abs(s)
        if a > self.dead:
            ka += self.alpha1 * math.sqrt(a) * dt
            kb += self.alpha2 * a * dt
        ka -= self.leak * (ka - self.k_a0) * dt
        kb -= self.leak * (kb - self.k_b0) * dt
        ka = self.k_a_max if ka > self.k_a_max else (self.k_a0 if ka < self.k_a0 else ka)
        kb = self.k_b_max if kb > self.k_b_max else (self.k_b0 if kb < self.k_b0 else kb)
        return ka, kb

    def update(self, t: float, dt: float, x: float, y: float, phi: float, ref: RefState,
               s_l: float = 0.0, s_r: float = 0.0) -> tuple[float, float]:
        """One outer step; returns the sprocket speed references (w_l*, w_r*)."""
        self._errors(x, y, phi, ref)
        self._integrate(dt)
        lam = self.lam
        s1 = self.e_x + lam * self.int_ex
        s3 = self.sigma + lam * self.int_sigma
        self.s1, self.s3 = s1, s3
        if not self.limited:  # no adaptation while the actuators cannot follow
            self.k1, self.k2 = self._adapt(s1, self.k1, self.k2, dt)
            self.k5, self.k6 = self._adapt(s3, self.k5, self.k6, dt)
        # |s|^(1/2) sign(s), smoothed inside the dead zone: s / sqrt(|s| + d), so that its
        # gain near s = 0 is finite (sensor noise is not amplified without bound)
        d = self.dead
        u1 = -self.k1 * s1 / math.sqrt(abs(s1) + d) - self.k2 * s1
        u3 = -self.k5 * s3 / math.sqrt(abs(s3) + d) - self.k6 * s3
        v, w = self._feedforward(ref)
        v += -lam * self.e_x + self.r * u1
        w += -lam * self.sigma + (2.0 * self.r / self.b) * u3
        if not self.slip_comp:
            s_l = s_r = 0.0
        self._to_wheels(v, w, ref, s_l, s_r)
        return self.w_l_ref, self.w_r_ref


class PidKinematics(KinematicController):
    """The PID baseline (Table 2: kp = 15, ki = 1): PI in wheel-speed units on e_x and on
    sigma, the same reference feed-forward as the SMC, no slip compensation."""

    __slots__ = ("kp", "ki")

    def __init__(self, r: float, b: float, wheel_speed_max: float, kp: float = 15.0,
                 ki: float = 1.0, k_y: float = 2.0) -> None:
        self.kp, self.ki = kp, ki
        super().__init__(r, b, k_y, wheel_speed_max)

    def update(self, t: float, dt: float, x: float, y: float, phi: float, ref: RefState,
               s_l: float = 0.0, s_r: float = 0.0) -> tuple[float, float]:
        """One outer step; returns the sprocket speed references (w_l*, w_r*)."""
        self._errors(x, y, phi, ref)
        self._integrate(dt)
        u1 = -(self.kp * self.e_x + self.ki * self.int_ex)  # rad/s
        u3 = -(self.kp * self.sigma + self.ki * self.int_sigma)  # rad/s (differential)
        v, w = self._feedforward(ref)
        v += self.r * u1
        w += (2.0 * self.r / self.b) * u3
        self._to_wheels(v, w, ref, 0.0, 0.0)
        return self.w_l_ref, self.w_r_ref
