"""The closed-loop simulation: the firmware's estimator, observer and chained controller
against a simulated plant and simulated sensors, on a simulated clock.

The inner loop runs at controller.inner_rate; the plant is integrated at sim.plant_rate
(>= 1 kHz) with as many substeps per inner tick as that needs, under a zero-order hold
of the torque command. Everything the run produced is returned as numpy arrays.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tmrctl.firmware import metrics, signals
from tmrctl.firmware.config import Config, section_kwargs
from tmrctl.firmware.control import reference
from tmrctl.firmware.control.robot import RobotParams
from tmrctl.firmware.control.step import ControlStack, StepInput
from tmrctl.hil import terrain as terrain_mod
from tmrctl.hil.plant import Plant, PrescribedSlipPlant, TerrainPlant
from tmrctl.hil.sensors import SimSensors
from tmrctl.hil.slipexpr import SlipFunction, slip_function

SIGNALS = ("t", "x_true", "y_true", "phi_true", "x", "y", "phi", "x_d", "y_d", "phi_d",
           "v_d", "w_d", "e_x", "e_y", "e_phi", "w_l_true", "w_r_true", "w_l",
           "w_r", "w_l_ref", "w_r_ref", "T_l", "T_r", "s_l", "s_r", "s_l_hat", "s_r_hat",
           "v_x_true", "v_y_true", "w_true", "sat", "speed_limited")
"""Signals recorded every inner tick (SI units, rad). The pose by the names of
tmrctl.firmware.signals: ``x, y, phi`` the controller's estimate, ``*_true`` the plant's
true pose (the batch engine fills the same columns by position)."""

DIVERGE_M = 5.0  # m off the reference laterally: stop the run
RUNAWAY_M = 50.0  # m from the reference point at all (lagging far behind is allowed)


class ScenarioError(ValueError):
    """The scenario cannot be built; the message names the problem."""


@dataclass
class SimResult:
    """What a run produced: signals by name, plus facts about the run."""

    signals: dict[str, np.ndarray]
    cfg: Config
    diverged: bool
    sim_s: float
    wall_s: float
    info: dict[str, Any] = field(default_factory=dict)
    path: dict[str, Any] | None = field(default=None, repr=False)
    """metrics.path_tracking of the signals (computed for diverged_by; not twice)."""


@dataclass
class Scenario:
    """Everything one run needs, built and validated from a config."""

    cfg: Config
    robot: RobotParams
    trajectory: reference.Trajectory
    plant: Plant
    stack: ControlStack
    sensors: SimSensors | None
    duration: float
    start: dict[str, Any] = field(default_factory=dict)


def check_slip(cfg: Config, t_end: float
               ) -> tuple[SlipFunction, SlipFunction]:
    """The prescribed slips s_l(t), s_r(t), checked over every time the plant samples in
    [0, t_end] before anything runs; raises ScenarioError naming the key and the t."""
    sim = cfg.sim
    rate = cfg.controller.inner_rate
    dtp = 1.0 / (rate * max(1, math.ceil(sim.plant_rate / rate - 1e-9)))
    out = []
    for key in ("slip_left", "slip_right"):
        try:
            out.append(slip_function(getattr(sim, key), t_end, dtp))
        except ValueError as e:
            raise ScenarioError(f"sim.{key}: {e}") from None
    return out[0], out[1]


def plant_params(cfg: Config, robot: RobotParams | None = None) -> RobotParams:
    """The simulated robot: robot.* (the controller's model, ``robot`` when built
    already) with plant.* overriding it, so that a model mismatch can be set
    (``--set plant.J=0.1``)."""
    p = RobotParams.from_config(cfg.robot) if robot is None else robot
    over = {}
    for k, v in section_kwargs(cfg.plant).items():
        if v == -1.0:
            continue
        if v < 0.0 or (k in ("m", "Iz", "J") and v == 0.0):
            raise ScenarioError(f"plant.{k}: got {v!r}; allowed: -1 (as robot.{k}) or a "
                                "positive number")
        over[k] = float(v)
    return dataclasses.replace(p, **over)


def build(cfg: Config) -> Scenario:
    """Build a scenario; raises ScenarioError naming what is wrong."""
    sim = cfg.sim
    p = RobotParams.from_config(cfg.robot)  # once: the plant and the stack share it
    pp = plant_params(cfg, p)
    tr = cfg.trajectory
    try:
        traj = reference.make(sim.trajectory, tr.speed, tr.circle_radius,
                              tr.line_length, tr.precision)
        if isinstance(traj, reference.SampledTrajectory):  # a file: refused if too fast
            reference.check_feasible(traj, p.r, p.b, p.wheel_speed_max)
    except reference.TrajectoryError as e:
        raise ScenarioError(str(e)) from None
    traj = reference.soft_start(traj, tr.ramp_s if sim.soft_start else 0.0)
    try:
        duration = reference.run_length(traj, sim.duration)
    except reference.TrajectoryError as e:
        raise ScenarioError(f"sim.duration: {e}") from None
    try:
        ter = terrain_mod.load(sim.terrain)
    except terrain_mod.TerrainError as e:
        raise ScenarioError(str(e)) from None
    x0, y0, phi0 = traj.sample(0.0)[:3]
    dx, dy, dphi = sim.initial_offset
    c, s = math.cos(phi0), math.sin(phi0)
    x0, y0, phi0 = x0 + c * dx - s * dy, y0 + s * dx + c * dy, phi0 + dphi
    kappa = None
    if sim.plant == "prescribed":
        fl, fr = check_slip(cfg, duration)
        plant: Plant = PrescribedSlipPlant(pp, ter, fl, fr, x0, y0, phi0)
        kappa = cfg.observer.kappa_prescribed
    else:
        plant = TerrainPlant(pp, ter, sim.sigma, x0, y0, phi0)
        plant.brake_torque = sim.brake_torque
    stack = ControlStack(cfg, x0, y0, phi0, traj, kappa, robot=p)
    sensors = None
    if sim.sensing == "rtk":
        sensors = SimSensors(cfg.sensors, p.counts_per_rev, sim.seed)
    stand(stack, cfg, x0, y0, phi0)
    return Scenario(cfg, p, traj, plant, stack, sensors, duration,
                    {"x0": x0, "y0": y0, "phi0": phi0, "kappa": stack.ctrl.observer.kappa
                     if stack.ctrl.observer is not None else None})


class _Standing:
    """A robot at rest at a pose: what the simulated sensors read of a plant."""

    def __init__(self, x: float, y: float, phi: float) -> None:
        self.x, self.y, self.phi = x, y, phi
        self.theta_l = self.theta_r = self.v_x = self.v_y = self.w = 0.0


def stand(stack: ControlStack, cfg: Config, x0: float, y0: float, phi0: float) -> None:
    """With ``sim.sensing = rtk``, the robot standing ARMED at (x0, y0, phi0) for
    ``sim.standstill_s`` before the run's t = 0: the stack's estimator is fed the standing
    robot's sensors (negative times; a noise stream of its own, so the run's is the same
    with or without it). A real robot stands with RTK before every start, and the
    estimator learns the gyro bias there (docs/model.md section 9). Deterministic from the
    config and the pose, so a re-run of the log repeats it. Ideal sensing: nothing."""
    sim = cfg.sim
    if sim.sensing != "rtk":
        return
    inner_rate = cfg.controller.inner_rate
    dt = 1.0 / inner_rate
    n = int(round(sim.standstill_s * inner_rate))
    if n <= 0:
        return
    sens = SimSensors(cfg.sensors, stack.p.counts_per_rev, sim.seed)
    sens.rng.seed(f"{sim.seed}/standstill")
    sens.next_fix = -n * dt
    robot = _Standing(x0, y0, phi0)
    inp = StepInput()
    inp.dt = dt
    for k in range(-n, 0):
        t = k * dt
        inp.t = t
        inp.theta_l, inp.theta_r = sens.encoder_angles(robot)
        inp.gyro = sens.gyro(robot)
        fix = sens.gnss(t, robot)
        inp.fix = fix is not None
        if fix is not None:
            inp.fix_t = t
            _, _, inp.fix_e, inp.fix_n, inp.fix_ve, inp.fix_vn, inp.fix_heading = fix
        stack.estimate(inp)


def run(sc: Scenario, progress: Callable[[float], None] | None = None,
        record_inputs: bool = False) -> SimResult:
    """Run the scenario to its end (or divergence) on the object path (the firmware's
    ControlStack itself); returns every recorded signal, and, with record_inputs, every
    tick's ControlStack input (info["inputs"], columns: see :func:`input_columns`)."""
    cfg = sc.cfg
    inner_rate = cfg.controller.inner_rate
    dt = 1.0 / inner_rate
    nsub = max(1, math.ceil(cfg.sim.plant_rate / inner_rate - 1e-9))
    dtp = dt / nsub
    plant, stack, sens = sc.plant, sc.stack, sc.sensors
    ctrl, est = stack.ctrl, stack.est
    traj = sc.trajectory
    n = int(round(sc.duration * inner_rate))
    rec: list[list[float]] = [[] for _ in SIGNALS]
    (a_t, a_xt, a_yt, a_pt, a_x, a_y, a_phi, a_xd, a_yd, a_pd, a_vd, a_wd, a_ex, a_ey,
     a_ep, a_wlt, a_wrt, a_wl, a_wr, a_wlr, a_wrr, a_Tl, a_Tr, a_sl, a_sr, a_slh, a_srh,
     a_vx, a_vy, a_w, a_sat, a_lim) = (r.append for r in rec)
    inp = StepInput()
    inp.dt = dt
    inp.ideal = sens is None
    inputs: list[dict[str, Any]] | None = [] if record_inputs else None
    diverged = False
    nan_at: float | None = None
    wall0 = time.perf_counter()
    step = plant.step
    every = max(1, n // 100)
    for k in range(n):
        t = k * dt
        inp.t = t
        if sens is None:  # ideal sensing: the controller gets the true state
            inp.x, inp.y, inp.phi = plant.x, plant.y, plant.phi
            inp.w_l, inp.w_r, inp.v_x, inp.w = plant.w_l, plant.w_r, plant.v_x, plant.w
        else:
            inp.theta_l, inp.theta_r = sens.encoder_angles(plant)
            inp.gyro = sens.gyro(plant)
            fix = sens.gnss(t, plant)
            inp.fix = fix is not None
            if fix is not None:  # the firmware knows when a fix arrived, not when measured
                inp.fix_t = t
                _, _, inp.fix_e, inp.fix_n, inp.fix_ve, inp.fix_vn, inp.fix_heading = fix
        if inputs is not None:
            inputs.append(inp.as_dict())
        out = stack.step(inp)
        T_l, T_r = out.T_l, out.T_r
        xd, yd, pd, vd, wd = traj.sample(t)[:5]
        a_t(t)
        a_xt(plant.x)
        a_yt(plant.y)
        a_pt(plant.phi)
        a_x(out.est_x)
        a_y(out.est_y)
        a_phi(out.est_phi)
        a_xd(xd)
        a_yd(yd)
        a_pd(pd)
        a_vd(vd)
        a_wd(wd)
        a_ex(out.e_x)
        a_ey(out.e_y)
        a_ep(out.e_phi)
        a_wlt(plant.w_l)
        a_wrt(plant.w_r)
        a_wl(out.w_l)
        a_wr(out.w_r)
        a_wlr(out.w_l_ref)
        a_wrr(out.w_r_ref)
        a_Tl(T_l)
        a_Tr(T_r)
        a_sl(plant.s_l)
        a_sr(plant.s_r)
        a_slh(out.s_l_hat)
        a_srh(out.s_r_hat)
        a_vx(plant.v_x)
        a_vy(plant.v_y)
        a_w(plant.w)
        a_sat(1.0 if out.saturated else 0.0)
        a_lim(1.0 if out.speed_limited else 0.0)
        for _ in range(nsub):
            step(dtp, T_l, T_r)
        if out.nan:  # the step's guard zeroed it: on the robot a SAFE_STOP; here the end
            nan_at = t
            break
        ex, ey = plant.x - xd, plant.y - yd
        lat = math.cos(pd) * ey - math.sin(pd) * ex  # lateral to the reference heading
        if not (abs(lat) < DIVERGE_M and ex * ex + ey * ey < RUNAWAY_M * RUNAWAY_M):
            diverged = True  # also catches NaN
            break
        if progress is not None and k % every == 0:
            progress(k / n)
    wall = time.perf_counter() - wall0
    if progress is not None:
        progress(1.0)
    sig = {name: np.asarray(r, dtype=float) for name, r in zip(SIGNALS, rec, strict=True)}
    path = path_tracking(sig)
    why = why_diverged(path, diverged, nan_at)
    diverged = why is not None
    sim_s = len(sig["t"]) * dt
    info: dict[str, Any] = {**sc.start, "terrain": sc.plant.terrain.name, "trajectory": traj.name,
            "inner_rate": inner_rate, "plant_rate": inner_rate * nsub,
            "outer_rate": inner_rate / ctrl.outer_every,
            "torque_max": sc.robot.torque_max, "diverged_by": why, "engine": "object"}
    if sens is not None:
        info.update(gnss_fixes=est.fixes, gnss_rejected=est.rejected,
                    gyro_bias_est=est.gyro_bias, speed_scale=est.speed_scale)
    if inputs is not None:
        info["inputs"] = input_columns(inputs)
    return SimResult(sig, cfg, diverged, sim_s, wall, info, path)


def path_tracking(sig: dict[str, np.ndarray]) -> dict[str, Any]:
    """metrics.path_tracking of a run's signals, on the path metrics.compute judges
    (signals.actual_path: a simulation's true pose)."""
    x, y = signals.actual_path(sig)
    return metrics.path_tracking(sig["t"], x, y, sig["x_d"], sig["y_d"], sig["phi_d"])


def why_diverged(path: dict[str, Any], left: bool, nan_at: float | None) -> str | None:
    """Why a run counts as diverged (None: it did not): the step's NaN guard ended it at
    ``nan_at``, the metrics' judgement of the path (``path``: path_tracking's result), or
    the loop's stop (``left``)."""
    why = path["diverged_by"]
    if nan_at is not None:
        why = f"a NaN in the control step at t={nan_at:.3f} s (estimate or torque)"
    if left and why is None:
        why = f"left the path by more than {DIVERGE_M:g} m (or a non-finite state)"
    return why


def result_metrics(res: SimResult) -> dict[str, Any]:
    """Every metric of `tmrctl sim` for a run's result, whichever engine ran it (the one
    evaluation of tmrctl.host.analysis.evaluate.run_one and the campaigns)."""
    cfg, info = res.cfg, res.info
    tmax = info["torque_max"]
    m = metrics.compute(res.signals, tmax, cfg.robot.r, cfg.observer.hold_speed,
                        res.path)
    m.update(diverged=res.diverged, diverged_by=info["diverged_by"],
             actuator_abuse=metrics.actuator_abuse(m, tmax), sim_s=res.sim_s,
             wall_s=res.wall_s, controller=cfg.controller.type,
             plant=cfg.sim.plant, terrain=info["terrain"],
             sensing=cfg.sim.sensing, trajectory=info["trajectory"],
             inner_rate=info["inner_rate"], seed=cfg.sim.seed)
    return m


def input_columns(rows: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """Recorded step inputs (``StepInput.as_dict`` per tick) as columns, one list per
    field of ``StepInput.FIELDS``: the form both engines return and the log writer takes."""
    return {f: [d[f] for d in rows] for f in StepInput.FIELDS}


def input_rows(cols: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """The columns of :func:`input_columns` back as one ``StepInput.as_dict`` per tick."""
    names = list(cols)
    return [dict(zip(names, row, strict=True)) for row in zip(*cols.values(), strict=True)]
