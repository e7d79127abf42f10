"""Tune the PID baseline's outer gains (controller.kp, controller.ki) with a small search.

A fair baseline gets the same effort as the SMC's gains did: a few dozen closed-loop
evaluations. Optuna's TPE sampler (seeded) searches kp in [5, 60] rad/s per m and ki in
[0.5, 80] (both log-uniform); each trial scores the mean steady-state RMS error over four
scenarios (figure-8 on lawn with RTK, seeds 1 and 2; the 0.5 m circle with ideal sensing,
15 s; the figure-8 on mud with RTK), plus 5 cm per percent of ticks at the torque limit
above 1 % and 0.1 m per N m of torque RMS above 10 Hz (0.2 cm for the SMC's 0.02 N m), so
that a gain which tracks by hammering the drives does not win. Prints every trial and the
best gains; docs/model.md section 16 records the result.

Usage: python benchmarks/tune_pid.py [--trials N] [--seed S]
"""

from __future__ import annotations

import argparse
import math

import optuna

from tmrctl.firmware import config, metrics
from tmrctl.hil import sim

SCENARIOS = (
    ("sim.sensing=rtk", "sim.seed=1"),
    ("sim.sensing=rtk", "sim.seed=2"),
    ("sim.trajectory=circle", "trajectory.circle_radius=0.5", "sim.duration=15"),
    ("sim.sensing=rtk", "sim.terrain=mud"),
)


def score(kp: float, ki: float) -> tuple[float, list[float]]:
    """The trial's objective and its per-scenario ss_rms (m)."""
    total, rms = 0.0, []
    for sets in SCENARIOS:
        cfg = config.load(overrides=["controller.type=pid", f"controller.kp={kp}",
                                     f"controller.ki={ki}", *sets])
        sc = sim.build(cfg)
        res = sim.run(sc)
        m = metrics.compute(res.signals, sc.robot.torque_max)
        ss = m["ss_rms"] if m["ss_rms"] is not None and not res.diverged else 1.0
        rms.append(ss)
        pen = 0.05 * max(0.0, 100.0 * (m["sat_frac"] or 0.0) - 1.0)
        pen += 0.1 * (m["torque_hp_rms"] or 0.0)
        total += ss + pen
    return total / len(SCENARIOS), rms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=24)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    def objective(trial: optuna.Trial) -> float:
        kp = trial.suggest_float("kp", 5.0, 60.0, log=True)
        ki = trial.suggest_float("ki", 0.5, 80.0, log=True)
        val, rms = score(kp, ki)
        print(f"trial {trial.number:2d}: kp {kp:6.2f} ki {ki:6.2f} -> {val:.5f} "
              f"(ss_rms cm: {', '.join(f'{100 * r:.2f}' for r in rms)})", flush=True)
        return val

    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=a.seed))
    study.enqueue_trial({"kp": 15.0, "ki": 1.0})  # the paper's gains, for reference
    study.optimize(objective, n_trials=a.trials)
    b = study.best_params
    print(f"best: kp {b['kp']:.1f} ki {b['ki']:.1f} objective {study.best_value:.5f}"
          f" ({math.fsum(1 for _ in study.trials)} trials)")


if __name__ == "__main__":
    main()
