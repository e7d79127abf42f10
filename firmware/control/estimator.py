"""State estimation: pose, body velocity and yaw rate from encoders + GNSS (+ gyro, heading).

``WheelSpeedTracker`` turns quantised encoder angles into sprocket speeds (a type-2
tracking loop, i.e. a PLL on the angle). ``PoseEstimator`` is an error-state EKF: it
dead-reckons the pose at the inner rate from the encoder speed (through a slip-aware speed
model), the gyro yaw rate (bias estimated) or, without a gyro, the encoders' (steering
efficiency estimated), and the side slip of eq 8, and fuses GNSS position, velocity and,
where fitted, dual-antenna heading at each fix's own measurement time against a pose
history ring (docs/model.md section 9).
"""

from __future__ import annotations

import math

from tmrctl.firmware.control.robot import icr_offset, wrap_angle


class WheelSpeedTracker:
    """Type-2 tracking loop on a sprocket angle: theta_hat' = w_hat + l1 e, w_hat' = l2 e.

    Each update takes one angle sample with the time since the previous sample on the
    encoder card's own clock (``sample_dt``), not the loop's tick: in real time the card's
    cycles and the loop's ticks run on two clocks, so a tick can find no new sample (the
    frame arrives just after it) or two. Differentiating by the tick's dt turned that
    hopping into speed spikes of 100 % of the speed and torque chatter (docs/realtime.md).
    ``sample_dt`` 0 means no new sample: the estimate is held. NaN means unknown (the
    simulator, logs from before the card time was recorded): the tick's dt is taken.

    ``theta`` is kept one sample step ahead (forward Euler); when the step changes, that
    prediction is moved to the new step's end, so unequal steps give no false error.

    ``rate`` is the angle estimate's own rate over the last step, ``w + l1 e``: the speed
    without the loop's lag behind an acceleration (``w`` lags by ``l1 / l2`` = 9 ms at
    150 rad/s), noisier, and its integral follows the measured angle. The odometry uses it.
    """

    __slots__ = ("bandwidth", "theta", "w", "rate", "_dt", "_l1", "_l2", "_started")

    def __init__(self, bandwidth: float = 150.0) -> None:
        self.bandwidth = bandwidth
        self.theta = self.w = self.rate = 0.0
        self._dt = -1.0
        self._l1 = self._l2 = 0.0
        self._started = False

    def update(self, dt: float, theta: float, sample_dt: float = math.nan) -> float:
        """Feed the measured angle (rad) and the sample's own step (s); returns the speed
        estimate (rad/s)."""
        if sample_dt == sample_dt:  # not NaN: the card's clock
            if sample_dt <= 0.0:
                return self.w  # no new sample this tick: hold the estimate
            if sample_dt != self._dt and self._dt > 0.0:
                # the prediction was for the previous step's length
                self.theta += self.w * (sample_dt - self._dt)
            dt = sample_dt
        if not self._started:
            self.theta, self._started = theta, True
        if dt != self._dt:
            self._dt = dt
            wb = min(self.bandwidth, 0.3 / dt)  # discrete stability
            self._l1, self._l2 = 1.4 * wb, wb * wb
        e = theta - self.theta
        self.rate = self.w + self._l1 * e
        self.theta += dt * self.rate
        self.w += dt * self._l2 * e
        return self.w


_PI = math.pi
_cos, _sin = math.cos, math.sin  # bound once: propagate's per-tick lookups

# the error state of the filter, in this order
_X, _Y, _P, _U, _K, _KW, _KF = range(7)
_N = 7


def _ftp(P: list[list[float]], G: list[tuple[int, list[tuple[int, float]]]]
         ) -> list[list[float]]:
    """F P F' for F = I + G, G given by its non-zero rows: (row, [(column, value)])."""
    FP = [row[:] for row in P]
    for i, g in G:
        r = FP[i]
        for k, v in g:  # written out for the seven states: the fusion's cost
            pk = P[k]
            r = [r[0] + v * pk[0], r[1] + v * pk[1], r[2] + v * pk[2], r[3] + v * pk[3],
                 r[4] + v * pk[4], r[5] + v * pk[5], r[6] + v * pk[6]]
        FP[i] = r
    out = [row[:] for row in FP]
    for i in range(_N):
        fi, oi = FP[i], out[i]
        for j, g in G:
            acc = 0  # as sum() (no generator per entry: the fusion's cost)
            for k, v in g:
                acc += v * fi[k]
            oi[j] += acc
    return out


class PoseEstimator:
    """Pose and body velocity from encoders, GNSS, optional gyro and optional heading.

    An error-state extended Kalman filter (docs/model.md section 9) over
    ``(x, y, phi, u, k_v, k_w)``: position, heading, ``u`` the gyro bias (or, without a
    gyro, the steering efficiency), and the slip-aware speed model
    ``v_x = v_enc (k_v + k_w abs(w))``: the mean longitudinal slip and its growth with the
    turning rate (the tracks' turning resistance). Eq 8 gives the side slip. The pose is
    dead-reckoned every inner tick (plain floats); the covariance is predicted only at
    fusion times, from integrals of the odometry accumulated per tick that give the exact
    first-order transition matrix over the interval (the downsampled prediction of
    ArduPilot's EKF3). A fix is fused at its own measurement time against the pose history
    ring (interpolated between ticks; the delayed-state method), and the correction is
    carried forward to the present through the same transition matrix.
    """

    __slots__ = ("r", "b", "L", "mu_t", "has_gyro", "latency", "min_course_speed", "x", "y",
                 "phi", "v_x", "v_y", "w", "speed_scale", "yaw_scale", "gyro_bias",
                 "speed_turn", "gnss_v_x", "gnss_ok",
                 "blend_time", "_pend_x", "_pend_y",
                 "_pend_p", "_tot_x", "_tot_y", "_tot_p", "_ring", "_hi", "_n", "fixes",
                 "rejected", "rejected_in_row", "reinit_after", "heading_known",
                 "_hn", "_last_fix", "P", "_t_f", "_a_f", "_acc",
                 "pos_sigma", "vel_sigma", "heading_sigma", "gyro_arw", "bias_rw",
                 "speed_rw", "turn_rw", "odo_along", "odo_across", "yaw_rel", "odo_turn",
                 "side_rel", "_fix_var", "odo_acc", "_ve_f", "_acc_err", "force_rw",
                 "force_sd", "speed_force", "J", "mu_w", "force_lp", "_f_l", "_f_r",
                 "_w_l", "_w_r", "_dt_c", "_g_lp", "_jdt", "_fm", "force_lin", "slip_out",
                 "_blend_a")

    HIST = 128  # the shortest pose history, ticks
    STANDSTILL2 = 0.01 ** 2  # (rad/s)^2: the sprockets' mean square speed of a standstill
    NOISE_KEYS = ("pos_sigma", "vel_sigma", "heading_sigma", "gyro_arw", "bias_rw",
                  "speed_rw", "turn_rw", "odo_along", "odo_across", "yaw_rel",
                  "odo_turn", "side_rel", "odo_acc", "force_rw", "force_sd", "force_lp",
                  "force_lin", "slip_out")
    """The filter's noise settings: constructor keywords and estimator.* config keys."""

    def __init__(self, r: float, b: float, L: float, has_gyro: bool = True,
                 mu_t: float = 0.5, *, pos_sigma: float = 0.01, vel_sigma: float = 0.02,
                 heading_sigma: float = 0.005, gyro_arw: float = 3e-4, bias_rw: float = 3e-5,
                 speed_rw: float = 0.0003, turn_rw: float = 0.0003,
                 odo_along: float = 0.0005,
                 odo_across: float = 0.001, yaw_rel: float = 0.1, odo_turn: float = 0.005,
                 side_rel: float = 0.1, odo_acc: float = 0.1, force_rw: float = 5e-5,
                 force_sd: float = 0.002, force_lp: float = 10.0, force_lin: float = 30.0,
                 slip_out: float = 0.5, J: float = 0.05, mu_w: float = 0.05,
                 latency: float = 0.05,
                 min_course_speed: float = 0.1, blend_time: float = 0.1,
                 history_s: float = 0.0, rate: float = 500.0) -> None:
        self.r, self.b, self.L, self.mu_t = r, b, L, mu_t
        self.has_gyro = has_gyro
        self.pos_sigma, self.vel_sigma, self.heading_sigma = pos_sigma, vel_sigma, heading_sigma
        self._fix_var = pos_sigma * pos_sigma  # this fix's position variance, m^2
        self.gyro_arw, self.bias_rw, self.speed_rw = gyro_arw, bias_rw, speed_rw
        self.turn_rw = turn_rw
        self.odo_along, self.odo_across, self.yaw_rel = odo_along, odo_across, yaw_rel
        self.odo_turn, self.side_rel = odo_turn, side_rel
        self.odo_acc = odo_acc
        # the slip's growth with the tractive force (k_f, slip per newton): the force per
        # track from eq 13 with the nominal drive, F = (T - J w' - mu_w w) / r
        self.force_rw, self.force_sd, self.force_lp = force_rw, force_sd, force_lp
        self.J, self.mu_w = J, mu_w
        self.force_lin, self.slip_out = force_lin, slip_out
        self._fm = force_lin * r  # as a torque, N m
        self.speed_force = 0.0  # k_f, 1/N
        self._f_l = self._f_r = 0.0  # r F per track, low-passed, N m
        self._w_l = self._w_r = 0.0  # the sprocket speeds of the last tick
        self._dt_c = -1.0  # the dt the two values below are for
        self._g_lp = self._jdt = self._blend_a = 0.0
        self._ve_f = 0.0  # the encoder speed at the last fusion
        self._acc_err = 0.0  # odo_acc x the encoder acceleration of the last interval, m/s
        self.latency, self.min_course_speed = latency, min_course_speed
        self.x = self.y = self.phi = 0.0
        self.v_x = self.v_y = self.w = 0.0
        self.speed_scale = 1.0
        self.yaw_scale = 1.0
        self.gyro_bias = 0.0
        self.speed_turn = 0.0  # k_w, s/rad
        self.gnss_v_x = 0.0  # encoder-independent forward speed, for the slip observer
        self.gnss_ok = False
        self.blend_time = blend_time
        self._pend_x = self._pend_y = self._pend_p = 0.0  # corrections not yet applied
        # every correction so far, applied or pending: tot - pend is the part applied
        self._tot_x = self._tot_y = self._tot_p = 0.0
        # odometry integrals since the start, for the transition matrix (section 9):
        # D_x, D_y, Theta, int Theta dx, int Theta dy, E_x, E_y, W_x, W_y,
        # int (v w)^2 dt, int v_y^2 dt (for the process noise), F_x, F_y, the distance
        # driven beyond the slip model's force range, the raw gyro's integral, and
        # int (w_l^2 + w_r^2) dt (standstill: the zero-rate update)
        self._acc = [0.0] * 16
        # the pose history must reach back past the largest latency a fix can have, at
        # the inner rate: at 4 kHz 128 ticks are 32 ms, less than the F9P's 50 ms
        n = max(self.HIST, int(math.ceil(rate * history_s)) + 1)
        self._hn = n
        # each entry: (t, x, y, phi, v_enc, vy_model, cum_x, cum_y, cum_p, abs(w), p_f,
        # out of the force range (1/0), *acc)
        self._ring: list[tuple[float, ...]] = [(0.0,) * 28] * n
        self._hi = 0
        self._n = 0
        self.fixes = 0
        self.rejected = 0
        self.rejected_in_row = 0
        # consecutive rejected fixes: trust GNSS again, re-initialise. Longer than the
        # supervisor lets the robot run on rejected GNSS (gnss_max_age_s 0.5 s + degraded
        # timeout 2 s = 25 fixes at 10 Hz), so a multipath outlier of a second is ridden
        # out and a re-initialisation (a step in the estimate) happens only when stopped
        self.reinit_after = 30
        self.heading_known = False  # a heading or course measurement has been applied
        self._last_fix = (math.nan, math.nan, math.nan)  # (t, e, n) of the last applied fix
        self.P = [[0.0] * _N for _ in range(_N)]
        self._t_f = math.nan  # the time the covariance P is valid at (the last fusion)
        self._a_f = tuple(self._acc)  # the odometry integrals at that time
        self._init_cov(heading_known=True)

    def _init_cov(self, heading_known: bool) -> None:
        P = self.P
        for i in range(_N):
            for j in range(_N):
                P[i][j] = 0.0
        P[_X][_X] = P[_Y][_Y] = 1e4  # unknown until the first fix
        P[_P][_P] = 0.02 ** 2 if heading_known else math.pi ** 2
        P[_U][_U] = 0.02 ** 2 if self.has_gyro else 0.1 ** 2
        P[_K][_K] = 0.05 ** 2
        # a random walk of 0 freezes that coefficient at 0 (the model without it)
        P[_KW][_KW] = 0.05 ** 2 if self.turn_rw > 0.0 else 0.0
        P[_KF][_KF] = self.force_sd ** 2

    def reset(self, x: float, y: float, phi: float, heading_known: bool = True) -> None:
        """Start from a known pose (the simulator knows it; the robot does not)."""
        self.x, self.y, self.phi = x, y, phi
        self._n = 0
        self.heading_known = heading_known
        self.P[_P][_P] = 0.02 ** 2 if heading_known else math.pi ** 2

    def propagate(self, t: float, dt: float, w_l: float, w_r: float,
                  gyro: float | None = None, T_l: float = 0.0, T_r: float = 0.0) -> None:
        """Dead-reckon one inner step from sprocket speeds and the gyro (if any).

        The pose reached is the one of t, the time the speeds were measured (the step
        from t - dt is taken at the speeds of t); the history stores it with that time,
        and the controller compares it with the reference of t. (Taken as the pose of
        t + dt it would lead the reference by v dt, and the robot lag by as much: 3 mm
        at 1.56 m/s and 500 Hz.)

        ``T_l``, ``T_r`` are the torques commanded over the step (the last tick's command).
        """
        r = self.r
        ve = 0.5 * r * (w_l + w_r)  # eq 14: the zero-slip speed
        if dt != self._dt_c:
            self._dt_c = dt
            self._g_lp = 1.0 - math.exp(-2.0 * math.pi * self.force_lp * dt)
            self._jdt = self.J / dt
            self._blend_a = dt / self.blend_time if dt < self.blend_time else 1.0
        # the tractive force per track times r (eq 13), low-passed against the speed
        # tracker's noise (the drives' lag, 2 ms, is well inside the low-pass);
        # p_f = -(r/2) sum abs(w_i) F_i: v_x's share per unit k_f
        g, jdt, mw = self._g_lp, self._jdt, self.mu_w
        fl = self._f_l
        fl += g * (T_l - jdt * (w_l - self._w_l) - mw * w_l - fl)
        fr = self._f_r
        fr += g * (T_r - jdt * (w_r - self._w_r) - mw * w_r - fr)
        self._f_l = fl
        self._f_r = fr
        self._w_l = w_l
        self._w_r = w_r
        fm = self._fm
        if fl > fm or fl < -fm or fr > fm or fr < -fm:
            out, pf = 1.0, 0.0
        else:
            out, pf = 0.0, -0.5 * (abs(w_l) * fl + abs(w_r) * fr)
        A = self._acc
        if gyro is not None and self.has_gyro:
            w = gyro - self.gyro_bias
            dth = -dt  # d phi / d u: the bias enters with -1
            A[14] += gyro * dt  # the raw gyro, for the zero-rate update at standstill
        else:
            we = r * (w_r - w_l) / self.b
            w = we * self.yaw_scale
            dth = we * dt  # d phi / d u: the steering efficiency scales the encoder rate
        fw = abs(w)
        v = ve * (self.speed_scale + self.speed_turn * fw) + self.speed_force * pf
        vym = -w * icr_offset(v, w, self.L, self.mu_t)  # eqs 2 and 8
        vy = vym
        c, s = _cos(self.phi), _sin(self.phi)
        dx = (v * c - vy * s) * dt
        dy = (v * s + vy * c) * dt
        # GNSS corrections are blended in over blend_time instead of applied as steps
        a = self._blend_a
        px, py, pp = self._pend_x, self._pend_y, self._pend_p
        ax, ay, ap = a * px, a * py, a * pp
        px -= ax
        py -= ay
        pp -= ap
        self._pend_x = px
        self._pend_y = py
        self._pend_p = pp
        self.x += dx + ax
        self.y += dy + ay
        ph = self.phi + w * dt + ap
        self.phi = ph if -_PI < ph <= _PI else wrap_angle(ph)
        self.v_x, self.v_y, self.w = v, vy, w
        th = A[2]
        A[0] += dx
        A[1] += dy
        A[2] = th + dth
        A[3] += th * dx
        A[4] += th * dy
        vc, vs = ve * c * dt, ve * s * dt
        A[5] += vc
        A[6] += vs
        A[7] += fw * vc
        A[8] += fw * vs
        vw = ve * w
        A[9] += vw * vw * dt
        A[10] += vym * vym * dt
        A[11] += pf * c * dt
        A[12] += pf * s * dt
        if out:
            A[13] += abs(ve) * dt
        A[15] += (w_l * w_l + w_r * w_r) * dt  # the sprockets' motion: standstill or not
        i = self._hi
        self._ring[i] = (t, self.x, self.y, self.phi, ve, vym, self._tot_x - px,
                         self._tot_y - py, self._tot_p - pp, fw, pf, out, *A)
        self._hi = (i + 1) % self._hn
        if self._n < self._hn:
            self._n += 1

    def _shift_history(self, dx: float, dy: float, dphi: float) -> None:
        """Move the stored poses with a pose taken whole (first fix, a set heading)."""
        ring = self._ring
        for j in range(self._hn):
            e = ring[j]
            ring[j] = (e[0], e[1] + dx, e[2] + dy, wrap_angle(e[3] + dphi), *e[4:])

    PLACEMENT_SIGMA = 0.15  # rad: a robot placed facing along the path, by eye

    def set_heading(self, phi: float) -> None:
        """Set the heading (and the history with it), e.g. from an operator's placement.
        While no heading has been measured, it is taken as a placement of
        PLACEMENT_SIGMA, which the GNSS course then refines."""
        d = wrap_angle(phi - self.phi)
        self.phi = wrap_angle(phi)
        self._shift_history(0.0, 0.0, d)
        if not self.heading_known:
            self._heading_cov(self.PLACEMENT_SIGMA)

    def _at(self, t: float) -> tuple[float, ...]:
        """The history interpolated at time t (the oldest or newest entry outside it);
        without history, the present state."""
        n, h, ring = self._n, self._hn, self._ring
        if n == 0:
            return (t, self.x, self.y, self.phi, 0.0, 0.0, self._tot_x - self._pend_x,
                    self._tot_y - self._pend_y, self._tot_p - self._pend_p, 0.0, 0.0, 0.0,
                    *self._acc)
        newer = ring[(self._hi - 1) % h]
        if newer[0] <= t:
            return newer
        for k in range(2, n + 1):
            e = ring[(self._hi - k) % h]
            if e[0] <= t:
                f = (t - e[0]) / (newer[0] - e[0])
                out = [a + f * (b - a) for a, b in zip(e, newer, strict=True)]
                out[3] = wrap_angle(e[3] + f * wrap_angle(newer[3] - e[3]))
                return tuple(out)
            newer = e
        return newer  # older than the history: its oldest entry

    def _transition(self, a0: tuple[float, ...] | list[float], a1: tuple[float, ...] |
                    list[float]) -> list[tuple[int, list[tuple[int, float]]]]:
        """The error-state transition matrix F = I + G from integrals a0 to a1 (section 9),
        as G's non-zero rows."""
        dx, dy = a1[0] - a0[0], a1[1] - a0[1]
        th0 = a0[2]
        return [(_X, [(_P, -dy), (_U, -((a1[4] - a0[4]) - th0 * dy)), (_K, a1[5] - a0[5]),
                      (_KW, a1[7] - a0[7]), (_KF, a1[11] - a0[11])]),
                (_Y, [(_P, dx), (_U, (a1[3] - a0[3]) - th0 * dx), (_K, a1[6] - a0[6]),
                      (_KW, a1[8] - a0[8]), (_KF, a1[12] - a0[12])]),
                (_P, [(_U, a1[2] - th0)])]

    def _predict_cov(self, t: float, acc: tuple[float, ...], ve: float) -> None:
        """Predict P from the last fusion time to t (integrals acc, encoder speed ve at t)."""
        tau = t - self._t_f
        a0 = self._a_f
        ve0 = self._ve_f
        self._t_f, self._a_f, self._ve_f = t, acc, ve
        self._acc_err = 0.0
        if not tau > 0.0:  # first fusion, or a fix not newer than the last: P as it is
            return
        # the tracks' slip grows with the tractive force: while the encoders accelerate,
        # the speed model k_v + k_w abs(w) is off by about odo_acc times the acceleration
        # (the start from rest: 45 % slip). A velocity fused then weighs as that much less
        # (it would teach k_v, k_w a transient); the position's process noise is left alone
        self._acc_err = self.odo_acc * (ve - ve0) / tau
        P = _ftp(self.P, self._transition(a0, acc))
        dx, dy = acc[0] - a0[0], acc[1] - a0[1]
        dist = math.hypot(dx, dy)
        v = dist / tau
        # odometry noise along and across the direction of travel (slip jitter), as
        # densities growing with speed, plus a floor for standing still
        qa = (self.odo_along * v) ** 2 + 1e-6 + self.odo_turn ** 2 * (acc[9] - a0[9]) / tau
        qc = (self.odo_across * v) ** 2 + 1e-6 + self.side_rel ** 2 * (acc[10] - a0[10]) / tau
        if dist > 1e-9:
            c, s = dx / dist, dy / dist
        else:
            c, s = 1.0, 0.0
        # beyond the force range (the start's 45 % slip) the slip is unknown, up to
        # slip_out of the distance so driven, along the track
        qo = (self.slip_out * (acc[13] - a0[13])) ** 2 / tau
        qa += qo
        P[_X][_X] += (qa * c * c + qc * s * s) * tau
        P[_Y][_Y] += (qa * s * s + qc * c * c) * tau
        P[_X][_Y] += (qa - qc) * c * s * tau
        P[_Y][_X] = P[_X][_Y]
        if self.has_gyro:
            P[_P][_P] += self.gyro_arw ** 2 * tau
        else:
            dphi = acc[2] - a0[2]  # the encoder yaw over the interval
            P[_P][_P] += (self.yaw_rel * dphi) ** 2 + self.gyro_arw ** 2 * tau
        P[_U][_U] += self.bias_rw ** 2 * tau if self.has_gyro else 1e-6 * tau
        P[_K][_K] += self.speed_rw ** 2 * tau
        P[_KW][_KW] += self.turn_rw ** 2 * tau
        P[_KF][_KF] += self.force_rw ** 2 * tau
        self.P = P

    def _update(self, d: list[float], hs: list[tuple[int, float]], nu: float, rr: float,
                gate: float = 0.0) -> bool:
        """One scalar measurement: innovation nu (against the prior), row h given by its
        entries hs, [(column, value)] (a zero value adds exact zeros), variance rr;
        refused if gate > 0 and nu^2 > gate^2 S."""
        P = self.P
        # the sums as sum() forms them, without a generator each (the fusion's cost)
        ph = []
        for Pi in P:
            acc = 0
            for j, hj in hs:
                acc += Pi[j] * hj
            ph.append(acc)
        S = 0
        for j, hj in hs:
            S += hj * ph[j]
        S += rr
        acc = 0
        for j, hj in hs:
            acc += hj * d[j]
        nu -= acc  # what the corrections so far already explain
        if gate > 0.0 and nu * nu > gate * gate * S:
            return False
        p0, p1, p2, p3, p4, p5, p6 = ph  # written out for the seven states, as in _ftp
        for i in range(_N):
            ki = ph[i] / S
            d[i] += ki * nu
            Pi = P[i]
            P[i] = [Pi[0] - ki * p0, Pi[1] - ki * p1, Pi[2] - ki * p2, Pi[3] - ki * p3,
                    Pi[4] - ki * p4, Pi[5] - ki * p5, Pi[6] - ki * p6]
        return True

    def correct_gnss(self, t_fix: float, e: float, n: float, v_e: float | None = None,
                     v_n: float | None = None, heading: float | None = None,
                     gate: float = 0.5, std: float = math.nan) -> bool:
        """Apply one GNSS fix measured at t_fix (ENU metres; velocity in m/s; heading rad).

        ``std`` is the fix's own 1-sigma horizontal error (the receiver's GST, m): a fix
        worse than ``pos_sigma`` (RTK float, DGPS) weighs as what it is; NaN or anything
        smaller: ``pos_sigma``.

        Returns False when the fix is rejected by the innovation gate (e.g. a multipath
        jump), True when it was applied. After ``reinit_after`` fixes in a row are rejected,
        GNSS is trusted again and the position re-initialised from the fix.
        """
        self._fix_var = std * std if std > self.pos_sigma and std < math.inf \
            else self.pos_sigma ** 2
        if not (math.isfinite(t_fix) and math.isfinite(e) and math.isfinite(n)) or any(
                v is not None and not math.isfinite(v) for v in (v_e, v_n, heading)):
            # NaN passes the gate below (every comparison with NaN is False): refuse it
            # here. It counts as a rejection but never towards re-initialisation.
            self.rejected += 1
            self.rejected_in_row = max(1, self.rejected_in_row)
            return False
        hst = self._at(t_fix)
        # what we now believe the pose was at t_fix: the estimate then, plus every
        # correction applied or pending since
        px = hst[1] + self._tot_x - hst[6]
        py = hst[2] + self._tot_y - hst[7]
        pp = wrap_angle(hst[3] + self._tot_p - hst[8])
        acc = hst[12:]
        if (t_fix, e, n) == self._last_fix:
            # the same epoch again, now with its heading (a heading sentence or frame that
            # arrived after the epoch's GGA): its position is in already, take the heading
            if heading is not None:
                self._fuse(t_fix, acc, [(None, 0.0)], wrap_angle(heading - pp), hst)
            self.rejected_in_row = 0
            return True
        dx, dy = e - px, n - py
        if self.fixes > 10 and dx * dx + dy * dy > gate * gate:
            self.rejected += 1
            self.rejected_in_row += 1
            if self.rejected_in_row < self.reinit_after:
                return False
        reinit = self.rejected_in_row >= self.reinit_after
        self.rejected_in_row = 0
        self.fixes += 1
        self._last_fix = (t_fix, e, n)
        if self.fixes == 1 or reinit:  # first fix, or GNSS consistently elsewhere: take it
            self.x += dx
            self.y += dy
            self._shift_history(dx, dy, 0.0)
            P = self.P
            for i in range(_N):
                P[_X][i] = P[i][_X] = P[_Y][i] = P[i][_Y] = 0.0
            P[_X][_X] = P[_Y][_Y] = self._fix_var
            self._t_f, self._a_f, self._ve_f = t_fix, acc, hst[4]
            if heading is not None:  # a dual-antenna heading with the first fix
                self._fuse(t_fix, acc, [], wrap_angle(heading - pp), hst)
            self.gnss_ok = True
            return True
        vel = None
        if v_e is not None and v_n is not None:
            c, s = math.cos(pp), math.sin(pp)
            self.gnss_v_x = c * v_e + s * v_n
            vel = (v_e, v_n, c, s)
        self._fuse(t_fix, acc, [(dx, dy)], None if heading is None else
                   wrap_angle(heading - pp), hst, vel, pp)
        self.gnss_ok = True
        return True

    def _fuse(self, t_fix: float, acc: tuple[float, ...], pos: list, dpsi: float | None,
              hst: tuple[float, ...], vel: tuple[float, float, float, float] | None = None,
              pp: float = 0.0) -> None:
        """Predict P to t_fix, fuse position, velocity and heading innovations there, and
        carry the correction to the present."""
        a0, tau = self._a_f, t_fix - self._t_f
        self._predict_cov(t_fix, acc, hst[4])
        d = [0.0] * _N
        if self.has_gyro and tau > 0.0 and acc[15] - a0[15] < self.STANDSTILL2 * tau:
            # standing still since the last fusion (the sprockets have not turned): the
            # yaw rate is 0, so the gyro's mean is its bias (the zero-rate update)
            self._update(d, [(_U, 1.0)],
                         (acc[14] - a0[14]) / tau - self.gyro_bias,
                         self.gyro_arw * self.gyro_arw / tau, 5.0)
        if not self.heading_known:
            placed = self.P[_P][_P] < 1.0  # a placement (set_heading) is a prior
            if dpsi is not None:  # the first heading: take it whole
                self._take_heading(dpsi, self.heading_sigma)
                dpsi = None
            elif vel is not None:
                v_e, v_n = vel[0], vel[1]
                speed = math.hypot(v_e, v_n)
                if speed > self.min_course_speed and hst[4] > 0.0:
                    if placed:  # refine the placement through the velocity update
                        self.heading_known = True
                    else:
                        alpha = math.atan2(hst[5], hst[4] * self.speed_scale)
                        self._take_heading(wrap_angle(math.atan2(v_n, v_e) - alpha - pp),
                                           math.hypot(self.vel_sigma / speed, 0.1))
                        vel = None
                else:
                    vel = None  # not linearised about an unmeasured heading
            if not self.heading_known:
                # nor may a position innovation turn a heading nobody has measured
                self._heading_cov(math.sqrt(self.P[_P][_P]))
        rp = self._fix_var
        for dx, dy in pos:
            if dx is None:
                continue
            self._update(d, [(_X, 1.0)], dx, rp)
            self._update(d, [(_Y, 1.0)], dy, rp)
        if vel is not None:
            v_e, v_n, c, s = vel
            ve, vym, fw, pf = hst[4], hst[5], hst[9], hst[10]
            bx = ve * (self.speed_scale + self.speed_turn * fw) + self.speed_force * pf
            by = vym
            # in the body frame of the heading believed at t_fix, where the model's errors
            # are independent: along, the slip's, across, eq 8's
            zx, zy = c * v_e + s * v_n, -s * v_e + c * v_n
            rv = self.vel_sigma ** 2
            aq = self._acc_err
            rx = rv + (self.odo_turn * ve * fw) ** 2 + aq * aq + (self.slip_out * ve *
                                                                  hst[11]) ** 2
            ry = rv + (self.side_rel * vym) ** 2
            self._update(d, [(_P, -by), (_K, ve), (_KW, ve * fw), (_KF, pf)], zx - bx, rx,
                         5.0)
            self._update(d, [(_P, bx)], zy - by, ry, 5.0)
        if dpsi is not None:
            self._update(d, [(_P, 1.0)], dpsi, self.heading_sigma ** 2,
                         5.0)
        # carry the correction from t_fix to now through the odometry since
        dn = d[:]
        for i, g in self._transition(acc, self._acc):
            dn[i] += sum(v * d[k] for k, v in g)
        self._pend_x += dn[_X]
        self._pend_y += dn[_Y]
        self._pend_p += dn[_P]
        self._tot_x += dn[_X]
        self._tot_y += dn[_Y]
        self._tot_p += dn[_P]
        if self.has_gyro:
            self.gyro_bias = min(0.5, max(-0.5, self.gyro_bias + dn[_U]))
        else:
            self.yaw_scale = min(1.5, max(0.3, self.yaw_scale + dn[_U]))
        self.speed_scale = min(1.5, max(0.2, self.speed_scale + dn[_K]))
        self.speed_turn = min(0.5, max(-0.5, self.speed_turn + dn[_KW]))
        self.speed_force = min(0.05, max(-0.01, self.speed_force + dn[_KF]))

    def _heading_cov(self, sigma: float) -> None:
        """The heading uncorrelated with the rest, of standard deviation sigma."""
        P = self.P
        for i in range(_N):
            P[_P][i] = P[i][_P] = 0.0
        P[_P][_P] = sigma * sigma

    def _take_heading(self, dphi: float, sigma: float) -> None:
        """The first heading or course: taken whole, the heading becomes known."""
        self.heading_known = True
        self.set_heading(wrap_angle(self.phi + dphi))
        self._heading_cov(sigma)
