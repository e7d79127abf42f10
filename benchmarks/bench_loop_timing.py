"""Loop timing on this machine: FixedRateClock with/without setup_realtime vs plain sleep.

For 500 Hz and 1 kHz, with an empty body and with ~50 us of busy work, runs:

- ``baseline``: the plain loop ``time.sleep(deadline - now)`` to absolute deadlines,
  no FixedRateClock, no real-time set-up;
- ``clock``: FixedRateClock + TimingStats;
- ``clock+rt``: the same after setup_realtime() (SCHED_FIFO 80, mlockall, 1 ns slack)
  in the loop thread.

Each run is a fresh forked process (mlockall and scheduling do not leak between runs).
Prints overrun share, lateness p50/p99 and the ratio of p50/p99 to the baseline of the
same rate and work, measured in the same invocation.

    python benchmarks/bench_loop_timing.py 5          # 5 s per run (12 runs)
    python benchmarks/bench_loop_timing.py 2 --spin-us 200
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import re
import threading
import time

from tmrctl.firmware.runtime.realtime import setup_realtime
from tmrctl.firmware.runtime.timing import FixedRateClock, TimingStats


def busy(seconds: float) -> None:
    """Spin for ``seconds`` (CPU work holding the GIL, like a control step)."""
    if seconds <= 0:
        return
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def run_baseline(rate: float, work_s: float, duration: float) -> dict:
    period = 1.0 / rate
    stats = TimingStats(period)
    mono, sleep = time.monotonic, time.sleep
    t0 = mono()
    n = int(duration * rate)
    for k in range(1, n + 1):
        deadline = t0 + k * period
        now = mono()
        if deadline > now:
            sleep(deadline - now)
        late = mono() - deadline
        t_a = time.perf_counter()
        busy(work_s)
        stats.record(late, 0.0, time.perf_counter() - t_a, 0.0)
    return stats.snapshot() | {"rt": "-"}


def run_clock(rate: float, work_s: float, duration: float, rt: bool, spin_s: float) -> dict:
    period = 1.0 / rate
    rt_line = "-"
    if rt:
        rt_line = setup_realtime(80, True, 1).describe()
    clock = FixedRateClock(period, spin_s=spin_s)
    stats = TimingStats(period)
    n = int(duration * rate)
    while clock.ticks < n:
        tick = clock.wait()
        t_a = time.perf_counter()
        busy(work_s)
        stats.record_tick(tick, 0.0, time.perf_counter() - t_a, 0.0)
    return stats.snapshot() | {"rt": rt_line}


def child(conn, kind: str, rate: float, work_s: float, duration: float, spin_s: float) -> None:
    """Run one configuration in a thread of a fresh process, send the snapshot back."""
    out: list[dict] = []

    def body() -> None:
        if kind == "baseline":
            out.append(run_baseline(rate, work_s, duration))
        else:
            out.append(run_clock(rate, work_s, duration, kind == "clock+rt", spin_s))

    th = threading.Thread(target=body, name="loop")
    th.start()
    th.join()
    conn.send(out[0])
    conn.close()


def measure(kind: str, rate: float, work_s: float, duration: float, spin_s: float) -> dict:
    ctx = mp.get_context("fork")
    parent, child_conn = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=child, args=(child_conn, kind, rate, work_s, duration, spin_s))
    proc.start()
    result = parent.recv()
    proc.join()
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", type=float, nargs="?", default=3.0, help="duration of each run")
    ap.add_argument("--spin-us", type=float, default=0.0, help="FixedRateClock spin margin")
    args = ap.parse_args()
    spin_s = args.spin_us * 1e-6
    print(f"{args.seconds:g} s per run, spin {args.spin_us:g} us")
    header = (
        f"{'rate':>6} {'work':>6} {'kind':>9} {'ticks':>6} {'overrun%':>8} "
        f"{'p50 us':>8} {'p99 us':>8} {'p50/base':>8} {'p99/base':>8}"
    )
    print(header)
    print("-" * len(header))
    rt_lines = set()
    for rate in (500.0, 1000.0):
        for work_us in (0.0, 50.0):
            base = None
            for kind in ("baseline", "clock", "clock+rt"):
                snap = measure(kind, rate, work_us * 1e-6, args.seconds, spin_s)
                lat = snap["lateness"]
                if base is None:
                    base = lat
                r50 = lat["p50_us"] / base["p50_us"] if base["p50_us"] else float("nan")
                r99 = lat["p99_us"] / base["p99_us"] if base["p99_us"] else float("nan")
                print(
                    f"{rate:6.0f} {work_us:4.0f}us {kind:>9} {snap['ticks']:6d} "
                    f"{100 * snap['overrun_share']:7.2f}% {lat['p50_us']:8.1f} "
                    f"{lat['p99_us']:8.1f} {r50:8.2f} {r99:8.2f}"
                )
                if snap["rt"] != "-":
                    rt_lines.add(re.sub(r" on tid \d+", "", snap["rt"]))
    for line in sorted(rt_lines):
        print(line)


if __name__ == "__main__":
    main()
