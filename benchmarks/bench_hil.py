"""HIL bench benchmark (issue: the HIL bench, `tmrctl hil`, `tmrctl demo`).

Prints:
- a lockstep lap (bench and service as separate processes speaking S7, CAN and NMEA on
  loopback): simulated seconds per wall second, target >= 5 x real time; the baseline is
  the same lap on `tmrctl sim`'s object path (one process, no protocols, the service's
  ControlStack; `tmrctl sim` itself runs the batch engine where it can) in this run;
- real-time laps at 500 Hz and 1 kHz inner rate: overrun share, lateness p50 / p99.

Usage: python benchmarks/bench_hil.py [--duration S] [--skip-realtime]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from tmrctl.firmware import config
from tmrctl.hil import sim
from tmrctl.host.demo import run_demo


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10 * 3.14159265)
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the bench and the service (repeatable)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-hil-"))
    sets = [f"sim.duration={a.duration}", *a.set]
    cfg = config.load(overrides=[*sets, "sim.sensing=rtk"])
    res = sim.run(sim.build(cfg))
    base = res.sim_s / res.wall_s
    print(f"baseline tmrctl sim, object path (one process): {base:.0f} x real time")
    cfg = config.load(overrides=sets)
    t0 = time.perf_counter()
    m = run_demo(cfg, tmp / "lockstep", True, [], sets)
    wall = time.perf_counter() - t0
    bench_sim_s = a.duration + 3.0
    speed = m["lockstep_speed"]
    print(f"lockstep lap: {bench_sim_s:.1f} s simulated (lap + 3 s); the lockstep loop ran "
          f"{speed:.2f} x real time (target >= 5), {base / speed:.0f} x slower than the "
          f"one-process object path; with start-up and evaluation {wall:.1f} s wall = "
          f"{bench_sim_s / wall:.2f} x; ss_rms {100 * m['ss_rms']:.2f} cm")
    if a.skip_realtime:
        return
    for rate in (500, 1000):
        s = [*sets, f"controller.inner_rate={rate}"]
        m = run_demo(config.load(overrides=s), tmp / f"rt{rate}", False, [], s)
        print(f"real time {rate:4d} Hz: overruns {100 * m['overrun_frac']:.2f} % of ticks, "
              f"lateness p50 {m['lateness_p50_us']:.0f} us, p99 {m['lateness_p99_us']:.0f} us,"
              f" ss_rms {100 * m['ss_rms']:.2f} cm, faults {len(m['faults'])}")


if __name__ == "__main__":
    main()
