"""Upper (kinematic) controllers: pose error -> left/right sprocket speed references.

``IntegralSlidingModeKinematics`` implements eqs 32-39 as corrected in docs/model.md;
``PidKinematics`` is the baseline of Table 2 with the same error signals and the same
reference feed-forward. Both are chained into the lower wheel-speed loops: their outputs
(w_l*, w_r*, and the feed-forward derivatives w_l*', w_r*') are the lower loops' inputs.
"""

from __future__ import annotations

import math

from tmrctl.firmware.control.reference import RefState
from tmrctl.firmware.control.robot import G, wrap_angle

YAW_RATE_DEADBAND = 0.05  # rad/s: the yaw-rate loop ignores errors below this
SPEED_TOL = 0.07  # m/s, relative above 1 m/s: the hull follows the speed command within this
CRAB_MAX = 0.7  # |sin| of the crab angle the feed-forward may ask for (about 44 degrees)


class KinematicController:
    """Common part: body-frame errors (eq 32), the folded heading surface, wheel mapping."""

    __slots__ = ("r", "b", "k_y", "w_max", "int_limit", "e_x", "e_y", "e_phi", "sigma",
                 "v_cmd", "w_cmd", "w_l_ref", "w_r_ref", "dw_l_ref", "dw_r_ref", "int_ex",
                 "int_sigma", "limited", "s_comp_min", "s_comp_max", "crab_c", "eps_max",
                 "crab", "dcrab", "v_yd", "dw_max", "yaw_tol", "yaw_lagging",
                 "speed_tol", "speed_lagging")

    def __init__(self, r: float, b: float, k_y: float, wheel_speed_max: float,
                 L: float = 0.0, mu_t: float = 0.5, wheel_accel_max: float = math.inf
                 ) -> None:
        self.r, self.b, self.k_y, self.w_max = r, b, k_y, wheel_speed_max
        self.int_limit = 2.0
        self.s_comp_min, self.s_comp_max = -0.3, 0.4
        # eq 2: eps = L v |w| / (2 mu_t g); L = 0 switches the crab feed-forward off
        self.crab_c = L / (2.0 * mu_t * G) if mu_t > 0.0 else 0.0
        self.eps_max = 0.5 * L * 0.999
        self.dw_max = wheel_accel_max
        self.yaw_tol = 0.5  # rad/s: the hull follows the yaw command within this
        self.speed_tol = SPEED_TOL
        self.reset()

    def reset(self) -> None:
        self.e_x = self.e_y = self.e_phi = self.sigma = 0.0
        self.v_cmd = self.w_cmd = 0.0
        self.w_l_ref = self.w_r_ref = self.dw_l_ref = self.dw_r_ref = 0.0
        self.int_ex = self.int_sigma = 0.0
        self.limited = False
        self.crab = self.dcrab = self.v_yd = 0.0
        self.yaw_lagging = False
        self.speed_lagging = False

    def _crab(self, ref: RefState) -> None:
        """Crab angle of the reference from eqs 2 and 8, and its rate (docs/model.md 6.1).

        On the path the hull slides sideways at v_yd = -w_d eps(v_d, w_d) (eq 8), so the
        robot must point the angle beta = -asin(v_yd / v_d) into the turn for its velocity
        to follow the path. With eps = c v_d |w_d| (eq 2, c = L / (2 mu_t g)) the ratio
        q = v_yd / v_d = -c w_d |w_d| does not depend on v_d until eps reaches L/2.
        Reference only: no measured lateral velocity enters (that feedback destabilises).
        """
        c = self.crab_c
        v_d, w_d, dv_d, dw_d = ref[3], ref[4], ref[5], ref[6]
        aw = abs(w_d)
        eps = c * v_d * aw
        em = self.eps_max
        if -em < eps < em or v_d == 0.0:
            q = -c * w_d * aw
            dq = -2.0 * c * aw * dw_d
        else:  # eps at its cap: v_yd = -w_d eps_max sgn(v_d)
            e = em if eps > 0.0 else -em
            q = -w_d * e / v_d
            dq = -(dw_d * e) / v_d + w_d * e * dv_d / (v_d * v_d)
        qm = CRAB_MAX
        if q > qm or q < -qm:
            q = qm if q > 0.0 else -qm
            dq = 0.0
        self.v_yd = q * v_d
        self.crab = math.asin(q)
        self.dcrab = dq / math.sqrt(1.0 - q * q)

    def _errors(self, x: float, y: float, phi: float, ref: RefState) -> None:
        """Eq 32: errors robot minus reference in the robot frame; eq 33's sigma with the
        crab angle: sigma = e_phi + asin(v_yd / v_d) + atan(k_y e_y) sgn(v_d)."""
        dx, dy = x - ref[0], y - ref[1]
        c, s = math.cos(phi), math.sin(phi)
        self.e_x = c * dx + s * dy
        self.e_y = -s * dx + c * dy
        self.e_phi = wrap_angle(phi - ref[2])
        if self.crab_c > 0.0:
            self._crab(ref)
        at = math.atan(self.k_y * self.e_y)
        self.sigma = self.e_phi + self.crab + (at if ref[3] >= 0.0 else -at)

    def _feedforward(self, ref: RefState) -> tuple[float, float]:
        """Reference feed-forward of (v*, w*) that cancels the error kinematics.

        e_y' ~ v_d sin(e_phi) + v_yd on the reference's side slip, so the lateral folding
        term acts on that, and the crab angle's own rate is fed forward."""
        v_d, w_d = ref[3], ref[4]
        e_y, k_y = self.e_y, self.k_y
        v = v_d * math.cos(self.e_phi) - w_d * e_y
        ey_rate = v_d * math.sin(self.e_phi) + self.v_yd
        if v_d < 0.0:
            ey_rate = -ey_rate
        w = w_d - self.dcrab - k_y * ey_rate / (1.0 + k_y * k_y * e_y * e_y)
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
        dv, dw = ref[5], ref[6]
        dwl = (dv - hb * dw) / cl
        dwr = (dv + hb * dw) / cr
        big = abs(wl) if abs(wl) > abs(wr) else abs(wr)
        self.limited = big > self.w_max
        if self.limited:  # scale both: keep the curvature, respect the limit
            k = self.w_max / big
            wl *= k
            wr *= k
            v *= k
            w *= k
            dwl *= k  # the feed-forward must not ask the lower loops to leave the limit
            dwr *= k
        am = self.dw_max  # what the drives can accelerate the sprockets at
        big = abs(dwl) if abs(dwl) > abs(dwr) else abs(dwr)
        if big > am:
            k = am / big
            dwl *= k
            dwr *= k
        self.v_cmd, self.w_cmd = v, w
        self.w_l_ref, self.w_r_ref = wl, wr
        self.dw_l_ref, self.dw_r_ref = dwl, dwr

    def _integrate(self, dt: float, yaw_lagging: bool = False) -> None:
        """Integrate the errors, except while the last command hit the speed limit; the
        heading integral also waits while the hull does not follow the yaw command."""
        if self.limited:
            return
        lim = self.int_limit
        ix = self.int_ex + self.e_x * dt
        self.int_ex = lim if ix > lim else (-lim if ix < -lim else ix)
        if yaw_lagging:
            return
        isg = self.int_sigma + self.sigma * dt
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
                 "leak", "slip_comp", "k1", "k2", "k5", "k6", "s1", "s3", "lag_decay",
                 "k_r")

    def __init__(self, r: float, b: float, wheel_speed_max: float, lambda1: float = 3.0,
                 k_y: float = 2.0, alpha1: float = 10.0, alpha2: float = 5.0,
                 k_a0: float = 0.5, k_b0: float = 2.0, k_a_max: float = 5.0,
                 k_b_max: float = 20.0, dead_zone: float = 0.01, leakage: float = 0.5,
                 slip_compensation: bool = True, L: float = 0.0, mu_t: float = 0.5,
                 wheel_accel_max: float = math.inf, k_yaw_rate: float = 0.0) -> None:
        self.lam, self.alpha1, self.alpha2 = lambda1, alpha1, alpha2
        self.k_a0, self.k_b0, self.k_a_max, self.k_b_max = k_a0, k_b0, k_a_max, k_b_max
        self.dead, self.leak, self.slip_comp = dead_zone, leakage, slip_compensation
        self.lag_decay = 5.0  # 1/s: heading gains back to their floor while the hull lags
        self.k_r = k_yaw_rate
        super().__init__(r, b, k_y, wheel_speed_max, L, mu_t, wheel_accel_max)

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
               s_l: float = 0.0, s_r: float = 0.0, w_meas: float = math.nan,
               v_meas: float = math.nan) -> tuple[float, float]:
        """One outer step; returns the sprocket speed references (w_l*, w_r*).

        w_meas (rad/s, encoder-independent yaw rate) tells whether the hull followed the
        last yaw command; while it does not, the heading integral is held and the heading
        gains are pulled back to their floor. The yaw-rate error is also fed back into
        the differential wheel speed (k_yaw_rate). v_meas (m/s, encoder-independent
        forward speed) does the same for the speed channel: while the hull does not
        follow the last forward command, k_1, k_2 are pulled back to their floor and the
        observer is frozen (released towards 0; docs/model.md 6.5)."""
        self._errors(x, y, phi, ref)
        lagging = abs(self.w_cmd - w_meas) > self.yaw_tol * (1.0 + abs(w_meas))  # False for NaN
        self.yaw_lagging = lagging
        # the same for the speed: the hull not following the forward command (elastic soil,
        # whose shear lags the sprockets by sigma / v) freezes the observer (chained.py)
        self.speed_lagging = abs(self.v_cmd - v_meas) > self.speed_tol * (1.0 + abs(v_meas))
        self._integrate(dt, lagging)
        lam = self.lam
        s1 = self.e_x + lam * self.int_ex
        s3 = self.sigma + lam * self.int_sigma
        self.s1, self.s3 = s1, s3
        if lagging:
            # the hull does not follow the yaw command: the heading loop has more gain
            # than the yaw plant can take (a sluggish hull, elastic soil), so its gains
            # are pulled back to their floor instead of growing into a limit cycle
            a = 1.0 - math.exp(-self.lag_decay * dt)
            self.k5 -= a * (self.k5 - self.k_a0)
            self.k6 -= a * (self.k6 - self.k_b0)
        if self.speed_lagging:
            a = 1.0 - math.exp(-self.lag_decay * dt)
            self.k1 -= a * (self.k1 - self.k_a0)
            self.k2 -= a * (self.k2 - self.k_b0)
        elif not self.limited:  # no adaptation while the actuators cannot follow
            self.k1, self.k2 = self._adapt(s1, self.k1, self.k2, dt)
            if not lagging:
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
        if w_meas == w_meas:  # a yaw-rate loop around the sluggish hull (not NaN)
            # outside a dead band of a few gyro noise sigmas, so that the gyro's sample
            # noise does not reach the wheel-speed references
            e = w - w_meas
            db = YAW_RATE_DEADBAND
            w += self.k_r * (e - db if e > db else (e + db if e < -db else 0.0))
        self._to_wheels(v, w, ref, s_l, s_r)
        return self.w_l_ref, self.w_r_ref


class PidKinematics(KinematicController):
    """The PID baseline (Table 2: kp = 15, ki = 1): PI in wheel-speed units on e_x and on
    sigma, the same reference feed-forward as the SMC, no slip compensation."""

    __slots__ = ("kp", "ki")

    def __init__(self, r: float, b: float, wheel_speed_max: float, kp: float = 15.0,
                 ki: float = 1.0, k_y: float = 2.0, L: float = 0.0, mu_t: float = 0.5,
                 wheel_accel_max: float = math.inf) -> None:
        self.kp, self.ki = kp, ki
        super().__init__(r, b, k_y, wheel_speed_max, L, mu_t, wheel_accel_max)

    def update(self, t: float, dt: float, x: float, y: float, phi: float, ref: RefState,
               s_l: float = 0.0, s_r: float = 0.0, w_meas: float = math.nan,
               v_meas: float = math.nan) -> tuple[float, float]:
        """One outer step; returns the sprocket speed references (w_l*, w_r*)."""
        self._errors(x, y, phi, ref)
        self.yaw_lagging = lagging = abs(self.w_cmd - w_meas) > self.yaw_tol * (1.0 + abs(w_meas))
        self._integrate(dt, lagging)
        u1 = -(self.kp * self.e_x + self.ki * self.int_ex)  # rad/s
        u3 = -(self.kp * self.sigma + self.ki * self.int_sigma)  # rad/s (differential)
        v, w = self._feedforward(ref)
        v += self.r * u1
        w += (2.0 * self.r / self.b) * u3
        self._to_wheels(v, w, ref, 0.0, 0.0)
        return self.w_l_ref, self.w_r_ref
