"""Mission cycles in real time, as an operator runs them: arm, start, stop, disarm.

The real-time bench and the unchanged service (hil/missions.py), with systemd's notify
socket emulated (WATCHDOG_USEC as in the shipped unit). Each cycle arms, starts the
circle, lets it drive (almost) one lap, ends it (even cycles: the trajectory's end, odd
ones: the operator's stop just before), waits for the stop to end, and disarms; the lap
ends where the next one starts. Reported, against the bench's true plant state:

- every controlled stop ends at standstill (hull speed below 0.02 m/s when the stop's
  "disabled" phase is logged, and still 0.5 s later): share of stops, the largest speed;
- no stop without a cause: every transition to a stop state carries a reason;
- the watchdog is pinged throughout: the largest gap between WATCHDOG=1 pings against
  WATCHDOG_USEC (the baseline figure of the same run: the ping interval, WATCHDOG_USEC/2).

Usage: python benchmarks/bench_missions.py [--cycles N] (default 3, about a minute; the
issue's figure is 30 cycles, about 9 minutes).
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from tmrctl.hil.missions import BenchAndService, hull_speed

WATCHDOG_USEC = 2_000_000  # docs/systemd/tmrctl.service: WatchdogSec=2
# the circle (2 m, 1 m/s: a 12.57 s lap, plus half the 4 s soft start) run until 0.5 m
# before its end, so that the stop (0.5 m at 1 m/s^2) leaves the robot at the start
# for the next cycle's start
RUN_S = 14.05
STILL = 0.02  # m/s


class NotifyReceiver:
    """systemd's notify socket, emulated: timestamps of every WATCHDOG=1."""

    def __init__(self, path: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.2)
        self.pings: list[float] = []
        self.messages = 0
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages += 1
            if b"WATCHDOG=1" in data:
                self.pings.append(time.monotonic())

    def close(self) -> None:
        self._stop = True
        self.thread.join(2)
        self.sock.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=3)
    a = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-missions-"))
    rx = NotifyReceiver(str(root / "notify.sock"))
    rig = BenchAndService(root / "run", ["sim.trajectory=circle", f"sim.duration={RUN_S}"],
                          bench_s=a.cycles * (RUN_S + 10.0) + 60.0,
                          env={"NOTIFY_SOCKET": str(root / "notify.sock"),
                               "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    refused: list[str] = []
    t_wall = time.monotonic()
    try:
        rig.start()
        rig.wait(lambda st: st["supervisor"]["state"] == "DISARMED"
                 and st["devices"].get("gnss") == "OK", 30.0, "DISARMED with GNSS")
        for k in range(a.cycles):
            rig.wait(lambda st: st["supervisor"]["state"] == "DISARMED", 30.0, "DISARMED")
            r = rig.request("arm")
            if not r["ok"]:
                refused.append(f"cycle {k + 1}: arm: {r['error']}")
                time.sleep(0.5)
                continue
            rig.wait_state("ARMED")
            r = rig.request("start", trajectory="circle")
            if not r["ok"]:
                refused.append(f"cycle {k + 1}: start: {r['error']}")
                rig.request("disarm")
                continue
            rig.wait_state("RUNNING")
            if k % 2:  # odd cycles: the operator stops it just before the lap's end
                time.sleep(RUN_S - 0.3)
                rig.request("stop")
            rig.wait(lambda st: st["supervisor"]["state"] in ("ARMED", "DISARMED",
                                                            "SAFE_STOP", "FAULT"),
                     RUN_S + 15.0, "the stop's end")
            time.sleep(0.6)
            rig.request("disarm")
            print(f"cycle {k + 1}/{a.cycles} done", flush=True)
        rc, took = rig.stop_service()
    finally:
        rig.close()
        rx.close()
    wall = time.monotonic() - t_wall
    summ, tr = rig.summary(), rig.truth()
    t, v = tr["t"], hull_speed(tr)
    ev = summ["events"]
    stops = [e for e in ev if e["to"] in ("CONTROLLED_STOP", "SAFE_STOP", "FAULT")
             and e["from"] != e["to"]]
    # a controlled stop ends in its "disabled" phase (ARMED/DISARMED) unless a fault cut
    # it short (SAFE_STOP/FAULT: the brakes then stop the robot, category 0)
    ends = [e for e in ev if e["from"] == "CONTROLLED_STOP" and e["to"] in ("ARMED",
                                                                             "DISARMED")]
    cut = [e for e in ev if e["from"] == "CONTROLLED_STOP" and e["to"] in ("SAFE_STOP",
                                                                            "FAULT")]

    def speed_after(e: dict, delay: float = 0.0) -> float:
        tb = rig.bench_time(e["t"], tr, summ) + delay
        i0, i1 = np.searchsorted(t, [tb, tb + 0.5])
        return float(v[i0:i1 + 1].max()) if i1 > i0 else float("nan")

    speeds = [speed_after(e) for e in ends]
    cut_speeds = [speed_after(e, 2.0) for e in cut]
    gaps = np.diff(rx.pings) if len(rx.pings) > 1 else np.array([np.inf])
    print(f"\n{a.cycles} mission cycles in {wall:.0f} s wall (measured under the current "
          f"machine load); service exit {rc} after {took:.2f} s")
    print(f"stops: {len(stops)} ({', '.join(sorted({e['reason'] for e in stops}))})")
    print(f"  controlled stops ending at standstill (< {STILL} m/s then and 0.5 s on): "
          f"{sum(s < STILL for s in speeds)}/{len(speeds)}; largest speed "
          f"{max(speeds, default=float('nan')):.4f} m/s")
    if cut:
        print(f"  controlled stops cut short by a fault: {len(cut)} ("
              + ", ".join(e["reason"] for e in cut) + "); hull speed 2 s later: "
              + ", ".join(f"{s:.4f}" for s in cut_speeds) + " m/s")
    print(f"  stops without a cause: {sum(1 for e in stops if not e['reason'].strip())}")
    wd = WATCHDOG_USEC / 1e6
    print(f"watchdog: {len(rx.pings)} pings; largest gap {gaps.max():.3f} s against "
          f"WATCHDOG_USEC {wd:.1f} s (ratio {gaps.max() / wd:.2f}; baseline, the ping "
          f"interval WATCHDOG_USEC/2: {gaps.max() / (wd / 2):.2f}x it)")
    print(f"loop stalls reported: {summ.get('loop_stalls')}, longest "
          f"{1e3 * summ.get('loop_stall_max_s', 0.0):.1f} ms")
    for e in stops:
        print(f"  t={e['t']:8.3f} {e['from']} -> {e['to']}: {e['reason']}")
    for line in refused:
        print("refused:", line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
