"""The PLC exchange of one inner tick: COMMAND write + STATUS read, PC side.

The S7 peer (python-snap7's Server running the PLC program) in its own process, as
``python -m tmrctl.hil.peers.plc.s7``. For each way of doing the exchange, N ticks
at 500 Hz; per tick the wall time of the exchange and the CPU time this process spent
on it (``time.thread_time``: what the loop thread pays, waiting excluded). Baseline,
measured in the same run: python-snap7's own ``Client.db_write`` + ``Client.db_read``.

1. snap7 Client db_write + db_read (baseline)
2. S7Plc, two jobs (the default): prebuilt frames, checked in place
3. S7Plc, ``pipeline=True`` (``plc.one_exchange``): both jobs in one send

Each twice: peer and this process free to run on any CPU, then both pinned to one CPU
(as the lockstep demo does).

    python benchmarks/bench_plc.py [--ticks 3000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import snap7

from tmrctl.firmware.devices.plc.blocks import COMMAND_SIZE, STATUS_SIZE
from tmrctl.firmware.devices.plc.s7 import S7Plc
from tmrctl.firmware.runtime.timing import FixedRateClock
from tmrctl.hil.peers.plc.s7 import PeerProcess


def run(exchange: Callable[[], None], ticks: int) -> tuple[float, float, float]:
    """p50 wall, p99 wall, p50 CPU (us) of ``exchange`` at 500 Hz."""
    wall, cpu = [], []
    clock = FixedRateClock(0.002)
    for _ in range(ticks):
        clock.wait()
        c0 = time.thread_time()
        t0 = time.perf_counter()
        exchange()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    wall.sort()
    return (1e6 * statistics.median(wall), 1e6 * wall[int(0.99 * (len(wall) - 1))],
            1e6 * statistics.median(cpu))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=3000)
    a = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    print(f"bench_plc: {len(cpus)} CPUs, {a.ticks} ticks at 500 Hz per case, the S7 peer "
          "in its own process")
    for pinned in (False, True):
        cpu = cpus[0] if pinned else None
        mask = os.sched_getaffinity(0)
        if pinned:
            os.sched_setaffinity(0, {cpus[0]})
        peer = PeerProcess(cpu=cpu)
        port = peer.port
        try:
            client = snap7.Client()
            client.connect("127.0.0.1", 0, 1, port)
            client.connection.socket.settimeout(0.05)
            cmd = bytearray(COMMAND_SIZE)

            def snap7_both(client: snap7.Client = client, cmd: bytearray = cmd) -> None:
                client.db_write(100, 0, cmd)
                client.db_read(101, 0, STATUS_SIZE)

            cases: list[tuple[str, Callable[[], None]]] = [
                ("snap7 db_write + db_read (baseline)", snap7_both)]
            adapters = []
            for label, pipe in (("S7Plc two jobs (default)", False),
                                ("S7Plc pipelined (plc.one_exchange)", True)):
                plc = S7Plc("127.0.0.1", port=port, timeout_s=0.05, pipeline=pipe)
                plc.configure()
                plc.activate()
                deadline = time.monotonic() + 5
                while not plc.link_up and time.monotonic() < deadline:
                    plc.read(time.monotonic())
                    time.sleep(0.01)
                if not plc.link_up:
                    raise RuntimeError(f"no link: {plc.last_error}")
                adapters.append(plc)

                def tick(plc: S7Plc = plc) -> None:
                    now = time.monotonic()
                    plc.read(now)
                    plc.write(now)

                cases.append((label, tick))
            where = f"both pinned to CPU {cpus[0]}" if pinned else "any CPU"
            print(f"\n{where}:")
            base = None
            for label, fn in cases:
                run(fn, 200)  # warm-up
                p50, p99, c50 = run(fn, a.ticks)
                base = base or (p50, c50)
                print(f"  {label:38s} wall p50 {p50:6.0f} us  p99 {p99:6.0f} us  "
                      f"CPU p50 {c50:5.1f} us   x {p50 / base[0]:.2f} wall, "
                      f"x {c50 / base[1]:.2f} CPU vs baseline")
            errors = sum(p.errors for p in adapters)
            print(f"  adapter link errors during the runs: {errors}")
            for p in adapters:
                p.cleanup()
            client.disconnect()
        finally:
            peer.kill()
            os.sched_setaffinity(0, mask)


if __name__ == "__main__":
    main()
