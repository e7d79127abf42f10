"""Commissioning: jog with a deadman, the encoder/gyro/torque sign check and the torque step
test, run by the loop while the supervisor is COMMISSIONING.

Each task is stepped once per inner tick with the tick's measurements and returns the
torque commands and whether the brakes may be released. Every task ends the same way: the
track speeds are brought to zero, standstill is held for ``standstill_hold_s``, then the
brakes are engaged and the task reports. The supervisor's rules (e-stop, stale encoders,
NaN, drive not ready) stay in force throughout.

Sign conventions (REP-103): a positive sprocket angle drives its track forward; driving
the left track forward alone turns the robot clockwise (negative yaw rate), the right
track counter-clockwise.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.control.speed_loops import PiSpeedLoop

TASKS = ("jog", "encoders", "torque")


class CommissionError(ValueError):
    """A commissioning request that cannot be taken; the message says why."""


@dataclass(frozen=True)
class CommissionLimits:
    """The [commission] keys and the robot values the tasks need (SI units)."""

    jog_speed: float = 0.3
    deadman_s: float = 0.3
    test_torque: float = 1.0
    test_s: float = 1.0
    standstill_speed: float = 0.01
    standstill_hold_s: float = 0.2
    timeout_s: float = 10.0
    r: float = 0.1
    b: float = 0.65
    J: float = 0.05
    mu_w: float = 0.05
    torque_max: float = 10.0
    counts_per_rev: int = 8192
    inner_kp: float = 2.0
    inner_ki: float = 20.0

    @classmethod
    def from_config(cls, cfg: Config) -> CommissionLimits:
        c, r, ctl = cfg.commission, cfg.robot, cfg.controller
        return cls(c.jog_speed, c.deadman_s, c.test_torque, c.test_s,
                   c.standstill_speed, c.standstill_hold_s, c.timeout_s, r.r,
                   r.b, r.J, r.mu_w, r.torque_max, r.counts_per_rev,
                   ctl.inner_kp, ctl.inner_ki)


class Task(abc.ABC):
    """One commissioning task: drive, then stop to standstill, brakes on, report."""

    name = "task"
    closed_loop_stop = False
    """Stop through the speed loops (jog) or by coasting with zero torque (the checks,
    which must be safe with an encoder that counts backwards)."""

    def __init__(self, lim: CommissionLimits, t: float) -> None:
        self.lim = lim
        self.t0 = t
        self.stopping = False
        self.still_since = math.nan
        self.done = False
        self.report: dict[str, Any] = {"task": self.name}
        self._loop_l = PiSpeedLoop(lim.J, lim.mu_w, lim.torque_max, 0.0, lim.inner_kp,
                                   lim.inner_ki)
        self._loop_r = PiSpeedLoop(lim.J, lim.mu_w, lim.torque_max, 0.0, lim.inner_kp,
                                   lim.inner_ki)

    def abort(self, why: str) -> None:
        """Stop now (operator stop, disarm on the way): zero speed, then the brakes."""
        if not self.stopping:
            self.stopping = True
            self.report.setdefault("aborted", why)

    def _stop_step(self, t: float, dt: float, w_l: float, w_r: float
                   ) -> tuple[float, float, bool]:
        """Drive both tracks to zero speed; brakes on after standstill was held."""
        lim = self.lim
        still = max(abs(w_l), abs(w_r)) * lim.r <= lim.standstill_speed
        if still:
            if self.still_since != self.still_since:
                self.still_since = t
            if t - self.still_since >= lim.standstill_hold_s:
                self.done = True
                self.finish()
                return 0.0, 0.0, False
        else:
            self.still_since = math.nan
        if not self.closed_loop_stop:
            return 0.0, 0.0, True
        return (self._loop_l.update(t, dt, 0.0, 0.0, w_l),
                self._loop_r.update(t, dt, 0.0, 0.0, w_r), True)

    @abc.abstractmethod
    def finish(self) -> None:
        """Fill the report once standstill and the brakes are reached."""

    @abc.abstractmethod
    def step(self, t: float, dt: float, m: Measurements) -> tuple[float, float, bool]:
        """One tick: (torque left, torque right, brakes released)."""


class Measurements:
    """What a task sees each tick (reused, no allocation)."""

    __slots__ = ("w_l", "w_r", "theta_l", "theta_r", "gyro", "drive_speed_l",
                 "drive_speed_r", "drive_torque_l", "drive_torque_r")

    def __init__(self) -> None:
        self.w_l = self.w_r = self.theta_l = self.theta_r = 0.0
        self.gyro: float | None = None
        self.drive_speed_l = self.drive_speed_r = 0.0
        self.drive_torque_l = self.drive_torque_r = 0.0


class Jog(Task):
    """Track speeds from the operator, limited to ``jog_speed``, with a deadman: a command
    not refreshed within ``deadman_s`` gives zero speed at the next tick, then standstill,
    then the brakes."""

    name = "jog"
    closed_loop_stop = True

    def __init__(self, lim: CommissionLimits, t: float) -> None:
        super().__init__(lim, t)
        self.v_l = self.v_r = 0.0
        self.t_refresh = t
        self.refreshes = 0

    def command(self, t: float, args: dict[str, Any]) -> str:
        """Refresh the jog: ``speed`` (m/s) and ``yaw_rate`` (rad/s), or ``left``/``right``
        (m/s). Either is scaled down together so that no track exceeds ``jog_speed``."""
        lim = self.lim
        if self.stopping:
            raise CommissionError("jog is stopping; start a new jog once it has ended")
        if "left" in args or "right" in args:
            v_l, v_r = _finite(args, "left"), _finite(args, "right")
        else:
            v, w = _finite(args, "speed"), _finite(args, "yaw_rate")
            v_l, v_r = v - w * lim.b / 2.0, v + w * lim.b / 2.0
        peak = max(abs(v_l), abs(v_r))
        k = lim.jog_speed / peak if peak > lim.jog_speed else 1.0
        self.v_l, self.v_r = v_l * k, v_r * k
        self.t_refresh = t
        self.refreshes += 1
        return (f"jog: left {self.v_l:+.3f} m/s, right {self.v_r:+.3f} m/s"
                + (f" (limited to {lim.jog_speed:g} m/s)" if k < 1.0 else ""))

    def step(self, t: float, dt: float, m: Measurements) -> tuple[float, float, bool]:
        if not self.stopping and t - self.t_refresh > self.lim.deadman_s:
            self.stopping = True
            self.report["ended"] = "deadman: no refresh within " \
                                   f"{self.lim.deadman_s:g} s"
            self.report["deadman_t"] = t
        if self.stopping:
            return self._stop_step(t, dt, m.w_l, m.w_r)
        r = self.lim.r
        return (self._loop_l.update(t, dt, self.v_l / r, 0.0, m.w_l),
                self._loop_r.update(t, dt, self.v_r / r, 0.0, m.w_r), True)

    def finish(self) -> None:
        self.report.setdefault("ended", "stopped")
        self.report["refreshes"] = self.refreshes


class EncoderCheck(Task):
    """Drive each track alone with ``test_torque`` for ``test_s`` (left, then right), and
    compare what moved with the config: encoder count sign against the drive's measured
    speed and the commanded torque, gyro sign against the turn one track makes, and the
    counts per revolution against the drive's speed."""

    name = "encoders"

    def __init__(self, lim: CommissionLimits, t: float) -> None:
        super().__init__(lim, t)
        self.phase = 0  # 0: left drives, 1: left coasts, 2: right drives, 3: right coasts
        self.t_phase = t
        self.acc = {side: {"dtheta_l": 0.0, "dtheta_r": 0.0, "gyro": 0.0, "gyro_n": 0,
                           "drive": 0.0, "enc": 0.0, "torque_meas": 0.0}
                    for side in ("left", "right")}
        self._theta0: tuple[float, float] | None = None

    def step(self, t: float, dt: float, m: Measurements) -> tuple[float, float, bool]:
        lim = self.lim
        if self.stopping:
            return self._stop_step(t, dt, m.w_l, m.w_r)
        side = "left" if self.phase < 2 else "right"
        a = self.acc[side]
        if self._theta0 is None:
            self._theta0 = (m.theta_l, m.theta_r)
        a["dtheta_l"] = m.theta_l - self._theta0[0]
        a["dtheta_r"] = m.theta_r - self._theta0[1]
        if m.gyro is not None:
            a["gyro"] += m.gyro * dt
            a["gyro_n"] += 1
        w_enc = m.w_l if side == "left" else m.w_r
        w_drv = m.drive_speed_l if side == "left" else m.drive_speed_r
        a["drive"] += w_drv * dt
        a["enc"] += w_enc * dt
        a["torque_meas"] += (m.drive_torque_l if side == "left" else m.drive_torque_r) * dt
        if self.phase in (0, 2):
            if t - self.t_phase >= lim.test_s:
                self.phase += 1
                self.t_phase = t
            T = lim.test_torque
            return (T, 0.0, True) if side == "left" else (0.0, T, True)
        # coast with zero torque until this track stands still: open loop, so that a
        # backwards encoder (what this check looks for) cannot make a speed loop run away
        T_l = T_r = 0.0
        still = max(abs(m.w_l), abs(m.w_r)) * lim.r <= lim.standstill_speed
        if still and t - self.t_phase >= lim.standstill_hold_s:
            self.phase += 1
            self.t_phase = t
            self._theta0 = None
            if self.phase == 4:
                self.stopping = True
        return T_l, T_r, True

    def finish(self) -> None:
        lim = self.lim
        checks: dict[str, Any] = {}
        fixes: list[str] = []
        min_angle = 0.5 * lim.test_torque / max(lim.torque_max, 1e-9)  # rad: did it move?
        for side in ("left", "right"):
            a = self.acc[side]
            own = a["dtheta_l"] if side == "left" else a["dtheta_r"]
            other = a["dtheta_r"] if side == "left" else a["dtheta_l"]
            drive = a["drive"]
            entry: dict[str, Any] = {"encoder_rad": own, "other_encoder_rad": other,
                                     "drive_rad": drive}
            moved_drive = abs(drive) > min_angle
            moved_enc = abs(own) > min_angle
            if not moved_enc and not moved_drive:
                entry["encoder_sign"] = "not checked: the track did not move"
            else:
                # the reference is the drive's own speed where the PLC reports it, else the
                # commanded (positive) torque
                ref = drive if moved_drive else 1.0
                ok = own * ref > 0.0
                entry["encoder_sign"] = "right" if ok else "WRONG"
                if not ok:
                    fixes.append(f'encoder.{side}_direction = "reversed"   # the {side} '
                                 "encoder counts backwards")
            if moved_drive:
                tq_ok = drive > 0.0  # positive torque must turn the sprocket forward
                entry["torque_sign"] = "right" if tq_ok else "WRONG"
                if not tq_ok:
                    fixes.append(f"# the {side} drive turns backwards on a positive torque: "
                                 "invert its motor direction in the drive parameters "
                                 "(docs/commissioning.md)")
                if moved_enc:
                    cpr = lim.counts_per_rev * abs(own) / abs(drive)
                    entry["counts_per_rev_measured"] = round(cpr)
                    if abs(cpr / lim.counts_per_rev - 1.0) > 0.05:
                        entry["counts_per_rev"] = "WRONG"
                        fixes.append(f"robot.counts_per_rev = {round(cpr)}   # measured "
                                     f"against the {side} drive's speed")
                    else:
                        entry["counts_per_rev"] = "right"
            else:
                entry["torque_sign"] = entry["counts_per_rev"] = \
                    "not checked: the PLC reports no drive speed"
            checks[side] = entry
        # gyro: the left track alone turns clockwise (negative), the right counter-clockwise
        gl, gr = self.acc["left"], self.acc["right"]
        turn = 0.05  # rad: less than this and the robot did not turn (tracks lifted)
        if gl["gyro_n"] == 0 and gr["gyro_n"] == 0:
            checks["gyro_sign"] = "not checked: no gyro"
        elif abs(gl["gyro"]) < turn and abs(gr["gyro"]) < turn:
            checks["gyro_sign"] = "not checked: the robot did not turn (tracks lifted?)"
        else:
            votes = []
            if abs(gl["gyro"]) >= turn:
                votes.append(gl["gyro"] < 0.0)
            if abs(gr["gyro"]) >= turn:
                votes.append(gr["gyro"] > 0.0)
            ok = all(votes)
            checks["gyro_sign"] = "right" if ok else "WRONG"
            if not ok:
                fixes.append('encoder.gyro_direction = "reversed"   # the gyro reads '
                             "clockwise as positive")
        checks["gyro_rad"] = {"left_drive": gl["gyro"], "right_drive": gr["gyro"]}
        self.report.update(checks=checks, fixes=fixes,
                           all_right=not fixes and all(
                               checks[s]["encoder_sign"] == "right" for s in ("left", "right")))


class TorqueTest(Task):
    """A torque step on both tracks (meant for lifted tracks): ``test_torque`` for
    ``test_s``, then zero torque while the tracks coast. Per side, least squares on the
    integrated model ``J (w_k - w_0) = int T - mu_w int w - c int sign(w)`` gives the
    inertia J, the viscous loss mu_w and a Coulomb drag c, to compare with robot.J and
    robot.mu_w."""

    name = "torque"

    def __init__(self, lim: CommissionLimits, t: float) -> None:
        super().__init__(lim, t)
        self.samples: list[tuple[float, float, float, float]] = []  # t, T, w_l, w_r
        self.phase = 0

    def step(self, t: float, dt: float, m: Measurements) -> tuple[float, float, bool]:
        lim = self.lim
        if self.stopping:
            return self._stop_step(t, dt, m.w_l, m.w_r)
        el = t - self.t0
        T = lim.test_torque if el < lim.test_s else 0.0
        if len(self.samples) < 200_000:
            self.samples.append((dt, T, m.w_l, m.w_r))
        if el >= 2.0 * lim.test_s or el > lim.timeout_s:
            self.stopping = True
        return T, T, True

    def finish(self) -> None:
        import numpy as np  # analysis after the test, once: not on the per-tick path

        if len(self.samples) < 20:
            self.report.update(error="too few samples")
            return
        s = np.asarray(self.samples)
        dt, T = s[:, 0], s[:, 1]
        out: dict[str, Any] = {}
        for k, side in ((2, "left"), (3, "right")):
            w = s[:, k]
            # integrated form, sample by sample (robust to encoder-speed noise)
            iT = np.cumsum(T * dt)
            iw = np.cumsum(w * dt)
            isg = np.cumsum(np.sign(w) * dt)
            A = np.column_stack([iT, -iw, -isg])
            y = w - w[0]
            coef, *_ = np.linalg.lstsq(A, y, rcond=None)
            a, b, c = coef
            if not a > 0:
                out[side] = {"error": "no response to the torque step"}
                continue
            J = 1.0 / a
            out[side] = {"J": float(J), "mu_w": float(max(b * J, 0.0)),
                         "coulomb": float(max(c * J, 0.0)),
                         "peak_speed": float(np.max(np.abs(w)))}
        good = [v for v in out.values() if "J" in v]
        if good:
            J = sum(v["J"] for v in good) / len(good)
            mu = sum(v["mu_w"] for v in good) / len(good)
            out["suggest"] = [f"robot.J = {J:.4g}   # config {self.lim.J:g}",
                              f"robot.mu_w = {mu:.4g}   # config {self.lim.mu_w:g}"]
        self.report.update(out)


def _finite(args: dict[str, Any], key: str) -> float:
    v = args.get(key, 0.0)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CommissionError(f"{key}: got {v!r}; allowed: a finite number")
    return float(v)


class Commissioning:
    """The commissioning task in progress, if any, and the last report."""

    def __init__(self, lim: CommissionLimits) -> None:
        self.lim = lim
        self.task: Task | None = None
        self.last_report: dict[str, Any] | None = None
        self.meas = Measurements()

    @property
    def active(self) -> bool:
        return self.task is not None

    def begin(self, what: str, t: float, args: dict[str, Any]) -> tuple[Task, str]:
        """Start a task (the caller has put the supervisor in COMMISSIONING)."""
        if what not in TASKS:
            raise CommissionError(f"unknown commissioning task {what!r}; one of "
                                  + ", ".join(TASKS))
        task: Task
        if what == "jog":
            task = Jog(self.lim, t)
            msg = task.command(t, args)
        elif what == "encoders":
            task, msg = EncoderCheck(self.lim, t), (
                f"encoder check: each track with {self.lim.test_torque:g} N m for "
                f"{self.lim.test_s:g} s")
        else:
            task, msg = TorqueTest(self.lim, t), (
                f"torque test: {self.lim.test_torque:g} N m step for {self.lim.test_s:g} s "
                "on both tracks (lift the tracks)")
        self.task = task
        return task, msg

    def step(self, t: float, dt: float) -> tuple[float, float, bool]:
        """One tick of the task: (torque left, torque right, brakes released)."""
        task = self.task
        if task is None:
            return 0.0, 0.0, False
        if not task.stopping and t - task.t0 > self.lim.timeout_s and task.name != "jog":
            task.abort(f"timeout after {self.lim.timeout_s:g} s")
        T_l, T_r, release = task.step(t, dt, self.meas)
        if task.done:
            self.last_report = task.report
            self.task = None
        return T_l, T_r, release

    def cancel(self) -> None:
        """Forget the task at once (the supervisor cut the torque already)."""
        if self.task is not None:
            self.task.abort("cancelled")
            self.last_report = self.task.report
            self.task = None
