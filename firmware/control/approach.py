"""The approach: a smooth, slow path from where the robot stands to a trajectory's start.

``tmrctl ctl start --trajectory NAME --approach`` drives this first, then NAME. The path
is a cubic Bezier curve from the robot's pose to the start pose, tangent to the robot's
heading at one end and to the start heading at the other (a smooth, Dubins-like
connection without the straight-arc-straight kinks), so it has no heading step at either
end. The tangent length is the smallest of a few multiples of max(distance, turning
radius) whose curvature stays within ``max_curvature`` along the whole curve; no such
length: the approach is refused with the reason. The curve is driven at ``speed`` with a
trapezoidal speed profile (``accel``), from standstill to standstill, and handed to the
controller as an :class:`ApproachPath` (heading from the curve's tangent, yaw rate from
its curvature times the speed, their rates by differences).

Planning runs once per start, on numpy arrays of a few hundred points (about 1 ms).
"""

from __future__ import annotations

import math

import numpy as np

from tmrctl.firmware.control.reference import RefState, Trajectory


class ApproachError(ValueError):
    """No approach path within the limits; the message says why."""


_TANGENT_FACTORS = (0.2, 0.3, 0.45, 0.6, 0.8, 1.1, 1.5, 2.2)
_N = 200  # curve samples for the curvature check and the arc length


def _bezier(p: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, first and second derivatives of the cubic Bezier with control points p."""
    a = (1 - u)[:, None]
    b = u[:, None]
    pts = a**3 * p[0] + 3 * a**2 * b * p[1] + 3 * a * b**2 * p[2] + b**3 * p[3]
    d1 = 3 * a**2 * (p[1] - p[0]) + 6 * a * b * (p[2] - p[1]) + 3 * b**2 * (p[3] - p[2])
    d2 = 6 * a * (p[2] - 2 * p[1] + p[0]) + 6 * b * (p[3] - 2 * p[2] + p[1])
    return pts, d1, d2


def curve(x: float, y: float, phi: float, x1: float, y1: float, phi1: float,
          max_curvature: float) -> tuple[np.ndarray, float]:
    """The Bezier points (N x 2) from (x, y, phi) to (x1, y1, phi1) with the smallest
    largest curvature over a grid of the two tangent lengths, and that curvature (1/m);
    ApproachError when it exceeds ``max_curvature``. Curves that reverse (drive
    backwards somewhere) are not used."""
    scale = max(math.hypot(x1 - x, y1 - y), 1.0 / max_curvature)
    u = np.linspace(0.0, 1.0, _N)
    h0 = np.array([math.cos(phi), math.sin(phi)])
    h1 = np.array([math.cos(phi1), math.sin(phi1)])
    p0, p3 = np.array([x, y]), np.array([x1, y1])
    # every pair of tangent lengths at once: (candidates, points, 2)
    f = np.asarray(_TANGENT_FACTORS) * scale
    f0, f1 = (g.ravel()[:, None, None] for g in np.meshgrid(f, f, indexing="ij"))
    c1 = p0 + f0 * h0
    c2 = p3 - f1 * h1
    a, b = (1 - u)[None, :, None], u[None, :, None]
    d1 = 3 * a**2 * (c1 - p0) + 6 * a * b * (c2 - c1) + 3 * b**2 * (p3 - c2)
    d2 = 6 * a * (c2 - 2 * c1 + p0) + 6 * b * (p3 - 2 * c2 + c1)
    speed = np.hypot(d1[..., 0], d1[..., 1])
    forward = (np.sum(d1[:, 1:] * d1[:, :-1], axis=2) > 0).all(axis=1)  # no reversal
    ok = forward & (speed.min(axis=1) > 1e-6)  # no cusp
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.abs(d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / speed**3
    kmax = np.where(ok, kappa.max(axis=1), np.inf)
    i = int(np.argmin(kmax))
    best = float(kmax[i])
    best_pts = None
    if math.isfinite(best):
        best_pts = _bezier(np.array([p0, c1[i, 0], c2[i, 0], p3]), u)[0]
    if best_pts is None or best > max_curvature:
        raise ApproachError(
            f"no smooth approach from ({x:.2f}, {y:.2f}, heading {math.degrees(phi):.0f} deg) "
            f"to the start ({x1:.2f}, {y1:.2f}, heading {math.degrees(phi1):.0f} deg) within "
            f"trajectory.approach_max_curvature = {max_curvature:g} 1/m (best "
            f"{best:.2f} 1/m): move the robot farther from the start, or turn it towards it")
    return best_pts, best


class ApproachPath(Trajectory):
    """The timed Bezier: every channel on a 10 ms table, linearly interpolated.

    Heading from the curve's tangent (defined at standstill too, unlike a heading from
    the motion), yaw rate = curvature x speed, their rates by differences of the table."""

    def __init__(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, phi: np.ndarray,
                 v: np.ndarray, w: np.ndarray, name: str, length: float) -> None:
        self.name = name
        self.length = length
        dv, dw = np.gradient(v, t), np.gradient(w, t)
        self.dt = float(t[1] - t[0])
        self.duration = float(t[-1])
        self.rows = [tuple(float(c) for c in row)
                     for row in np.stack((x, y, phi, v, w, dv, dw), 1)]
        self.n = len(self.rows)

    def sample(self, t: float) -> RefState:
        u = t / self.dt
        if u <= 0.0:
            return self.rows[0]  # type: ignore[return-value]
        i = int(u)
        if i >= self.n - 1:
            return self.rows[-1]  # type: ignore[return-value]
        f = u - i
        a, b = self.rows[i], self.rows[i + 1]
        x, y, p, v, w, dv, dw = (a[k] + f * (b[k] - a[k]) for k in range(7))
        return x, y, math.atan2(math.sin(p), math.cos(p)), v, w, dv, dw


def plan(x: float, y: float, phi: float, x1: float, y1: float, phi1: float, speed: float,
         accel: float, max_curvature: float, name: str = "approach") -> ApproachPath:
    """The approach path from the robot's pose to the start pose, timed at ``speed``
    (m/s) with ``accel`` (m/s^2) from and to standstill."""
    if not (speed > 0 and accel > 0 and max_curvature > 0):
        raise ApproachError("approach speed, accel and max_curvature must be > 0")
    pts, _ = curve(x, y, phi, x1, y1, phi1, max_curvature)
    seg = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    s = np.concatenate(([0.0], np.cumsum(seg)))
    length = float(s[-1])
    if length < 1e-3:
        raise ApproachError("the robot is at the start already")
    # trapezoidal (or triangular) speed profile along the arc length
    v = min(speed, math.sqrt(accel * length))
    t_acc = v / accel
    s_acc = 0.5 * accel * t_acc**2
    t_cruise = (length - 2 * s_acc) / v
    total = 2 * t_acc + t_cruise
    t = np.arange(0.0, total + 0.005, 0.01)
    t[-1] = min(t[-1], total)
    s_t = np.where(t < t_acc, 0.5 * accel * t**2,
                   np.where(t < t_acc + t_cruise, s_acc + v * (t - t_acc),
                            length - 0.5 * accel * np.maximum(total - t, 0.0)**2))
    s_t = np.clip(s_t, 0.0, length)
    # heading and curvature along the curve, from its own derivatives (per sample u)
    u = np.linspace(0.0, 1.0, len(pts))
    d = np.gradient(pts, u, axis=0)
    dd = np.gradient(d, u, axis=0)
    sp = np.hypot(d[:, 0], d[:, 1])
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    kappa = (d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / sp**3
    xs = np.interp(s_t, s, pts[:, 0])
    ys = np.interp(s_t, s, pts[:, 1])
    phis = np.interp(s_t, s, heading)
    vs = np.where(t < t_acc, accel * t, np.where(t < t_acc + t_cruise, v,
                                                  np.maximum(accel * (total - t), 0.0)))
    ws = np.interp(s_t, s, kappa) * vs
    return ApproachPath(t, xs, ys, phis, vs, ws, name, length)
