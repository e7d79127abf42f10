"""Re-run a recorded log through the firmware's control step, offline.

``rerun``: feeds every recorded ``/input`` (tmrctl.StepInput: everything one
``ControlStack.step`` read) through a fresh ``ControlStack`` built from the log's own
config, initial pose and trajectory, and compares the recomputed torque commands with the
recorded ones (``/tick`` T_l, T_r at the same log time). The step is deterministic, so
with no ``--set`` they must match to ``TOLERANCE``; with ``--set`` the difference is the
open-loop effect of the change (the robot's response is not re-simulated).

``resim``: closes the loop instead. The simulator is run with the recorded conditions
(the log's ``config.sim``: terrain, trajectory, initial offset, sensing, seed, duration)
and the changed config, and its metrics are compared with the recorded run's.

The re-run always starts at the log's first tick (the firmware's state depends on the
whole history) and stops at the window's end; only ticks inside the window are compared.
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware import config as fw_config
from tmrctl.firmware import metrics as fw_metrics
from tmrctl.firmware.config import Config
from tmrctl.firmware.control import reference
from tmrctl.firmware.control.step import RUN, ZERO_TORQUE, ControlStack, StepInput
from tmrctl.host.log import scan as logscan
from tmrctl.host.log.load import TICK_TOPIC, LogRun

TOLERANCE = 1e-9  # N m: recomputed vs recorded torque with no --set
INPUT_TOPIC = "/input"
INPUT_SCHEMA = "tmrctl.StepInput"
BUILTIN_TRAJECTORIES = ("figure8", "circle", "line")


class RerunError(Exception):
    """The log cannot be re-run; the message names what is missing or wrong."""


@dataclass
class RerunResult:
    """The outcome of one re-run."""

    overrides: list[str]
    steps: int = 0  # control steps computed
    compared: int = 0  # ticks compared (inside the window)
    unmatched: int = 0  # inputs without their recorded tick, or ticks without input
    max_abs: tuple[float, float] = (0.0, 0.0)  # N m, left / right
    rms: tuple[float, float] = (0.0, 0.0)
    first_mismatch: dict[str, Any] | None = None
    wall_s: float = 0.0
    t: np.ndarray = field(default_factory=lambda: np.empty(0))
    recorded: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
    recomputed: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
    notes: list[str] = field(default_factory=list)

    @property
    def matches(self) -> bool:
        """Every compared command within TOLERANCE, and nothing unmatched."""
        return (self.compared > 0 and self.unmatched == 0
                and max(self.max_abs) <= TOLERANCE and self.first_mismatch is None)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able facts (no arrays)."""
        return {"overrides": self.overrides, "steps": self.steps, "compared": self.compared,
                "unmatched": self.unmatched, "max_abs_T_l": self.max_abs[0],
                "max_abs_T_r": self.max_abs[1], "rms_T_l": self.rms[0],
                "rms_T_r": self.rms[1], "tolerance": TOLERANCE, "matches": self.matches,
                "first_mismatch": self.first_mismatch, "wall_s": self.wall_s,
                "notes": self.notes}

    def actuation(self, torque_max: float) -> tuple[dict[str, Any], dict[str, Any]]:
        """Actuation metrics (tmrctl.firmware.metrics.actuation) of the recorded and the
        recomputed commands over the compared ticks; saturation from |T| at the limit
        for both, so the two columns are comparable."""
        rec = fw_metrics.actuation(self.t, list(self.recorded), torque_max)
        new = fw_metrics.actuation(self.t, list(self.recomputed), torque_max)
        return rec, new


def _trajectory(cfg: Config, log_dir: Path) -> reference.Trajectory:
    name = cfg.sim.trajectory
    tr = cfg.trajectory
    if name not in BUILTIN_TRAJECTORIES and not Path(name).exists():
        beside = log_dir / Path(name).name
        if beside.exists():
            name = str(beside)
        else:
            raise RerunError(f"the log's trajectory file {name!r} is not found (nor "
                             f"{beside}); the re-run needs the same reference path")
    try:
        traj = reference.make(name, tr.speed, tr.circle_radius, tr.line_length)
    except reference.TrajectoryError as e:
        raise RerunError(f"trajectory: {e}") from None
    return reference.soft_start(traj, tr.ramp_s if cfg.sim.soft_start else 0.0)


def _config(run: LogRun, overrides: list[str]) -> Config:
    """The log's recorded config with ``overrides`` applied. Raises RerunError."""
    if not run.config_base():
        raise RerunError(f"{run.path}: the log records no config (metadata config.<section>)")
    try:
        return run.config(overrides)
    except fw_config.ConfigError as e:
        raise RerunError("config: " + "; ".join(e.problems)) from None


def _window_ns(run: LogRun) -> tuple[int, int, int | None]:
    """(first log time, window start, window end or None), nanoseconds."""
    t0_ns = round(run.t0 * 1e9)
    start, end = run.window
    lo = t0_ns + round(start * 1e9) if start is not None else -1
    hi = t0_ns + round(end * 1e9) if end is not None else None
    return t0_ns, lo, hi


def build_stack(run: LogRun, overrides: Iterable[str] = ()
                ) -> tuple[ControlStack, Config]:
    """A fresh ControlStack set up as the recorded one was (its config with ``overrides``,
    initial pose, trajectory, observer bandwidth). Raises RerunError."""
    overrides = list(overrides)
    cfg = _config(run, overrides)
    rec = run.metadata.get("run", {})
    missing = [k for k in ("x0", "y0", "phi0") if not isinstance(rec.get(k), int | float)]
    if missing:
        raise RerunError(f"{run.path}: the log records no initial pose ({', '.join(missing)} "
                         "missing from its 'run' metadata)")
    kappa = rec.get("kappa")
    if any(o.strip().startswith("observer.kappa") for o in overrides) or \
            not isinstance(kappa, int | float):
        # derived as the simulator does: the prescribed-slip plant uses kappa_prescribed
        kappa = cfg.observer.kappa_prescribed if cfg.sim.plant == "prescribed" \
            else None
    traj = _trajectory(cfg, run.path.parent)
    x0, y0, phi0 = float(rec["x0"]), float(rec["y0"]), float(rec["phi0"])
    stack = ControlStack(cfg, x0, y0, phi0, trajectory=traj, kappa=kappa)
    from tmrctl.hil import sim

    sim.stand(stack, cfg, x0, y0, phi0)  # as sim.build: the robot stood before t = 0
    return stack, cfg


def rerun(run: LogRun, overrides: Iterable[str] = ()) -> RerunResult:
    """Recompute the torque commands of ``run``'s log from its recorded inputs (see the
    module doc). ``run`` gives the log, its metadata and the window."""
    overrides = list(overrides)
    if run.scan.schemas.get(INPUT_TOPIC) != INPUT_SCHEMA:
        raise RerunError(f"{run.path}: no {INPUT_TOPIC} ({INPUT_SCHEMA}) messages: the log "
                         "does not record the firmware's step inputs, so it cannot be re-run "
                         "(tmrctl sim records them)")
    if not _is_sim_log(run):
        return _rerun_service(run, overrides)
    stack, _ = build_stack(run, overrides)
    t0_ns, lo, hi = _window_ns(run)
    res = RerunResult(overrides)
    inp = StepInput()
    step = stack.step
    pending_tick: dict[int, tuple[Any, Any]] = {}
    pending_cmd: dict[int, tuple[float, float]] = {}
    ts, rl, rr, nl, nr = (array("d") for _ in range(5))
    first = None
    wall0 = time.perf_counter()
    steps = 0

    def compare(t_ns: int, rec: tuple[Any, Any], new: tuple[float, float]) -> None:
        nonlocal first
        if t_ns < lo:
            return
        a, b = _f(rec[0]), _f(rec[1])
        ts.append((t_ns - t0_ns) / 1e9)
        rl.append(a)
        rr.append(b)
        nl.append(new[0])
        nr.append(new[1])
        if first is None and not (_same(a, new[0]) and _same(b, new[1])):
            if not overrides:
                first = {"t": (t_ns - t0_ns) / 1e9, "recorded": [a, b],
                         "recomputed": list(new)}

    try:
        for topic, _schema, t_ns, msg in logscan.scan(run.paths, (TICK_TOPIC, INPUT_TOPIC),
                                                       None, hi):
            if not isinstance(msg, dict):
                continue
            if topic == INPUT_TOPIC:
                try:
                    inp.load(msg)
                except KeyError as e:
                    raise RerunError(f"{run.path}: {INPUT_TOPIC} at t={t_ns / 1e9:.3f} s "
                                     f"lacks field {e}") from None
                out = step(inp)
                new = (out.T_l, out.T_r)
                steps += 1
                rec = pending_tick.pop(t_ns, None)
                if rec is None:
                    pending_cmd[t_ns] = new
                else:
                    compare(t_ns, rec, new)
            else:
                rec = (msg.get("T_l"), msg.get("T_r"))
                new = pending_cmd.pop(t_ns, None)
                if new is None:
                    pending_tick[t_ns] = rec
                else:
                    compare(t_ns, rec, new)
    except (TypeError, ValueError, ZeroDivisionError) as e:
        raise RerunError(f"{run.path}: a recorded input cannot be stepped: {e}") from None
    res.wall_s = time.perf_counter() - wall0
    res.steps = steps
    if run.truncated:  # the cut may fall between the last tick and its input
        last = max([*pending_tick, *pending_cmd], default=None)
        if last is not None and (pending_tick.pop(last, None) is not None
                                 or pending_cmd.pop(last, None) is not None):
            res.notes.append("the last tick before the cut lost its partner message; "
                             "not compared")
    res.unmatched = sum(1 for t in pending_tick if t >= lo) + sum(1 for t in pending_cmd
                                                                    if t >= lo)
    _fill(res, ts, rl, rr, nl, nr)
    res.first_mismatch = first
    if run.truncated:
        res.notes.append("the log is cut off: re-run up to its last complete chunk")
    if res.unmatched:
        res.notes.append(f"{res.unmatched} inputs or ticks had no partner at the same log "
                         "time (lost telemetry?)")
    return res


def _fill(res: RerunResult, ts: array, rl: array, rr: array, nl: array, nr: array) -> None:
    """The compared series and their differences (NaN on both sides counts as equal)."""
    res.t = np.frombuffer(ts, dtype=float).copy() if len(ts) else np.empty(0)
    res.recorded = (np.asarray(rl, dtype=float), np.asarray(rr, dtype=float))
    res.recomputed = (np.asarray(nl, dtype=float), np.asarray(nr, dtype=float))
    res.compared = len(ts)
    if res.compared:
        dl = np.abs(res.recomputed[0] - res.recorded[0])
        dr = np.abs(res.recomputed[1] - res.recorded[1])
        dl[~np.isfinite(res.recomputed[0]) & ~np.isfinite(res.recorded[0])] = 0.0
        dr[~np.isfinite(res.recomputed[1]) & ~np.isfinite(res.recorded[1])] = 0.0
        res.max_abs = (float(np.max(np.nan_to_num(dl, nan=math.inf))),
                       float(np.max(np.nan_to_num(dr, nan=math.inf))))
        res.rms = (float(np.sqrt(np.mean(np.nan_to_num(dl, nan=0.0) ** 2))),
                   float(np.sqrt(np.mean(np.nan_to_num(dr, nan=0.0) ** 2))))


def _is_sim_log(run: LogRun) -> bool:
    """A simulator log records its initial pose; a robot (service) log does not."""
    return "x0" in run.metadata.get("run", {})


def _rerun_service(run: LogRun, overrides: list[str]) -> RerunResult:
    """Re-run a log of the robot service: its estimator starts unknown at the origin, a
    controller is attached at each recorded "start" (with the heading the service set),
    and the controller's own torques (before the supervisor) are compared."""
    cfg = _config(run, overrides)
    names = [msg.get("reason", "") for topic, _s, _t, msg in
             logscan.scan(run.paths, ("/events",), None, None)
             if isinstance(msg, dict) and msg.get("kind") == "start"]
    stack = ControlStack(cfg, 0.0, 0.0, 0.0, pose_known=False)
    t0_ns, lo, hi = _window_ns(run)
    res = RerunResult(overrides)
    inp = StepInput()
    ts, rl, rr, nl, nr = (array("d") for _ in range(5))
    first = None
    wall0 = time.perf_counter()
    tr = cfg.trajectory
    # the service's soft start (logs from before it recorded no ramp: a step start)
    ramp_s = tr.ramp_s if "ramp_s" in run.section("trajectory") else 0.0
    for _topic, _schema, t_ns, msg in logscan.scan(run.paths, (INPUT_TOPIC,), None, hi):
        if not isinstance(msg, dict) or "running" not in msg:
            raise RerunError(f"{run.path}: {INPUT_TOPIC} records lack the service's "
                             "controller fields; cannot re-run")
        inp.load(msg)
        inp.start = None
        inp.heading0 = math.nan
        if msg["start"]:
            if not names:
                raise RerunError(f"{run.path}: a start at t={inp.t:.3f} s has no 'start' "
                                 "event naming its trajectory")
            name = names.pop(0)
            if name.startswith("approach:"):
                raise RerunError(f"the run at t={inp.t:.3f} s is an approach (start "
                                 "--approach): its path was planned from the robot's pose "
                                 "and is not in the log, so it cannot be re-run")
            try:
                traj = reference.make(name, tr.speed, tr.circle_radius,
                                      tr.line_length)
            except reference.TrajectoryError as e:
                raise RerunError(f"trajectory: {e}") from None
            inp.start = reference.soft_start(traj, ramp_s)
            h0 = msg.get("heading0")
            if isinstance(h0, float):  # the heading the service set (NaN: it kept its own)
                inp.heading0 = h0
        # the recorded run flag stands for the supervisor's mode (a controller that stopped
        # running is never stepped again before the next start: detaching it at once is
        # the same); the controller's own torques (before the supervisor's scale) compared
        inp.mode = RUN if msg["running"] else ZERO_TORQUE
        out = stack.step(inp)
        if not msg["running"]:
            continue
        new = (out.T_ctl_l, out.T_ctl_r)
        res.steps += 1
        if t_ns < lo:
            continue
        a, b = _f(msg.get("T_ctl_l")), _f(msg.get("T_ctl_r"))
        ts.append((t_ns - t0_ns) / 1e9)
        rl.append(a)
        rr.append(b)
        nl.append(new[0])
        nr.append(new[1])
        if first is None and not overrides and not (_same(a, new[0]) and _same(b, new[1])):
            first = {"t": (t_ns - t0_ns) / 1e9, "recorded": [a, b], "recomputed": list(new)}
    res.wall_s = time.perf_counter() - wall0
    _fill(res, ts, rl, rr, nl, nr)
    res.first_mismatch = first
    res.notes.append("robot log: the controller's torques before the supervisor compared")
    return res


def _f(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _same(a: float, b: float) -> bool:
    if a == b:
        return True
    if math.isnan(a) and math.isnan(b):
        return True
    return abs(a - b) <= TOLERANCE


# ---------------------------------------------------------------------- resim


def window_signals(sig: dict[str, np.ndarray], start: float | None, end: float | None
                   ) -> dict[str, np.ndarray]:
    """The samples with start <= t < end."""
    t = sig["t"]
    m = np.ones(len(t), dtype=bool)
    if start is not None:
        m &= t >= start
    if end is not None:
        m &= t < end
    return {k: v[m] for k, v in sig.items()}


def resim(run: LogRun, overrides: Iterable[str] = ()) -> tuple[dict[str, Any], Any, list[str]]:
    """Re-simulate the recorded conditions with ``overrides``; returns (metrics of the
    window, the SimResult, notes). Raises RerunError."""
    from tmrctl.hil import sim

    overrides = list(overrides)
    notes: list[str] = []
    try:
        cfg = run.config(overrides)
    except fw_config.ConfigError as e:
        raise RerunError("config: " + "; ".join(e.problems)) from None
    if not run.section("sim"):
        notes.append("the log records no simulator conditions (config.sim): re-simulated "
                     f"on the defaults (terrain {cfg.sim.terrain}, trajectory "
                     f"{cfg.sim.trajectory})")
    elif not run.has_true_pose:
        notes.append("robot log: the real ground is not known; re-simulated on terrain "
                     f"{cfg.sim.terrain!r} from its config")
    changes: dict[str, Any] = {}
    runs = run.runs()
    named = [r["trajectory"] for r in runs if r["trajectory"]
             and not r["trajectory"].startswith("approach:")]
    if named and not any(o.strip().startswith("sim.trajectory") for o in overrides):
        # a robot log: the trajectory is the one the operator started, not sim.trajectory
        if named[0] != cfg.sim.trajectory:
            notes.append(f"re-simulated {named[0]}, the trajectory the log's run drove "
                         f"(its config's sim.trajectory is {cfg.sim.trajectory})")
        changes["sim.trajectory"] = named[0]
    if len(runs) > 1:
        notes.append(f"the log holds {len(runs)} runs: re-simulated the first")
    if (not run.is_simulation and "ramp_s" in run.section("trajectory")
            and not any(o.strip().startswith("sim.soft_start") for o in overrides)):
        changes["sim.soft_start"] = True  # the service always starts with the ramp
    if (not run.is_simulation and not run.has_true_pose
            and not any(o.strip().startswith("sim.sensing") for o in overrides)):
        # a robot's metrics come from its estimate on real sensors: re-simulate those
        changes["sim.sensing"] = "rtk"
        notes.append("robot log: re-simulated with RTK GNSS + gyro sensing (sim.sensing "
                     "= rtk), as on the robot")
    traj = changes.get("sim.trajectory", cfg.sim.trajectory)
    if traj not in BUILTIN_TRAJECTORIES and not Path(traj).exists():
        changes["sim.trajectory"] = str(_find_beside(traj, run.path.parent))
    start, end = run.window
    if end is not None:
        changes["sim.duration"] = min(cfg.sim.duration or math.inf, max(end, 0.01))
    try:
        cfg = fw_config.replace(cfg, changes, "the recorded run")
    except fw_config.ConfigError as e:
        raise RerunError("config: " + "; ".join(e.problems)) from None
    try:
        sc = sim.build(cfg)
    except sim.ScenarioError as e:
        raise RerunError(f"scenario: {e}") from None
    res = sim.run(sc)
    sig = window_signals(res.signals, start, end)
    m = fw_metrics.compute(sig, sc.robot.torque_max, sc.robot.r, cfg.observer.hold_speed)
    m.update(diverged=res.diverged, wall_s=res.wall_s, sim_s=res.sim_s)
    return m, res, notes


def _find_beside(name: str, log_dir: Path) -> Path:
    beside = log_dir / Path(name).name
    if beside.exists():
        return beside
    raise RerunError(f"the log's trajectory file {name!r} is not found (nor {beside})")
