"""Simulator and controller speed (issue: the controller, the robot model and the simulator).

Prints:
- one figure-8 lap with the terrain plant at 1 kHz (inner loop 500 Hz): sim_s / wall_s,
  target >= 50 x real time (the paper's Simulink run of this lap took 17.5 s);
- the controller's per-tick cost (slip observer + upper law + both lower loops), median
  over many ticks, target <= 10 us; and the same step written with numpy 2-element arrays
  as the baseline measured in this run.

Usage: python benchmarks/bench_sim.py [--laps N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from tmrctl.firmware import config
from tmrctl.firmware.control.chained import build_controller
from tmrctl.firmware.control.reference import Figure8
from tmrctl.hil import sim

PAPER_SIMULINK_S = 17.5


def lap_speed(sets: list[str], laps: int) -> list[float]:
    ratios = []
    for _ in range(laps):
        cfg = config.load(overrides=["sim.plant_rate=1000", *sets])
        res = sim.run(sim.build(cfg))
        ratios.append(res.sim_s / res.wall_s)
    return ratios


def controller_cost(n: int = 20000) -> list[float]:
    cfg = config.load()
    ctrl = build_controller(cfg, Figure8())
    ctrl.outer_every = 1  # every tick runs observer + upper + both lower loops
    ref = ctrl.trajectory.sample(1.0)
    x, y, phi = ref[0] + 0.01, ref[1] - 0.01, ref[2]
    costs = []
    pc = time.perf_counter_ns
    dt = 0.002
    for k in range(n):
        t = 1.0 + k * dt
        t0 = pc()
        ctrl.update(t, dt, x, y, phi, 12.0, 14.0, 1.2, 0.3)
        costs.append((pc() - t0) / 1000.0)
    return costs


def numpy_lower_cost(n: int = 20000) -> list[float]:
    """Baseline: the two super-twisting loops as one numpy step on 2-element arrays."""
    J, mu_w, mu1, mu2, mu3, mu4, delta = 0.05, 0.05, 1.5, 2.0, 30.0, 25.0, 18.0
    x2 = np.zeros(2)
    w = np.array([12.0, 14.0])
    w_ref = np.array([12.1, 13.9])
    dw = np.array([0.1, -0.1])
    costs = []
    pc = time.perf_counter_ns
    for _ in range(n):
        t0 = pc()
        e = w - w_ref
        sat = np.clip(e / delta, -1.0, 1.0)
        T = J * (dw - mu1 * np.sqrt(np.abs(e)) * sat + mu2 * x2) + mu_w * w - mu4 * sat
        T = np.clip(T, -10.0, 10.0)
        x2 += -mu3 * np.clip(e / 0.3, -1, 1) * 0.002
        costs.append((pc() - t0) / 1000.0)
    return costs


def plain_lower_cost(n: int = 20000) -> list[float]:
    cfg = config.load()
    ctrl = build_controller(cfg, Figure8())
    ll, lr = ctrl.lower_l, ctrl.lower_r
    costs = []
    pc = time.perf_counter_ns
    for k in range(n):
        t0 = pc()
        ll.update(k * 0.002, 0.002, 12.1, 0.1, 12.0)
        lr.update(k * 0.002, 0.002, 13.9, -0.1, 14.0)
        costs.append((pc() - t0) / 1000.0)
    return costs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--laps", type=int, default=3)
    a = ap.parse_args()
    print("== one figure-8 lap, terrain plant at 1 kHz, inner loop 500 Hz ==")
    for label, sets in (("lawn, ideal sensing", []), ("lawn, rtk + gyro", ["sim.sensing=rtk"]),
                        ("prescribed slip", ["sim.plant=prescribed"])):
        r = lap_speed(sets, a.laps)
        med = statistics.median(r)
        lap_wall = 10 * np.pi / med
        print(f"{label:22s} median {med:6.1f} x real time (target >= 50)  "
              f"lap wall {lap_wall:.2f} s vs Simulink {PAPER_SIMULINK_S} s: "
              f"{PAPER_SIMULINK_S / lap_wall:.0f} x faster")
    print("== controller per-tick cost ==")
    c = controller_cost()
    print(f"observer + upper + both lower loops: median {statistics.median(c):.2f} us, "
          f"p90 {np.percentile(c, 90):.2f} us (target <= 10 us)")
    pl, npc = plain_lower_cost(), numpy_lower_cost()
    print(f"both lower loops, plain floats: median {statistics.median(pl):.2f} us; numpy "
          f"2-element baseline: {statistics.median(npc):.2f} us "
          f"(ratio {statistics.median(npc) / statistics.median(pl):.1f} x)")


if __name__ == "__main__":
    main()
