"""RTK corrections benchmark (issue: the GNSS receiver as it is in the field).

Prints, for real-time laps at 500 Hz on the bench (bench and service as processes):
- the loop's overrun share without NTRIP (corrections by "radio": nothing flows through
  the robot PC) and with the service's NTRIP client fetching ~5 kB/s of RTCM3 from the
  bench caster into the receiver's port, in the same run (target: within 0.5 pp);
- from the caster coming back after ``ntrip-down`` to RTK fixed again, split into the
  caster's epoch phase, the service's own delay (reconnect + the first frame reaching
  the receiver) and the emulated receiver's configured re-convergence (target: the
  service's delay at most 1 s).

Usage: python benchmarks/bench_gnss_rtk.py [--duration S] [--rate HZ] [--repeat N]
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

from tmrctl.firmware import config
from tmrctl.hil.peers.gnss.rtcm_base import BaseStation
from tmrctl.host.demo import run_demo


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=15.0, help="lap seconds per run")
    ap.add_argument("--rate", type=float, default=8.0,
                    help="caster epochs/s (8 x ~0.65 kB = ~5 kB/s)")
    ap.add_argument("--repeat", type=int, default=1, help="pairs of runs (A B A B ...)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-rtk-"))
    base = [f"sim.duration={a.duration}", "controller.inner_rate=500"]
    # bench time: the lap starts once the receiver is RTK fixed (~5.3 s); the outage is
    # longer than the receiver's rtk_float_after (3 s), so the fix drops to float
    t_down, d_down = 7.0, 4.0
    ntrip = [*base, 'sim.gnss_corrections="ntrip"', f"sim.ntrip_rate={a.rate}"]
    base_station = BaseStation(48.0, 11.0, 500.0)
    epoch_bytes = sum(sum(map(len, base_station.epoch(k * 1000))) for k in range(10)) / 10
    rate_bps = epoch_bytes * a.rate
    print(f"corrections: {a.rate:g} epochs/s x {epoch_bytes:.0f} B = {rate_bps / 1000:.1f} "
          "kB/s into the receiver's port")
    shares: dict[str, list[float]] = {"without": [], "with": []}
    refix: list[dict[str, float]] = []
    for k in range(a.repeat):
        m0 = run_demo(config.load(overrides=base), tmp / f"radio{k}", False, [], base)
        shares["without"].append(m0["overrun_frac"])
        fault = [f"ntrip-down@{t_down}:{d_down}"]
        m1 = run_demo(config.load(overrides=ntrip), tmp / f"ntrip{k}", False, fault, ntrip)
        shares["with"].append(m1["overrun_frac"])
        g, c = m1["bench_gnss"], m1["corrections"]
        print(f"run {k}: overruns without NTRIP {100 * m0['overrun_frac']:.2f} %, with "
              f"{100 * m1['overrun_frac']:.2f} % ({c['frames']} frames, {c['corrupt']} "
              f"corrupt); faults {[f['reason'] for f in m0['faults']]} / "
              f"{[f['reason'] for f in m1['faults']]}")
        back = t_down + d_down
        returns = [t for t in g.get("rtcm_returns", []) if t >= back - 1e-6]
        fixed = [t for t, q in g["quality_log"] if q == "fixed" and t > back]
        if returns and fixed:
            cfg = config.load(overrides=ntrip)
            t_avail = math.ceil(back * a.rate - 1e-9) / a.rate
            refix.append({"total": fixed[0] - back, "phase": t_avail - back,
                          "service": returns[0] - t_avail,
                          "converge": fixed[0] - returns[0],
                          "configured": cfg.sim.rtk_converge})
    for name, v in shares.items():
        print(f"overrun share {name} NTRIP: " + ", ".join(f"{100 * x:.2f} %" for x in v))
    diff = 100 * (sum(shares["with"]) - sum(shares["without"])) / a.repeat
    print(f"with - without: {diff:+.2f} pp (target within 0.5 pp; 2 shared cores, loaded)")
    for r in refix:
        print(f"caster back -> RTK fixed: {r['total']:.2f} s = caster epoch phase "
              f"{r['phase']:.2f} s + service delay {r['service']:.2f} s (target <= 1 s) + "
              f"receiver re-convergence {r['converge']:.2f} s (configured "
              f"{r['configured']:.1f} s + the 0.1 s epoch grid)")
    if not refix:
        print("caster back -> RTK fixed: not observed (fix never re-converged in the lap)")


if __name__ == "__main__":
    main()
