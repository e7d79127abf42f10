"""The controlled stop's motion (stop category 1): speed references ramped to zero.

When the supervisor enters CONTROLLED_STOP the loop stops following the trajectory and
drives the two sprocket-speed loops (the same super-twisting or PI loops that ran the
trajectory) with references that fall linearly from the last ones to zero. Both tracks
are scaled by the same factor, so the robot keeps the curvature it had (it stops along
the arc of the path it was on) and decelerates at ``decel`` (m/s^2) in hull speed, or,
turning on the spot, at ``decel`` in track speed. Once at zero the loops hold zero
speed until the supervisor has the brakes engaged.

Why not a time-scaling of the reference: the stop must work for every cause, including a
tracking error beyond its limit or a degraded pose estimate, where the path-following
controller is the part not to trust; the speed loops need only the encoders.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["SpeedRampStop"]


class SpeedRampStop:
    """Wheel-speed references from the last ones down to zero, fed to the speed loops."""

    __slots__ = ("r", "decel", "inertia_ratio", "active", "t0", "duration", "w_l0", "w_r0",
                 "w_l_ref", "w_r_ref")

    def __init__(self, r: float, decel: float, inertia_ratio: float = 1.0) -> None:
        if not (r > 0.0 and decel > 0.0 and inertia_ratio >= 1.0):
            raise ValueError(f"r and decel must be > 0 and inertia_ratio >= 1, got {r!r}, "
                             f"{decel!r}, {inertia_ratio!r}")
        self.r, self.decel = float(r), float(decel)
        self.inertia_ratio = float(inertia_ratio)
        self.active = False
        self.t0 = 0.0
        self.duration = 0.0
        self.w_l0 = self.w_r0 = 0.0
        self.w_l_ref = self.w_r_ref = 0.0

    def begin(self, t: float, w_l_ref: float, w_r_ref: float, v_hull: float = math.nan
              ) -> None:
        """Start the ramp at time t from the sprocket-speed references (rad/s) in force.

        ``v_hull`` (m/s), the estimated hull speed, sets the ramp's length, so that the hull
        (not the slipping tracks) decelerates at ``decel``; it is trusted between 80 % and
        100 % of the references' own speed (which includes the slip compensation)."""
        w_l_ref = w_l_ref if math.isfinite(w_l_ref) else 0.0
        w_r_ref = w_r_ref if math.isfinite(w_r_ref) else 0.0
        r = self.r
        v_ref = abs(0.5 * r * (w_l_ref + w_r_ref))
        v = abs(v_hull) if math.isfinite(v_hull) else v_ref
        v = v_ref if v > v_ref else (0.8 * v_ref if v < 0.8 * v_ref else v)
        turn = 0.5 * r * abs(w_r_ref - w_l_ref)  # track speed of the turn, b/2 |w|
        self.duration = max(v, turn) / self.decel
        self.t0 = t
        self.w_l0, self.w_r0 = w_l_ref, w_r_ref
        self.w_l_ref, self.w_r_ref = w_l_ref, w_r_ref
        self.active = True

    def end(self) -> None:
        self.active = False

    def references(self, t: float) -> tuple[float, float, float, float]:
        """(w_l_ref, w_r_ref, dw_l_ref, dw_r_ref) at time t (rad/s, rad/s^2)."""
        T = self.duration
        h = t - self.t0
        if not (h < T):  # done (or a zero-length ramp, or NaN time): hold zero
            self.w_l_ref = self.w_r_ref = 0.0
            return 0.0, 0.0, 0.0, 0.0
        k = 1.0 - h / T if h > 0.0 else 1.0
        self.w_l_ref, self.w_r_ref = k * self.w_l0, k * self.w_r0
        return self.w_l_ref, self.w_r_ref, -self.w_l0 / T, -self.w_r0 / T

    def torques(self, ctrl: Any, t: float, dt: float, w_l: float, w_r: float
                ) -> tuple[float, float]:
        """One tick of the ramp through the chained controller's speed loops (N m).

        The loops' feed-forward (J dw_ref) is scaled by ``inertia_ratio`` (J + m r^2 / 2)
        / J, so that it decelerates the hull as well: left to the loops' integral, the
        hull's share (more than half the torque) would be unwound only after the ramp
        ends, at the integral's rate, and the robot would roll back."""
        wl, wr, dwl, dwr = self.references(t)
        k = self.inertia_ratio
        return (ctrl.lower_l.update(t, dt, wl, k * dwl, w_l),
                ctrl.lower_r.update(t, dt, wr, k * dwr, w_r))
