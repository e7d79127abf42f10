"""One simulated run and its metrics: the one evaluation used by `tmrctl sim`, campaigns,
tuning, the replay's re-simulation and reports."""

from __future__ import annotations

from typing import Any

from tmrctl.firmware import metrics
from tmrctl.firmware.config import Config
from tmrctl.hil import sim


def run_one(cfg: Config, label: str, record_inputs: bool = False,
            progress: bool = True) -> tuple[sim.SimResult, dict[str, Any]]:
    """Build and run one scenario; returns the result and its metrics (the one evaluation
    used by `tmrctl sim`, campaigns and tuning)."""
    from tmrctl.host.progress import ProgressBar

    sc = sim.build(cfg)
    res = sim.run(sc, ProgressBar(f"sim {label}") if progress else None,
                  record_inputs=record_inputs)
    m = metrics.compute(res.signals, sc.robot.torque_max, sc.robot.r,
                        cfg.observer.hold_speed)
    m.update(diverged=res.diverged, diverged_by=res.info.get("diverged_by"),
             actuator_abuse=metrics.actuator_abuse(m, sc.robot.torque_max),
             sim_s=res.sim_s, wall_s=res.wall_s,
             controller=cfg.controller.type, plant=cfg.sim.plant,
             terrain=res.info["terrain"], sensing=cfg.sim.sensing,
             trajectory=res.info["trajectory"], inner_rate=res.info["inner_rate"],
             seed=cfg.sim.seed)
    return res, m
