"""Reference trajectories: the figure-8 of eq 65, a circle, a line, and CSV paths.

Every trajectory gives, at time t, the reference state used by the upper controller:
position (x_d, y_d), heading phi_d = atan2(y_d', x_d'), speed v_d, yaw rate w_d, and the
feed-forward derivatives v_d', w_d'. World frame ENU, radians.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
import stat
import warnings
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

RefState = tuple[float, float, float, float, float, float, float]
"""(x_d, y_d, phi_d, v_d, w_d, v_d', w_d')"""


class TrajectoryError(ValueError):
    """A trajectory could not be built; the message names the problem (file, line)."""


class Trajectory(ABC):
    """A time-parameterised reference path."""

    name: str = "trajectory"
    duration: float = math.inf
    closed: bool = False
    """A closed path ends where it starts and may be run for more than one lap."""

    @abstractmethod
    def sample(self, t: float) -> RefState:
        """The reference state at time t (clamped to the path's time span)."""


class Figure8(Trajectory):
    """Eq 65: x_d = A cos(a t + pi/2), y_d = B cos(2 a t + pi/2); one lap is 2 pi / a."""

    name = "figure8"
    closed = True

    def __init__(self, ax: float = 5.0, ay: float = 3.0, rate: float = 0.2) -> None:
        self.ax, self.ay, self.a = ax, ay, rate
        self.duration = 2.0 * math.pi / rate

    def sample(self, t: float) -> RefState:
        a, A, B = self.a, self.ax, self.ay
        s1, c1 = math.sin(a * t), math.cos(a * t)
        s2, c2 = math.sin(2 * a * t), math.cos(2 * a * t)
        x, y = -A * s1, -B * s2
        dx, dy = -A * a * c1, -2 * B * a * c2
        ddx, ddy = A * a * a * s1, 4 * B * a * a * s2
        dddx, dddy = A * a ** 3 * c1, 8 * B * a ** 3 * c2
        v2 = dx * dx + dy * dy
        v = math.sqrt(v2)
        cross = dx * ddy - dy * ddx
        w = cross / v2
        dv = (dx * ddx + dy * ddy) / v
        dcross = dx * dddy - dy * dddx
        dw = (dcross * v2 - cross * 2.0 * (dx * ddx + dy * ddy)) / (v2 * v2)
        return x, y, math.atan2(dy, dx), v, w, dv, dw


class Circle(Trajectory):
    """A counter-clockwise circle of radius R at speed v, starting at the origin heading east."""

    name = "circle"
    closed = True

    def __init__(self, radius: float = 2.0, speed: float = 1.0) -> None:
        self.R, self.v = radius, speed
        self.w = speed / radius
        self.duration = 2.0 * math.pi / self.w

    def sample(self, t: float) -> RefState:
        th = self.w * t
        return (self.R * math.sin(th), self.R * (1.0 - math.cos(th)),
                math.atan2(math.sin(th), math.cos(th)), self.v, self.w, 0.0, 0.0)


class Line(Trajectory):
    """A straight line along +x (east) at constant speed."""

    name = "line"

    def __init__(self, speed: float = 1.0, length: float = 30.0) -> None:
        self.v = speed
        self.duration = length / speed

    def sample(self, t: float) -> RefState:
        return self.v * t, 0.0, 0.0, self.v, 0.0, 0.0, 0.0


def detect_precision(*cols: np.ndarray) -> float:
    """The rounding step of tabulated coordinates (m): the coarsest 10^-d, d = 0..9, of
    which every value is a whole multiple; 1e-9 for full precision."""
    vals = np.concatenate([np.asarray(c, dtype=float).ravel() for c in cols])
    vals = vals[np.isfinite(vals)]
    for d in range(10):
        q = 10.0 ** -d
        k = vals / q
        if np.all(np.abs(k - np.round(k)) <= 1e-6 * np.maximum(1.0, np.abs(k)) + 1e-9):
            return q
    return 1e-9


class SampledTrajectory(Trajectory):
    """A tabulated path, fitted once at load by smoothing splines x(t), y(t).

    Heading, speed, yaw rate and their derivatives come from the fit's analytic
    derivatives, not from differences of the samples: a coordinate rounded to q becomes
    noise of q/(v dt^k) in the k-th difference, which at 4 decimals and 10 ms is a yaw
    rate noise of 0.3 rad/s and a yaw acceleration noise of 30 rad/s^2 (docs/model.md 10).
    The splines are quintic (w_d' needs the third derivative to be continuous) with the
    smoothing budget of the file's rounding: sum of squared residuals n (q^2/12 + floor^2).
    ``fit_dev_max`` is the largest distance of a sample from the fit (m); a fit deviating
    by more than ``fit_bound`` is refused. ``direction`` (+1/-1 per sample) makes stretches
    run in reverse: the heading is the tangent plus pi there and v_d < 0.
    """

    FLOOR = 2e-4  # m: smoothing floor (full-precision files still get a C3 fit)

    def __init__(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, name: str,
                 precision: float = 0.0, direction: np.ndarray | None = None,
                 fit_bound: float | None = None) -> None:
        from scipy.interpolate import UnivariateSpline

        if len(t) < 6:
            raise TrajectoryError(f"{name}: needs at least 6 points")
        self.name = name
        q = precision if precision > 0.0 else detect_precision(x, y)
        self.precision = q
        sd2 = q * q / 12.0 + self.FLOOR ** 2
        n = len(t)
        try:
            with warnings.catch_warnings():
                # FITPACK's "maximal number of iterations ... s too small" still returns a
                # fit, whose residual misses the smoothing budget: the deviation bound
                # below judges that fit; the warning would only be noise on the
                # operator's terminal or in the service's journal
                warnings.simplefilter("ignore", UserWarning)
                sx = UnivariateSpline(t, x, k=5, s=n * sd2)
                sy = UnivariateSpline(t, y, k=5, s=n * sd2)
        except ValueError as e:  # scipy's own check of the input
            raise TrajectoryError(f"{name}: cannot fit the path: {e}") from None
        dev = np.hypot(sx(t) - x, sy(t) - y)
        self.fit_dev_max = float(dev.max())
        self.fit_dev_rms = float(np.sqrt(np.mean(dev * dev)))
        # 1 cm (the RTK noise) at least: a stop-and-go step in speed is smoothed by mm
        bound = fit_bound if fit_bound is not None else max(5.0 * math.sqrt(sd2) + 1e-3, 0.01)
        self.fit_bound = bound
        if not self.fit_dev_max <= bound:
            raise TrajectoryError(f"{name}: the smoothed path deviates {self.fit_dev_max:.4f} m "
                                  f"from the file (allowed {bound:.4f} m at a precision of "
                                  f"{q:g} m)")
        dt = 0.01
        tg = np.arange(t[0], t[-1] + 0.5 * dt, dt)
        d = [sx.derivative(k)(tg) if k else sx(tg) for k in range(4)]
        e = [sy.derivative(k)(tg) if k else sy(tg) for k in range(4)]
        xg, dx, ddx, dddx = d
        yg, dy, ddy, dddy = e
        sgn = np.ones(len(tg))
        if direction is not None:
            sgn = np.where(np.interp(tg, t, np.asarray(direction, dtype=float)) < 0, -1.0, 1.0)
        v2 = dx * dx + dy * dy
        speed = np.sqrt(v2)
        moving = speed > 1e-3
        if not moving.any():
            raise TrajectoryError(f"{name}: the path never moves")
        phi = np.arctan2(sgn * dy, sgn * dx)
        # hold the heading where the path stands still
        idx = np.where(moving, np.arange(len(tg)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(moving))
        idx[:first] = first
        phi = np.unwrap(phi[idx])
        safe = np.where(moving, v2, 1.0)
        cross = dx * ddy - dy * ddx
        w = np.where(moving, cross / safe, 0.0)
        dv = np.where(moving, (dx * ddx + dy * ddy) / np.sqrt(safe), 0.0)
        dcross = dx * dddy - dy * dddx
        dw = np.where(moving, (dcross * safe - 2.0 * cross * (dx * ddx + dy * ddy))
                      / (safe * safe), 0.0)
        cols = [xg, yg, phi, sgn * speed, w, sgn * dv, dw]
        self.t0, self.dt, self.n = float(tg[0]), dt, len(tg)
        self.duration = float(tg[-1] - tg[0])
        self.table = np.stack(cols, 1)
        self.rows = [tuple(float(c) for c in row) for row in self.table]

    def sample(self, t: float) -> RefState:
        u = (t - self.t0) / self.dt
        if u <= 0.0:
            return self.rows[0]
        i = int(u)
        if i >= self.n - 1:
            return self.rows[-1]
        f = u - i
        a, b = self.rows[i], self.rows[i + 1]
        x, y, p, v, w, dv, dw = (a[k] + f * (b[k] - a[k]) for k in range(7))
        return x, y, math.atan2(math.sin(p), math.cos(p)), v, w, dv, dw


MAX_CSV_BYTES = 64 << 20  # a 10^6-row t,x,y file is ~25 MiB
MAX_CSV_ROWS = 1_000_000
MAX_SPAN_S = 3600.0  # the path is tabulated every 10 ms: one hour is ~100 MB in memory
MAX_PATH_M = 20_000.0  # waypoints are densified every 1 cm
MAX_COORD_M = 1e6  # x, y in the local ENU frame
MAX_SPEED = 100.0  # m/s, far above any tracked robot: a bound on the derivatives
MIN_STEP_S = 1e-4  # spacing of the t column


def check_feasible(traj: Trajectory, r: float, b: float, wheel_speed_max: float) -> None:
    """Refuse a path that asks for a sprocket speed beyond the limit (zero slip), naming the
    path's speed and the limit; sampled every 10 ms over one lap."""
    n = max(2, min(200_000, int(math.ceil(traj.duration / 0.01)) + 1))
    worst, at = 0.0, (0.0, 0.0, 0.0)
    for k in range(n):
        t = k * traj.duration / (n - 1)
        v, w = traj.sample(t)[3:5]
        need = (abs(v) + 0.5 * b * abs(w)) / r
        if need > worst:
            worst, at = need, (t, v, w)
    if worst > wheel_speed_max:
        t, v, w = at
        raise TrajectoryError(
            f"{traj.name}: at t = {t:.2f} s the path asks for {abs(v):.2f} m/s at "
            f"{w:.2f} rad/s, a sprocket speed of {worst:.1f} rad/s; the limit is "
            f"{wheel_speed_max:g} rad/s ({wheel_speed_max * r:.2f} m/s straight ahead)")


def _read_csv(path: Path) -> tuple[list[str], list[list[float]]]:
    """Header and rows of a trajectory CSV. Any file is hostile here: its size, encoding,
    row count and values are bounded, and a problem is named by line, never by echoing
    the file's content. A UTF-8 BOM is accepted."""
    try:
        # O_NONBLOCK: a FIFO or a device does not block the open; only regular files
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise TrajectoryError(f"{path}: not a regular file")
            raw = f.read(MAX_CSV_BYTES + 1)
    except OSError as e:
        raise TrajectoryError(f"{path}: cannot read: {e.strerror or e}") from None
    if len(raw) > MAX_CSV_BYTES:
        raise TrajectoryError(f"{path}: larger than {MAX_CSV_BYTES >> 20} MiB")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise TrajectoryError(f"{path}: not a UTF-8 text file (byte {e.start})") from None
    if "\0" in text:
        raise TrajectoryError(f"{path}: not a text file (NUL byte)")
    try:
        rows = [r for r in csv.reader(text.splitlines())
                if r and not r[0].lstrip().startswith("#")]
    except csv.Error as e:
        raise TrajectoryError(f"{path}: not a CSV file: {e}") from None
    if not rows:
        raise TrajectoryError(f"{path}: empty file")
    if len(rows) - 1 > MAX_CSV_ROWS:
        raise TrajectoryError(f"{path}: {len(rows) - 1} rows; allowed at most {MAX_CSV_ROWS}")
    header = [h.strip().lower() for h in rows[0]]
    if not {"x", "y"} <= set(header):
        raise TrajectoryError(f"{path}: line 1: expected a header naming columns t,x,y "
                              "or x,y[,v]")
    data: list[list[float]] = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise TrajectoryError(f"{path}: line {n}: expected {len(header)} values, "
                                  f"got {len(row)}")
        try:
            vals = [float(c) for c in row]
        except ValueError:
            raise TrajectoryError(f"{path}: line {n}: not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise TrajectoryError(f"{path}: line {n}: non-finite value")
        data.append(vals)
    _check_extent(path, header, data)
    return header, data


def _check_extent(path: Path, header: list[str], data: list[list[float]]) -> None:
    """Refuse values whose derivatives or tabulation would overflow or not fit in memory."""
    col = {h: i for i, h in enumerate(header)}
    ix, iy = col["x"], col["y"]
    for n, row in enumerate(data, start=2):
        if abs(row[ix]) > MAX_COORD_M or abs(row[iy]) > MAX_COORD_M:
            raise TrajectoryError(f"{path}: line {n}: x, y beyond {MAX_COORD_M:g} m")
        if "v" in col and not 0.0 < abs(row[col["v"]]) <= MAX_SPEED:
            raise TrajectoryError(f"{path}: line {n}: v must be in [-{MAX_SPEED:g}, 0) or "
                                  f"(0, {MAX_SPEED:g}] m/s (negative: reverse)")
    if "t" in col and len(data) >= 2:
        it = col["t"]
        span = data[-1][it] - data[0][it]
        if span > MAX_SPAN_S:
            raise TrajectoryError(f"{path}: column t spans {span:g} s; allowed at most "
                                  f"{MAX_SPAN_S:g} s")
        for n in range(1, len(data)):
            a, b = data[n - 1], data[n]
            dt = b[it] - a[it]
            if dt <= 0.0:
                continue  # the caller names a t that does not increase
            if dt < MIN_STEP_S or math.hypot(b[ix] - a[ix], b[iy] - a[iy]) > MAX_SPEED * dt:
                raise TrajectoryError(f"{path}: lines {n + 1}-{n + 2}: faster than "
                                      f"{MAX_SPEED:g} m/s or t steps below {MIN_STEP_S:g} s")
    elif "t" not in col:
        length = sum(math.hypot(b[ix] - a[ix], b[iy] - a[iy]) for a, b in itertools.pairwise(data))
        if length > MAX_PATH_M:
            raise TrajectoryError(f"{path}: the waypoints span {length:g} m; allowed at "
                                  f"most {MAX_PATH_M:g} m")
        if "v" in col:
            iv = col["v"]
            time_ = sum(math.hypot(b[ix] - a[ix], b[iy] - a[iy]) / min(abs(a[iv]), abs(b[iv]))
                        for a, b in itertools.pairwise(data))
            if time_ > MAX_SPAN_S:
                raise TrajectoryError(f"{path}: the waypoints take {time_:g} s at their "
                                      f"speeds; allowed at most {MAX_SPAN_S:g} s")


REVERSE_ACCEL = 0.5  # m/s^2: the speed ramp into and out of a change of direction
CUSP_SPEED = 0.05  # m/s: the speed at the turning point itself (keeps the time finite)


def from_csv(path: str | Path, speed: float = 1.0, precision: float = 0.0
             ) -> SampledTrajectory:
    """A CSV path: either time-stamped (columns t,x,y[,v]) or waypoints (x,y[,v]) at a
    speed. A negative v drives that stretch in reverse (time-stamped: only its sign is
    used). ``precision`` (m) is the file's rounding; 0 detects it from the values."""
    path = Path(path)
    header, data = _read_csv(path)
    arr = np.array(data, dtype=float).reshape(-1, len(header))
    col = {h: i for i, h in enumerate(header)}
    x, y = arr[:, col["x"]], arr[:, col["y"]]
    if "t" in col:
        t = arr[:, col["t"]]
        if len(t) < 3 or np.any(np.diff(t) <= 0):
            raise TrajectoryError(f"{path}: column t must be strictly increasing "
                                  "with at least 3 rows")
        direction = np.sign(arr[:, col["v"]]) if "v" in col else None
        return SampledTrajectory(t - t[0], x, y, path.name, precision, direction)
    # waypoints with a signed speed profile: densify, smooth the corners of each stretch
    # of one driving direction (a Gaussian of 0.25 m: curvature-continuous), time by arc
    # length, ramping the speed down into and up out of each change of direction
    v = arr[:, col["v"]] if "v" in col else np.full(len(x), speed)
    if np.sum(np.hypot(np.diff(x), np.diff(y))) > MAX_SPAN_S * speed and "v" not in col:
        raise TrajectoryError(f"{path}: the waypoints take more than {MAX_SPAN_S:g} s "
                              f"at {speed:g} m/s")
    if len(x) < 2 or np.any(v == 0):
        raise TrajectoryError(f"{path}: waypoints need at least 2 rows and speeds v != 0 "
                              "(negative: reverse)")
    seg = np.hypot(np.diff(x), np.diff(y))
    if np.any(seg <= 0):
        raise TrajectoryError(f"{path}: two consecutive waypoints are identical")
    q = precision if precision > 0.0 else detect_precision(x, y)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    sd = np.arange(0.0, s[-1], 0.01)
    xd, yd = np.interp(sd, s, x), np.interp(sd, s, y)
    # the speed is interpolated between waypoints; a segment is driven in the direction
    # of the sign of the speed at its end (x,y,v rows 0,0,1 / 8,0,1 / 0,0,-1: out, then
    # back in reverse)
    seg_of = np.clip(np.searchsorted(s, sd, side="right") - 1, 0, len(v) - 2)
    sign = np.sign(v[seg_of + 1])
    vd = np.interp(sd, s, np.abs(v))
    cuts = np.flatnonzero(np.diff(sign) != 0) + 1
    k = 25  # 0.25 m smoothing half-width
    ker = np.exp(-0.5 * (np.arange(-2 * k, 2 * k + 1) / k) ** 2)
    ker /= ker.sum()
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(sd)], strict=True):
        if b - a > 4 * k:
            xd[a:b] = np.convolve(np.pad(xd[a:b], 2 * k, mode="edge"), ker, mode="valid")
            yd[a:b] = np.convolve(np.pad(yd[a:b], 2 * k, mode="edge"), ker, mode="valid")
    speed_d = np.abs(vd)
    if len(cuts):
        dist = np.min(np.abs(sd[:, None] - sd[cuts][None, :]), axis=1)
        speed_d = np.minimum(speed_d, np.sqrt(CUSP_SPEED ** 2 + 2 * REVERSE_ACCEL * dist))
    t = np.concatenate([[0.0], np.cumsum(0.01 / speed_d[:-1])])
    tr = SampledTrajectory(t, xd, yd, path.name, 1e-9, sign, fit_bound=0.01)
    tr.precision = q
    return tr


def run_length(traj: Trajectory, requested: float) -> float:
    """How long a run on ``traj`` lasts: ``requested`` s, or the path's own length (one lap
    of a closed path) when ``requested`` is 0. A closed path runs as many laps as that
    takes; an open path cannot run past its end (TrajectoryError naming both lengths)."""
    if not requested > 0.0:
        return traj.duration
    if traj.closed or requested <= traj.duration + 1e-9:
        return requested
    raise TrajectoryError(f"{traj.name} is an open path of {traj.duration:.2f} s; a run of "
                          f"{requested:g} s would go past its end (omit the duration to "
                          "run the whole path)")


def make(name: str, speed: float = 1.0, circle_radius: float = 2.0,
         line_length: float = 30.0, precision: float = 0.0) -> Trajectory:
    """A trajectory by name (figure8, circle, line) or from a CSV file path."""
    if name == "figure8":
        return Figure8()
    if name == "circle":
        return Circle(circle_radius, speed)
    if name == "line":
        return Line(speed, line_length)
    if name.endswith(".csv") or Path(name).exists():
        return from_csv(name, speed, precision)
    raise TrajectoryError(f"unknown trajectory {name!r}; use figure8, circle, line "
                          "or a .csv file")


class SoftStart(Trajectory):
    """Any trajectory started from standstill through a time-scaling ramp (soft start).

    The wrapped path is followed at path time s(t) instead of t, with the path speed
    factor s'(t) rising smoothly from 0 to 1 over ``ramp_s`` (a smoothstep, u = t / T):

        s'(t) = 3 u^2 - 2 u^3,  s''(t) = 6 (u - u^2) / T,  s(t) = T (u^3 - u^4 / 2),

    and s(t) = t - T / 2 after the ramp. s' and s'' are continuous (both zero at u = 0 and
    s'' zero at u = 1), so position, heading, v_d = V(s) s', w_d = W(s) s' and their
    feed-forward derivatives v_d' = V'(s) s'^2 + V(s) s'' (likewise w_d') are continuous:
    the reference leaves standstill without a step and reaches the path's speed at T. The
    run lasts T / 2 longer than the wrapped path. ``ramp_s`` 0 is the wrapped path as is.
    """

    def __init__(self, inner: Trajectory, ramp_s: float) -> None:
        if not (ramp_s >= 0.0) or math.isinf(ramp_s):
            raise TrajectoryError(f"ramp_s must be finite and >= 0, got {ramp_s!r}")
        self.inner = inner
        self.ramp_s = float(ramp_s)
        self.name = inner.name
        self.closed = inner.closed
        self.duration = inner.duration + 0.5 * self.ramp_s

    def sample(self, t: float) -> RefState:
        T = self.ramp_s
        if not (t < T):  # after the ramp (and a zero ramp): the path, T / 2 behind
            return self.inner.sample(t - 0.5 * T)
        if t <= 0.0:
            x, y, phi, *_ = self.inner.sample(0.0)
            return x, y, phi, 0.0, 0.0, 0.0, 0.0
        u = t / T
        u2 = u * u
        s = T * u2 * (u - 0.5 * u2)
        ds = u2 * (3.0 - 2.0 * u)
        dds = 6.0 * (u - u2) / T
        x, y, phi, v, w, dv, dw = self.inner.sample(s)
        ds2 = ds * ds
        return x, y, phi, v * ds, w * ds, dv * ds2 + v * dds, dw * ds2 + w * dds


def soft_start(traj: Trajectory, ramp_s: float) -> Trajectory:
    """``traj`` with a soft start of ``ramp_s`` seconds (``traj`` itself when 0)."""
    return SoftStart(traj, ramp_s) if ramp_s > 0.0 else traj
