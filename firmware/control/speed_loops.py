"""Lower (wheel-speed) controllers: sprocket speed error -> motor torque, one per track.

``SuperTwistingSpeedLoop`` implements eqs 53-57 as corrected in docs/model.md:

    e   = w - w*                                              (eq 53)
    T   = J (w*' - mu_1 |e|^(1/2) sat(e/delta) + mu_2 x_2) + mu_w w - mu_4 sat(e/delta)
    x_2' = -mu_3 sat(e/delta_i)                               (eqs 55-57)

The signs of the super-twisting terms are replaced by boundary-layer saturations (eq 57):
delta for the proportional terms, and a narrow delta_i (about the encoder speed noise,
0.3 rad/s) for the integral, so that noise inside the layers is not switched.

with anti-windup at the torque limit (x_2 frozen while the torque is saturated in the
direction x_2 would push it, and bounded so that J mu_2 x_2 cannot exceed the limit).
The boundary layer delta is widened where the sample period and the drive lag cannot
hold the linear gain mu_4/delta stable: delta >= mu_4 (dt + lag) / (0.5 J).

``PiSpeedLoop`` is the PID baseline's wheel-speed loop: the same feed-forward, PI feedback.
"""

from __future__ import annotations

import math

_sqrt = math.sqrt


class SpeedLoop:
    """Common state of a wheel-speed loop."""

    __slots__ = ("J", "mu_w", "t_max", "lag", "torque", "saturated", "e")

    def __init__(self, J: float, mu_w: float, torque_max: float, torque_lag: float) -> None:
        self.J, self.mu_w, self.t_max, self.lag = J, mu_w, torque_max, torque_lag
        self.reset()

    def reset(self) -> None:
        self.torque = 0.0
        self.saturated = False
        self.e = 0.0


class SuperTwistingSpeedLoop(SpeedLoop):
    """Super-twisting wheel-speed loop with boundary layer and anti-windup (eqs 53-57)."""

    __slots__ = ("mu1", "mu2", "mu3", "mu4", "delta_s", "x2", "_dt", "_inv_delta", "_x2_max",
                 "_inv_delta_i")

    def __init__(self, J: float, mu_w: float, torque_max: float, torque_lag: float = 0.0,
                 mu1: float = 1.5, mu2: float = 2.0, mu3: float = 30.0, mu4: float = 25.0,
                 delta_s: float = 18.0, delta_i: float = 0.3) -> None:
        self.mu1, self.mu2, self.mu3, self.mu4, self.delta_s = mu1, mu2, mu3, mu4, delta_s
        super().__init__(J, mu_w, torque_max, torque_lag)
        self._x2_max = torque_max / (J * mu2) if mu2 > 0 else 0.0
        self._inv_delta_i = 1.0 / delta_i

    def reset(self) -> None:
        super().reset()
        self.x2 = 0.0
        self._dt = -1.0
        self._inv_delta = 0.0

    def boundary_layer(self, dt: float) -> float:
        """The boundary layer width used at sample period dt (rad/s)."""
        return max(self.delta_s, self.mu4 * (dt + self.lag) / (0.5 * self.J))

    def update(self, t: float, dt: float, w_ref: float, dw_ref: float, w: float) -> float:
        """One inner step; returns the torque command (N m), limited."""
        if dt != self._dt:  # (the measured dt: a new one most ticks in real time)
            self._dt = dt
            # 1 / boundary_layer(dt), inline: max(delta_s, mu4 (dt + lag) / (0.5 J))
            bl = self.mu4 * (dt + self.lag) / (0.5 * self.J)
            ds = self.delta_s
            self._inv_delta = inv_delta = 1.0 / (bl if bl > ds else ds)
        else:
            inv_delta = self._inv_delta
        e = w - w_ref
        self.e = e
        z = e * inv_delta
        sat = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
        J = self.J
        T = (J * (dw_ref - self.mu1 * _sqrt(abs(e)) * sat + self.mu2 * self.x2)
             + self.mu_w * w - self.mu4 * sat)
        tm = self.t_max
        zi = e * self._inv_delta_i
        dx2 = -self.mu3 * (1.0 if zi > 1.0 else (-1.0 if zi < -1.0 else zi))
        if T > tm:
            T = tm
            self.saturated = True
            if dx2 > 0.0:
                dx2 = 0.0
        elif T < -tm:
            T = -tm
            self.saturated = True
            if dx2 < 0.0:
                dx2 = 0.0
        else:
            self.saturated = False
        x2 = self.x2 + dx2 * dt
        xm = self._x2_max
        self.x2 = xm if x2 > xm else (-xm if x2 < -xm else x2)
        self.torque = T
        return T


class PiSpeedLoop(SpeedLoop):
    """PI wheel-speed loop of the PID baseline, with conditional-integration anti-windup."""

    __slots__ = ("kp", "ki", "integ")

    def __init__(self, J: float, mu_w: float, torque_max: float, torque_lag: float = 0.0,
                 kp: float = 2.0, ki: float = 20.0) -> None:
        self.kp, self.ki = kp, ki
        super().__init__(J, mu_w, torque_max, torque_lag)

    def reset(self) -> None:
        super().reset()
        self.integ = 0.0

    def update(self, t: float, dt: float, w_ref: float, dw_ref: float, w: float) -> float:
        """One inner step; returns the torque command (N m), limited."""
        e = w - w_ref
        self.e = e
        integ = self.integ + e * dt
        T = self.J * dw_ref + self.mu_w * w - self.kp * e - self.ki * integ
        tm = self.t_max
        if T > tm:
            T = tm
            self.saturated = True
            if e < 0.0:
                integ = self.integ
        elif T < -tm:
            T = -tm
            self.saturated = True
            if e > 0.0:
                integ = self.integ
        else:
            self.saturated = False
        self.integ = integ
        self.torque = T
        return T
