"""State estimation: pose, body velocity and yaw rate from encoders + GNSS (+ gyro, heading).

``WheelSpeedTracker`` turns quantised encoder angles into sprocket speeds (a type-2
tracking loop, i.e. a PLL on the angle). ``PoseEstimator`` dead-reckons the pose at the
inner rate from the encoder speed (scaled by a GNSS-estimated speed factor, which absorbs
the mean longitudinal slip), the yaw rate of the gyro (bias estimated) or, without a gyro,
of the encoders (scaled by an estimated steering efficiency), and the side slip of eq 8.
GNSS fixes correct it with fixed gains; their latency is compensated by comparing each fix
with the pose estimated at the fix's time (a short history ring) and shifting the present
estimate by the correction. Heading comes from a dual-antenna heading where fitted, else
from the GNSS course over ground minus the side-slip angle.
"""

from __future__ import annotations

import math

from tmrctl.firmware.control.robot import G, wrap_angle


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
    """

    __slots__ = ("bandwidth", "theta", "w", "_dt", "_l1", "_l2", "_started")

    def __init__(self, bandwidth: float = 150.0) -> None:
        self.bandwidth = bandwidth
        self.theta = self.w = 0.0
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
        self.theta += dt * (self.w + self._l1 * e)
        self.w += dt * self._l2 * e
        return self.w


class PoseEstimator:
    """Pose and body velocity from encoders, GNSS, optional gyro and optional heading."""

    __slots__ = ("r", "b", "L", "mu_t", "has_gyro", "pos_gain", "speed_gain", "heading_gain",
                 "bias_gain", "latency", "min_course_speed", "x", "y", "phi", "v_x", "v_y", "w",
                 "speed_scale", "yaw_scale", "gyro_bias", "gnss_v_x", "gnss_ok", "blend_time",
                 "_pend_x", "_pend_y", "_pend_p", "_cum_x", "_cum_y", "_cum_p", "_hist_t",
                 "_hist_x", "_hist_y", "_hist_p", "_hist_v", "_hist_vy", "_hist_cx",
                 "_hist_cy", "_hist_cp", "_hi", "_n", "fixes", "rejected", "rejected_in_row",
                 "reinit_after", "heading_known", "gnss_v_enc", "_hn", "_last_fix")

    HIST = 128  # the shortest pose history, ticks

    def __init__(self, r: float, b: float, L: float, has_gyro: bool = True,
                 mu_t: float = 0.5, pos_gain: float = 0.4, speed_gain: float = 0.05,
                 heading_gain: float = 0.15, bias_gain: float = 0.02, latency: float = 0.05,
                 min_course_speed: float = 0.3, blend_time: float = 0.1,
                 history_s: float = 0.0, rate: float = 500.0) -> None:
        self.r, self.b, self.L, self.mu_t = r, b, L, mu_t
        self.has_gyro = has_gyro
        self.pos_gain, self.speed_gain = pos_gain, speed_gain
        self.heading_gain, self.bias_gain = heading_gain, bias_gain
        self.latency, self.min_course_speed = latency, min_course_speed
        self.x = self.y = self.phi = 0.0
        self.v_x = self.v_y = self.w = 0.0
        self.speed_scale = 1.0
        self.yaw_scale = 1.0
        self.gyro_bias = 0.0
        self.gnss_v_x = 0.0  # encoder-independent forward speed, for the slip observer
        self.gnss_v_enc = 0.0  # the encoders' zero-slip forward speed at that fix's time
        self.gnss_ok = False
        self.blend_time = blend_time
        self._pend_x = self._pend_y = self._pend_p = 0.0  # corrections not yet applied
        self._cum_x = self._cum_y = self._cum_p = 0.0  # corrections applied so far
        # the pose history must reach back past the largest latency a fix can have, at
        # the inner rate: at 4 kHz 128 ticks are 32 ms, less than the F9P's 50 ms
        n = max(self.HIST, int(math.ceil(rate * history_s)) + 1)
        self._hn = n
        self._hist_t = [0.0] * n
        self._hist_x = [0.0] * n
        self._hist_y = [0.0] * n
        self._hist_p = [0.0] * n
        self._hist_v = [0.0] * n
        self._hist_vy = [0.0] * n
        self._hist_cx = [0.0] * n
        self._hist_cy = [0.0] * n
        self._hist_cp = [0.0] * n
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

    def reset(self, x: float, y: float, phi: float, heading_known: bool = True) -> None:
        """Start from a known pose (the simulator knows it; the robot does not)."""
        self.x, self.y, self.phi = x, y, phi
        self._n = 0
        self.heading_known = heading_known

    def propagate(self, t: float, dt: float, w_l: float, w_r: float,
                  gyro: float | None = None) -> None:
        """Dead-reckon one inner step from sprocket speeds and the gyro (if any)."""
        r = self.r
        v = 0.5 * r * (w_l + w_r) * self.speed_scale
        if gyro is not None and self.has_gyro:
            w = gyro - self.gyro_bias
        else:
            w = r * (w_r - w_l) / self.b * self.yaw_scale
        eps = self.L * v * abs(w) / (2.0 * self.mu_t * G)  # eq 2 (corrected)
        lim = 0.5 * self.L
        eps = lim if eps > lim else (-lim if eps < -lim else eps)
        vy = -w * eps  # eq 8
        c, s = math.cos(self.phi), math.sin(self.phi)
        # GNSS corrections are blended in over blend_time instead of applied as steps
        a = dt / self.blend_time if dt < self.blend_time else 1.0
        ax, ay, ap = a * self._pend_x, a * self._pend_y, a * self._pend_p
        self._pend_x -= ax
        self._pend_y -= ay
        self._pend_p -= ap
        self._cum_x += ax
        self._cum_y += ay
        self._cum_p += ap
        self.x += (v * c - vy * s) * dt + ax
        self.y += (v * s + vy * c) * dt + ay
        self.phi = wrap_angle(self.phi + w * dt + ap)
        self.v_x, self.v_y, self.w = v, vy, w
        i = self._hi
        self._hist_t[i] = t
        self._hist_x[i] = self.x
        self._hist_y[i] = self.y
        self._hist_p[i] = self.phi
        self._hist_v[i] = v
        self._hist_vy[i] = vy
        self._hist_cx[i] = self._cum_x
        self._hist_cy[i] = self._cum_y
        self._hist_cp[i] = self._cum_p
        self._hi = (i + 1) % self._hn
        if self._n < self._hn:
            self._n += 1

    def set_heading(self, phi: float) -> None:
        """Set the heading (and the history with it), e.g. from an operator's placement."""
        d = wrap_angle(phi - self.phi)
        self.phi = wrap_angle(phi)
        hp = self._hist_p
        for j in range(self._hn):
            hp[j] = wrap_angle(hp[j] + d)

    def _at(self, t: float) -> int:
        """Index of the history entry nearest to (not after) time t."""
        n, h = self._n, self._hn
        best = (self._hi - 1) % h
        for k in range(1, n + 1):
            j = (self._hi - k) % h
            if self._hist_t[j] <= t:
                return j
            best = j
        return best

    def correct_gnss(self, t_fix: float, e: float, n: float, v_e: float | None = None,
                     v_n: float | None = None, heading: float | None = None,
                     gate: float = 0.5) -> bool:
        """Apply one GNSS fix measured at t_fix (ENU metres; velocity in m/s; heading rad).

        Returns False when the fix is rejected by the innovation gate (e.g. a multipath
        jump), True when it was applied. After ``reinit_after`` fixes in a row are rejected,
        GNSS is trusted again and the position re-initialised from the fix.
        """
        if not (math.isfinite(t_fix) and math.isfinite(e) and math.isfinite(n)) or any(
                v is not None and not math.isfinite(v) for v in (v_e, v_n, heading)):
            # NaN passes the gate below (every comparison with NaN is False): refuse it
            # here. It counts as a rejection but never towards re-initialisation.
            self.rejected += 1
            self.rejected_in_row = max(1, self.rejected_in_row)
            return False
        j = self._at(t_fix)
        # what we now believe the pose was at t_fix: the estimate then, plus every
        # correction applied or pending since
        px = self._hist_x[j] + self._cum_x - self._hist_cx[j] + self._pend_x
        py = self._hist_y[j] + self._cum_y - self._hist_cy[j] + self._pend_y
        pp = self._hist_p[j] + self._cum_p - self._hist_cp[j] + self._pend_p
        if (t_fix, e, n) == self._last_fix:
            # the same epoch again, now with its heading (a heading sentence or frame that
            # arrived after the epoch's GGA): its position is in already, take the heading
            if heading is not None:
                self._apply_heading(wrap_angle(heading - pp), True)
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
            for h in range(self._hn):
                self._hist_x[h] += dx
                self._hist_y[h] += dy
            if heading is not None:  # a dual-antenna heading with the first fix
                self._apply_heading(wrap_angle(heading - pp), True)
            self.gnss_ok = True
            return True
        k = self.pos_gain
        self._pend_x += k * dx
        self._pend_y += k * dy
        dphi = 0.0
        measured = False  # a heading or course measurement this fix (dphi may be 0.0)
        if heading is not None:
            dphi = wrap_angle(heading - pp)
            measured = True
        elif v_e is not None and v_n is not None:
            speed = math.hypot(v_e, v_n)
            vx_hist = self._hist_v[j]
            if speed > self.min_course_speed and vx_hist > 0.0:
                alpha = math.atan2(self._hist_vy[j], vx_hist)
                dphi = wrap_angle(math.atan2(v_n, v_e) - alpha - pp)
                measured = True
        if v_e is not None and v_n is not None:
            c, s = math.cos(pp), math.sin(pp)
            vbx = c * v_e + s * v_n
            self.gnss_v_x = vbx
            venc = self._hist_v[j] / self.speed_scale if self.speed_scale else 0.0
            self.gnss_v_enc = venc
            if abs(venc) > self.min_course_speed:
                ratio = vbx / venc
                if 0.2 < ratio < 1.5:
                    self.speed_scale += self.speed_gain * (ratio - self.speed_scale)
        self._apply_heading(dphi, measured)
        self.gnss_ok = True
        return True

    def _apply_heading(self, dphi: float, measured: bool) -> None:
        """A heading innovation dphi (rad) at the fix's time: the first one is taken whole
        (the heading becomes known), later ones through the heading gain and the gyro bias
        (or the yaw scale without a gyro)."""
        if measured and not self.heading_known:  # the first heading: take it whole
            self.heading_known = True
            self.set_heading(wrap_angle(self.phi + dphi))
            return
        if dphi != 0.0:
            kh = self.heading_gain if self.has_gyro else min(1.0, 2.0 * self.heading_gain)
            self._pend_p += kh * dphi
            if self.has_gyro:
                self.gyro_bias -= self.bias_gain * dphi
            elif abs(self.w) > 0.1:
                ys = self.yaw_scale + 0.5 * self.bias_gain * dphi / self.w * 10.0
                self.yaw_scale = 0.5 if ys < 0.5 else (1.2 if ys > 1.2 else ys)
