"""Slip-factor disturbance observer (eqs 14-29 as corrected in docs/model.md).

One tunable parameter, kappa, read as a filter bandwidth in 1/s (eq 18). The observer
filters the measured body velocity X = (v_x, w) -- not read off the encoders alone: a
gyro, and the estimator's forward speed, whose slip model the EKF fits to the GNSS
velocity (docs/model.md section 5) -- and the zero-slip velocity
Xbar = (r (w_l + w_r)/2, r (w_r - w_l)/b) from the encoders (eq 14) through the same
first-order filter, and reads the slip of each track from the filtered velocity deficit
(eq 29 as corrected):

    s_l = 1 - (v_f - b w_f/2) / (vbar_f - b wbar_f/2)
    s_r = 1 - (v_f + b w_f/2) / (vbar_f + b wbar_f/2)

The disturbance estimate of eq 28, zeta = kappa (X - X_f) - U_f with U_f the filtered
derivative of Xbar, is exposed as ``zeta_v``, ``zeta_w`` (accelerations, m/s^2, rad/s^2).
The filters are discretised exactly (X_f += (1 - exp(-kappa dt)) (X - X_f)), so any
kappa is stable at any rate.
"""

from __future__ import annotations

import math

_exp = math.exp


class SlipObserver:
    """Estimate the longitudinal slip of both tracks (eqs 14-29)."""

    __slots__ = ("kappa", "r", "b", "hold_speed", "s_min", "s_max", "freeze_on_saturation",
                 "v_f", "w_f", "vb_f", "wb_f", "s_l", "s_r", "zeta_v", "zeta_w",
                 "_dt", "_alpha", "_started")

    def __init__(self, kappa: float, r: float, b: float, hold_speed: float = 0.05,
                 s_min: float = -0.5, s_max: float = 0.8,
                 freeze_on_saturation: bool = True) -> None:
        self.kappa, self.r, self.b = kappa, r, b
        self.hold_speed, self.s_min, self.s_max = hold_speed, s_min, s_max
        self.freeze_on_saturation = freeze_on_saturation
        self.reset()

    def reset(self) -> None:
        self.v_f = self.w_f = self.vb_f = self.wb_f = 0.0
        self.s_l = self.s_r = 0.0
        self.zeta_v = self.zeta_w = 0.0
        self._dt = -1.0
        self._alpha = 0.0
        self._started = False

    def update(self, t: float, dt: float, w_l: float, w_r: float, v_x: float, w: float,
               saturated: bool = False) -> tuple[float, float]:
        """Advance one step; returns the slip estimates (s_l, s_r).

        w_l, w_r: sprocket speeds from the encoders (rad/s); v_x, w: the hull's forward
        speed (m/s) and yaw rate (rad/s) of the same time, not read off the encoders alone
        (with RTK: the estimator's GNSS-anchored speed and the gyro; docs/model.md 5).
        """
        r, b = self.r, self.b
        vb = 0.5 * r * (w_l + w_r)  # eq 14, first row
        wb = r * (w_r - w_l) / b  # eq 14, third row (corrected)
        if not self._started:
            self.v_f, self.w_f, self.vb_f, self.wb_f = v_x, w, vb, wb
            self._started = True
        k = self.kappa
        if dt != self._dt:
            self._dt = dt
            self._alpha = a = 1.0 - _exp(-k * dt)
        else:
            a = self._alpha
        v_f = self.v_f
        w_f = self.w_f
        vb_f = self.vb_f
        wb_f = self.wb_f
        dv = v_x - v_f
        dw = w - w_f
        dvb = vb - vb_f
        dwb = wb - wb_f
        self.v_f = v_f = v_f + a * dv
        self.w_f = w_f = w_f + a * dw
        self.vb_f = vb_f = vb_f + a * dvb
        self.wb_f = wb_f = wb_f + a * dwb
        # eq 28: zeta = kappa (X - X_f) - U_f, with U_f = kappa (Xbar - Xbar_f)
        self.zeta_v = k * (dv - dvb)
        self.zeta_w = k * (dw - dwb)
        if saturated and self.freeze_on_saturation:
            # not held but released towards 0 at the filter's rate: while the command is
            # limited the slip is largely the compensation's own doing, and a held estimate
            # kept the 1/(1 - s) scaling, and so the limit, for good (docs/model.md 6.5)
            self.s_l -= a * self.s_l
            self.s_r -= a * self.s_r
            return self.s_l, self.s_r
        hb = 0.5 * b
        lo, hi, hold = self.s_min, self.s_max, self.hold_speed
        den = vb_f - hb * wb_f
        if abs(den) > hold:
            s = 1.0 - (v_f - hb * w_f) / den
            self.s_l = lo if s < lo else (hi if s > hi else s)
        den = vb_f + hb * wb_f
        if abs(den) > hold:
            s = 1.0 - (v_f + hb * w_f) / den
            self.s_r = lo if s < lo else (hi if s > hi else s)
        return self.s_l, self.s_r
