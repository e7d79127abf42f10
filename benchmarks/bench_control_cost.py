"""Controller cost per tick with the estimator (issue 13: no more than 1.5 x the old one).

One figure-8 lap on lawn with RTK sensing is simulated once and every tick's inputs
recorded; the same inputs are then fed, tick by tick, to two ``ControlStack`` copies
(estimator + slip observer + upper law + both lower loops) that differ only in the
estimator: the EKF of ``firmware/control/estimator.py`` and, as the baseline measured in the same
run, the fixed-gain estimator of commit 0d9f9c0 (loaded from git into a temporary module,
not part of the package). Prints the mean and median cost per tick (whole lap, so the
fix ticks' fusion is included) and the mean cost of the fix ticks alone, and the ratio.

Usage: python benchmarks/bench_control_cost.py [--repeat N]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tmrctl.firmware import config
from tmrctl.firmware.control.step import ControlStack, StepInput
from tmrctl.hil import sim

BASELINE_COMMIT = "0d9f9c0"
TARGET_RATIO = 1.5


def old_estimator_module() -> Any:
    """The estimator of BASELINE_COMMIT, imported from a temporary file."""
    root = Path(__file__).resolve().parent.parent
    src = subprocess.run(["git", "show", f"{BASELINE_COMMIT}:firmware/estimator.py"],
                         cwd=root, capture_output=True, text=True, check=True).stdout
    d = Path(tempfile.mkdtemp(prefix="tmrctl-bench-"))
    f = d / "old_estimator.py"
    # the modules it imports have moved since (issue 14); the old name is spelt in
    # parts so that an import rewriter does not rewrite it too
    old_robot = ".".join(("tmrctl", "firmware", "robot"))
    f.write_text(src.replace(old_robot, "tmrctl.firmware.control.robot"))
    spec = importlib.util.spec_from_file_location("old_estimator", f)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    base = mod.PoseEstimator

    class PoseEstimator(base):  # type: ignore[misc, valid-type]
        """The old estimator under today's call: a fix's own error (std, from 72f865f on)
        and the drives' torques (the slip model's force, issue 13) did not exist then and
        are dropped."""

        __slots__ = ()

        def propagate(self, t: float, dt: float, w_l: float, w_r: float,
                      gyro: float | None = None, T_l: float = 0.0, T_r: float = 0.0) -> None:
            base.propagate(self, t, dt, w_l, w_r, gyro)

        def correct_gnss(self, *args: Any, std: float = 0.0, **kw: Any) -> bool:
            return base.correct_gnss(self, *args, **kw)

    mod.PoseEstimator = PoseEstimator
    return mod


def make_stack(cfg: config.Config, sc: sim.Scenario, old: Any | None) -> ControlStack:
    st = sc.start
    stack = ControlStack(cfg, st["x0"], st["y0"], st["phi0"], sc.trajectory)
    if old is not None:  # the old estimator with its defaults of that commit
        p, e = stack.p, cfg.estimator
        est = old.PoseEstimator(p.r, p.b, p.L, cfg.sensors.gyro, 0.5, 0.25, 0.05, 0.15,
                                0.02, e.gnss_latency, e.min_course_speed,
                                history_s=e.gnss_latency + 2.0 / cfg.sensors.gnss_rate,
                                rate=cfg.controller.inner_rate)
        est.reset(st["x0"], st["y0"], st["phi0"])
        stack.est = est
    return stack


def cost(cfg: config.Config, sc: sim.Scenario, inputs: list[dict[str, Any]],
         old: Any | None) -> tuple[float, float, float]:
    """(mean, median, mean over fix ticks) cost per tick, microseconds."""
    stack = make_stack(cfg, sc, old)
    ins = [StepInput().load(d) for d in inputs]
    clock = time.perf_counter_ns
    step = stack.step
    ts = []
    for i in ins:
        t0 = clock()
        step(i)
        ts.append(clock() - t0)
    fix = [t for t, i in zip(ts, ins, strict=True) if i.fix]
    return (sum(ts) / len(ts) / 1e3, statistics.median(ts) / 1e3,
            sum(fix) / max(1, len(fix)) / 1e3)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    cfg = config.load(overrides=["sim.sensing=rtk"])
    sc = sim.build(cfg)
    inputs = sim.input_rows(sim.run(sc, record_inputs=True).info["inputs"])
    old = old_estimator_module()
    rows = {"EKF (firmware/control/estimator.py)": [], f"fixed gains ({BASELINE_COMMIT})": []}
    for _ in range(a.repeat):  # interleaved, so that the machine's load hits both alike
        rows["EKF (firmware/control/estimator.py)"].append(cost(cfg, sc, inputs, None))
        rows[f"fixed gains ({BASELINE_COMMIT})"].append(cost(cfg, sc, inputs, old))
    print(f"control step per tick, {len(inputs)} ticks of a figure-8 lap, lawn RTK, "
          f"best of {a.repeat} (us):")
    best = {}
    for name, rs in rows.items():
        mean, med, fix = min(r[0] for r in rs), min(r[1] for r in rs), min(r[2] for r in rs)
        best[name] = mean
        print(f"  {name:38s} mean {mean:7.1f}  median {med:7.1f}  fix ticks {fix:7.1f}")
    new, base = best.values()
    ratio = new / base
    print(f"ratio EKF / baseline (mean per tick): {ratio:.2f} (target <= {TARGET_RATIO})")
    return 0 if ratio <= TARGET_RATIO else 1


if __name__ == "__main__":
    sys.exit(main())
