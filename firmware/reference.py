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

    @abstractmethod
    def sample(self, t: float) -> RefState:
        """The reference state at time t (clamped to the path's time span)."""


class Figure8(Trajectory):
    """Eq 65: x_d = A cos(a t + pi/2), y_d = B cos(2 a t + pi/2); one lap is 2 pi / a."""

    name = "figure8"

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


class SampledTrajectory(Trajectory):
    """A path tabulated on a uniform time grid; derivatives by second-order differences."""

    def __init__(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, name: str) -> None:
        if len(t) < 3:
            raise TrajectoryError(f"{name}: needs at least 3 points")
        self.name = name
        # derivatives on the given samples (second order, non-uniform spacing), then
        # every channel interpolated onto a uniform 10 ms grid
        dx, dy = np.gradient(x, t), np.gradient(y, t)
        v = np.hypot(dx, dy)
        moving = v > 1e-3
        if not moving.any():
            raise TrajectoryError(f"{name}: the path never moves")
        phi = np.arctan2(dy, dx)
        # hold the heading where the path stands still
        idx = np.where(moving, np.arange(len(v)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(moving))
        idx[:first] = first
        phi = np.unwrap(phi[idx])
        w = np.gradient(phi, t)
        dv, dw = np.gradient(v, t), np.gradient(w, t)
        dt = 0.01
        tg = np.arange(t[0], t[-1] + 0.5 * dt, dt)
        cols = [np.interp(tg, t, c) for c in (x, y, phi, v, w, dv, dw)]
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
        if "v" in col and not 0.0 < row[col["v"]] <= MAX_SPEED:
            raise TrajectoryError(f"{path}: line {n}: v must be in (0, {MAX_SPEED:g}] m/s")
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
            time_ = sum(math.hypot(b[ix] - a[ix], b[iy] - a[iy]) / min(a[iv], b[iv])
                        for a, b in itertools.pairwise(data))
            if time_ > MAX_SPAN_S:
                raise TrajectoryError(f"{path}: the waypoints take {time_:g} s at their "
                                      f"speeds; allowed at most {MAX_SPAN_S:g} s")


def from_csv(path: str | Path, speed: float = 1.0) -> SampledTrajectory:
    """A CSV path: either time-stamped (columns t,x,y) or waypoints (x,y[,v]) at a speed."""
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
        return SampledTrajectory(t - t[0], x, y, path.name)
    # waypoints with a speed profile: densify, smooth the corners, time by arc length
    v = arr[:, col["v"]] if "v" in col else np.full(len(x), speed)
    if np.sum(np.hypot(np.diff(x), np.diff(y))) > MAX_SPAN_S * speed and "v" not in col:
        raise TrajectoryError(f"{path}: the waypoints take more than {MAX_SPAN_S:g} s "
                              f"at {speed:g} m/s")
    if len(x) < 2 or np.any(v <= 0):
        raise TrajectoryError(f"{path}: waypoints need at least 2 rows and speeds v > 0")
    seg = np.hypot(np.diff(x), np.diff(y))
    if np.any(seg <= 0):
        raise TrajectoryError(f"{path}: two consecutive waypoints are identical")
    s = np.concatenate([[0.0], np.cumsum(seg)])
    sd = np.arange(0.0, s[-1], 0.01)
    xd, yd, vd = np.interp(sd, s, x), np.interp(sd, s, y), np.interp(sd, s, v)
    k = 25  # 0.25 m smoothing half-width
    if len(sd) > 4 * k:
        ker = np.exp(-0.5 * (np.arange(-2 * k, 2 * k + 1) / k) ** 2)
        ker /= ker.sum()
        xd = np.convolve(np.pad(xd, 2 * k, mode="edge"), ker, mode="valid")
        yd = np.convolve(np.pad(yd, 2 * k, mode="edge"), ker, mode="valid")
    t = np.concatenate([[0.0], np.cumsum(0.01 / vd[:-1])])
    return SampledTrajectory(t, xd, yd, path.name)


def make(name: str, speed: float = 1.0, circle_radius: float = 2.0,
         line_length: float = 30.0) -> Trajectory:
    """A trajectory by name (figure8, circle, line) or from a CSV file path."""
    if name == "figure8":
        return Figure8()
    if name == "circle":
        return Circle(circle_radius, speed)
    if name == "line":
        return Line(speed, line_length)
    if name.endswith(".csv") or Path(name).exists():
        return from_csv(name, speed)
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
