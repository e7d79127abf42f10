"""The bench knows when it is not real time, and its truth goes to disk (issue 11,
finding 12)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc

import numpy as np

from tmrctl.firmware import config
from tmrctl.hil.bench import Bench
from tmrctl.hil.benchtiming import BenchTiming
from tmrctl.hil.truthlog import FIELDS, load_part


def test_truth_streams_to_disk_and_its_memory_stays_flat(tmp_path):
    bench = Bench(config.load(), workdir=str(tmp_path))
    path = tmp_path / "truth.npz"
    bench.stream_truth(path)
    n = 100_000  # 200 s at 500 Hz: the old in-memory history held 12 lists of as many floats
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    peak_buffer = 0
    for k in range(n):
        bench.t = k * 0.002
        bench.record_truth()
        peak_buffer = max(peak_buffer, bench.truth.buffered)
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert grown < 200_000, grown  # the old history: ~38 MB for these rows
    assert peak_buffer <= 8192
    part = path.with_name("truth.npz.part")
    assert part.stat().st_size >= (n - 1000) * 8 * len(FIELDS)  # on disk as it went
    assert bench.save_truth() == ""
    tr = np.load(path)
    assert len(tr["t"]) == n and tr["t"][-1] == (n - 1) * 0.002
    assert not part.exists()


def test_bench_timing_verdict():
    bt = BenchTiming(0.002, 0.02, 0.02)
    for i in range(1000):
        bt.plant_step(0.0001, 0, 0.001)
        bt.can_sent(i * 0.002)
        bt.nmea_sent(0.001)
    assert bt.verdict() == (True, "")
    bt.can_sent(999 * 0.002 + 0.3)  # a 300 ms hole in the encoder stream
    valid, why = bt.verdict()
    assert not valid and "1 encoder cycle(s) later than 20 ms (worst 298.0 ms)" in why
    bt2 = BenchTiming(0.002, 0.02, 0.02)
    for _ in range(100):
        bt2.plant_step(0.0, 5, 0.001)  # 5 missed deadlines each time: 5 ms behind
    assert "100.0 % of plant steps" in bt2.verdict()[1]
    bt3 = BenchTiming(0.002, 0.02, 0.02)
    bt3.can_sent(0.0)
    bt3.can_paused()  # a silence fault: the gap after it is not lateness
    bt3.can_sent(1.0)
    assert bt3.verdict()[0]


def _pid_of(pattern: str, timeout: float = 30.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout
        if out.split():
            return int(out.split()[0])
        time.sleep(0.1)
    raise AssertionError(f"no process {pattern!r}")


def test_a_bench_stopped_for_a_moment_marks_the_run_invalid(tmp_path):
    out = tmp_path / "demo"
    demo = subprocess.Popen([sys.executable, "-m", "tmrctl.host.cli", "demo", "--out",
                             str(out), "--no-figures", "--duration", "4"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        bench = _pid_of(f"preload hil {out / 'hil'}")  # tmrctl demo's bench
        # wait for the lap to start (the service's log exists and grows), then freeze
        # the bench for 300 ms: its encoder frames and fixes stop coming
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list((out / "logs").glob("*.mcap")):
            time.sleep(0.1)
        time.sleep(2.0)
        os.kill(bench, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(bench, signal.SIGCONT)
        stdout, stderr = demo.communicate(timeout=180)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.communicate()
    assert demo.returncode == 0 and "Traceback" not in stderr, stderr
    assert "RUN INVALID: bench lost real time" in stdout, stdout
    assert "Slip estimate RMS error" not in stdout  # no table to quote as the controller's
    m = json.loads((out / "metrics.json").read_text())
    assert m["valid"] is False and m["invalid_reason"].startswith("bench lost real time")
    bt = m["bench_timing"]
    assert bt["valid"] is False and bt["can"]["max_ms"] > 250.0
    assert bt["plant"]["late"] > 0
    # the truth came from the stream (rows from the whole run)
    tr = np.load(out / "hil" / "truth.npz")
    assert tr["t"][-1] > 4.0 and np.isfinite(tr["t0_monotonic"])


def test_part_stream_of_a_killed_bench_is_readable(tmp_path):
    from tmrctl.hil.truthlog import TruthWriter

    w = TruthWriter(tmp_path / "t.npz")
    for k in range(20_000):
        w.append((float(k),) * len(FIELDS))
    w._flush()  # what a killed bench leaves: rows on disk, no .npz
    with open(w.part, "ab") as f:
        f.write(b"\x00" * 13)  # a cut last row
    cols = load_part(w.part)
    assert len(cols["t"]) == 20_000 and cols["theta_r"][-1] == 19_999.0


def test_report_marks_an_invalid_demo_run(tmp_path):
    from tmrctl.host.analysis.report import from_metrics

    p = tmp_path / "metrics.json"
    p.write_text(json.dumps({"e_max": 0.1, "controller": "smc", "valid": False,
                             "invalid_reason": "bench lost real time: 3 GNSS epoch(s)"}))
    (run,) = from_metrics(p)
    assert run.name.endswith("(INVALID)")
    assert any("bench lost real time" in n for n in run.notes)
    p.write_text(json.dumps({"e_max": 0.1, "controller": "smc", "valid": True}))
    (run,) = from_metrics(p)
    assert run.name == "SMC" and run.notes == []


def test_bench_threads_run_below_the_service_priority(tmp_path):
    """Plant loop and PLC peer at SCHED_FIFO below service.rt_priority (here 50)."""
    p = subprocess.Popen([sys.executable, "-m", "tmrctl.host.cli", "hil", "--workdir",
                          str(tmp_path), "--duration", "3", "--set", "service.rt_priority=50"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    import socket

    try:
        ep = json.loads(p.stdout.readline())["endpoints"]
        # a client: the PLC peer answers it from its own thread
        client = socket.create_connection(("127.0.0.1", ep["plc"]["port"]), timeout=5)
        time.sleep(1.0)
        prios = {}
        for task in os.listdir(f"/proc/{p.pid}/task"):
            with open(f"/proc/{p.pid}/task/{task}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            prios[int(task)] = (int(fields[37]), int(fields[38]))  # rt_priority, policy
        client.close()
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    end = json.loads(out.strip().splitlines()[-1])
    rt = end["bench_timing"]["rt"]
    if os.geteuid() == 0:
        assert prios[p.pid] == (40, 1)  # the plant loop: SCHED_FIFO 40
        # the PLC's scan thread and its client thread: 45, below the service's 50
        assert sorted(pr for pr, _ in prios.values()).count(45) >= 2
        assert max(pr for pr, _ in prios.values()) == 45
        assert "SCHED_FIFO 40" in rt
    else:  # no privileges: the bench says so and runs anyway
        assert "refused" in rt and all(pol == 0 for _, pol in prios.values())
