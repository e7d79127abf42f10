"""Fixed-rate loop clock, lockstep clock, timing statistics and real-time set-up."""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tmrctl.firmware.runtime.realtime import RtReport, freeze_gc, setup_realtime
from tmrctl.firmware.runtime.timing import (
    FixedRateClock,
    LockstepClock,
    LogHistogram,
    LoopClock,
    Tick,
    TimingStats,
    clamp_dt,
)


class FakeTime:
    """A deterministic clock: sleep(d) advances by d + oversleep; each read adds tick_s."""

    def __init__(self, start: float = 100.0, oversleep: float = 0.0, tick_s: float = 0.0):
        self.t = start
        self.oversleep = oversleep
        self.tick_s = tick_s
        self.sleeps = 0

    def clock(self) -> float:
        self.t += self.tick_s
        return self.t

    def sleep(self, d: float) -> None:
        self.sleeps += 1
        self.t += d + self.oversleep

    def stall(self, d: float) -> None:
        self.t += d


def run_loop(clock: LoopClock, stats: TimingStats, n: int, body=None) -> list[Tick]:
    """The same loop code for every clock: wait, work, record."""
    ticks = []
    while len(ticks) < n:
        tick = clock.wait()
        if tick is None:
            break
        t_a = time.perf_counter()
        if body is not None:
            body(tick)
        t_b = time.perf_counter()
        stats.record_tick(tick, 0.0, t_b - t_a, 0.0)
        ticks.append(tick.copy())
    return ticks


def median_third_share(ticks: list[Tick], period: float) -> float:
    """Missed-deadline share (skipped + late by more than a period) in each third of the
    scheduled ticks; the median of the three."""
    n = ticks[-1].index + 1
    missed, scheduled = [0, 0, 0], [0, 0, 0]
    for t in ticks:
        w = min(2, 3 * t.index // n)
        scheduled[w] += 1 + t.skipped
        missed[w] += t.skipped + (t.lateness > period)
    return statistics.median(m / s for m, s in zip(missed, scheduled, strict=True) if s)


# ---------------------------------------------------------------- FixedRateClock (real time)


def test_1khz_real_time_budget_and_phase_lock():
    period = 0.001
    clock = FixedRateClock(period)
    stats = TimingStats(period)
    ticks = run_loop(clock, stats, 1500)
    assert len(ticks) == 1500
    t0 = clock.t0
    # phase-locked: deadline k is exactly t0 + k * period, computed, not accumulated
    for t in ticks:
        assert t.deadline == t0 + t.index * period
        assert t.now >= t.deadline
    for a, b in zip(ticks, ticks[1:], strict=False):
        assert b.index == a.index + 1 + b.skipped
    scheduled = ticks[-1].index + 1
    assert stats.ticks + stats.skipped == scheduled
    # budget: the VM stalls ~1 % of ticks; allow 10 %. One stall of the VM can take
    # 200 ms at once (seen in CI), a tenth of this run: the share is judged per third
    # of the run and the median third must meet it (a clock that is late all the time
    # fails every third)
    assert stats.overrun_share < 0.10 or median_third_share(ticks, period) < 0.10, \
        stats.snapshot()
    # generous median bounds (p50 measured ~100 us here)
    assert stats.lateness.percentile(50) < 1000.0
    assert abs(statistics.median(t.dt for t in ticks[1:]) - period) < 0.3 * period


def test_real_stall_skips_instead_of_bursting():
    period = 0.001
    clock = FixedRateClock(period)
    stats = TimingStats(period)
    stall_end = []

    def body(tick):
        if len(stall_end) == 0 and clock.ticks == 50:
            time.sleep(0.030)
            stall_end.append(time.monotonic())

    ticks = run_loop(clock, stats, 120, body)
    end = stall_end[0]
    after = [t for t in ticks if t.now >= end]
    first = after[0]
    assert first.skipped >= 20, first  # ~29 deadlines passed during the stall
    assert clock.skipped_total >= first.skipped
    assert stats.skipped == clock.skipped_total
    burst = [t for t in after if t.now - end < 0.0002]
    assert len(burst) <= 2, burst
    assert first.clamped_dt == pytest.approx(2 * period)  # dt ~30 ms, clamped


# ------------------------------------------------------------ FixedRateClock (deterministic)


def test_deterministic_deadlines_late_and_skip():
    ft = FakeTime()
    period = 0.01
    clock = FixedRateClock(period, clock=ft.clock, sleep=ft.sleep)
    t0_tick = clock.wait()
    assert (t0_tick.index, t0_tick.lateness, t0_tick.dt, t0_tick.skipped) == (0, 0.0, period, 0)
    t0 = clock.t0
    tick = clock.wait()
    assert tick.index == 1 and tick.deadline == t0 + period and tick.lateness == 0.0
    # late by less than a period: served at once, late
    ft.stall(0.015)
    tick = clock.wait()
    assert tick.index == 2 and tick.skipped == 0
    assert tick.lateness == pytest.approx(0.005)
    tick = clock.wait()
    assert tick.index == 3 and tick.lateness == 0.0
    # late by more than a period: skip to the next future deadline
    ft.stall(0.035)  # now = t0 + 0.065: deadlines 4, 5, 6 missed
    tick = clock.wait()
    assert tick.index == 7 and tick.skipped == 3
    assert tick.deadline == t0 + 7 * period
    assert tick.dt == pytest.approx(0.04)
    assert tick.clamped_dt == pytest.approx(2 * period)
    assert clock.skipped_total == 3 and clock.ticks == 5
    # a stall ending exactly on a deadline still waits for a strictly future one
    ft.t = t0 + 10 * period
    tick = clock.wait()
    assert tick.index == 11 and tick.skipped == 3


def test_deterministic_many_ticks_stay_phase_locked():
    ft = FakeTime(start=12345.678)
    period = 0.002
    clock = FixedRateClock(period, clock=ft.clock, sleep=ft.sleep)
    for k in range(20000):
        tick = clock.wait()
        assert tick.index == k
    assert tick.deadline == clock.t0 + 19999 * period
    assert tick.now == tick.deadline


def test_spin_margin_removes_oversleep():
    for spin, expect_max in ((0.0, None), (0.0002, 2e-6)):
        ft = FakeTime(oversleep=80e-6, tick_s=1e-6)
        clock = FixedRateClock(0.001, clock=ft.clock, sleep=ft.sleep, spin_s=spin)
        lat = []
        for _ in range(50):
            lat.append(clock.wait().lateness)
        med = statistics.median(lat[1:])
        if expect_max is None:
            assert med == pytest.approx(80e-6, abs=3e-6)
        else:
            assert med <= expect_max


def test_close_stops_wait_and_bad_arguments():
    clock = FixedRateClock(0.001)
    assert clock.wait() is not None
    threading.Timer(0.01, clock.close).start()
    n = 0
    while clock.wait() is not None:
        n += 1
        assert n < 1000
    assert clock.closed
    for bad in (0, -1, math.nan, math.inf, "1"):
        with pytest.raises(ValueError, match="period"):
            FixedRateClock(bad)
    with pytest.raises(ValueError, match="spin_s"):
        FixedRateClock(0.001, spin_s=0.002)


def test_clamped_dt_bounds():
    p = 0.002
    assert clamp_dt(0.0, p) == 0.001
    assert clamp_dt(0.0009, p) == 0.001
    assert clamp_dt(0.0021, p) == 0.0021
    assert clamp_dt(0.5, p) == 0.004
    tick = Tick(p)
    tick.dt = 1.0
    assert tick.clamped_dt == 0.004
    tick.dt = 1e-9
    assert tick.clamped_dt == 0.001


# -------------------------------------------------------------------------- LockstepClock


def test_lockstep_steps_in_lockstep_with_same_loop():
    period = 0.002
    clock = LockstepClock(period, timeout_s=5.0)
    stats = TimingStats(period)
    work_done = [0]
    result = []

    def body(tick):
        time.sleep(0.0005)  # the sim must not step on while this tick runs
        work_done[0] += 1

    loop = threading.Thread(target=lambda: result.extend(run_loop(clock, stats, 10**6, body)))
    loop.start()
    times = [1.0 + i * period for i in range(30)] + [1.0 + 35 * period, 1.0 + 36 * period]
    for i, t in enumerate(times):
        assert clock.step(t, timeout_s=2.0)
        assert work_done[0] == i + 1  # the loop finished exactly this tick
    clock.close()
    loop.join(2.0)
    assert not loop.is_alive()
    assert [t.now for t in result] == times
    assert [t.index for t in result] == list(range(30)) + [35, 36]
    assert result[30].skipped == 5 and stats.skipped == 5
    assert result[0].dt == period
    assert result[5].dt == pytest.approx(period)
    assert result[30].clamped_dt == pytest.approx(2 * period)
    assert all(t.lateness == 0.0 for t in result)
    assert not clock.step(2.0)  # closed


def test_lockstep_timeout_close_and_bad_time():
    clock = LockstepClock(0.001, timeout_s=0.05)
    t_a = time.monotonic()
    assert clock.wait() is None
    assert clock.timeouts == 1 and time.monotonic() - t_a < 1.0
    # step without a loop: times out instead of hanging, and is withdrawn
    assert not clock.step(1.0, timeout_s=0.05)
    assert clock.step(0.9, wait_done=False)  # 1.0 was never delivered
    with pytest.raises(ValueError, match="increase"):
        clock.step(0.5, wait_done=False)
    tick = clock.wait()
    assert tick.now == 0.9 and tick.index == 0
    clock2 = LockstepClock(0.001)
    threading.Timer(0.02, clock2.close).start()
    assert clock2.wait() is None


# ---------------------------------------------------------------------------- TimingStats


def within_one_bin(est: float, true: float, hist: LogHistogram) -> bool:
    return abs(math.log10(est / true)) <= 1.0 / hist.per_decade + 1e-12


def test_percentiles_match_numpy_within_a_bin():
    rng = np.random.default_rng(7)
    period = 0.001
    lateness_us = rng.lognormal(mean=math.log(120.0), sigma=1.0, size=20000)
    update_us = rng.lognormal(mean=math.log(8.0), sigma=0.3, size=20000)
    stats = TimingStats(period)
    for lat, upd in zip(lateness_us, update_us, strict=True):
        stats.record(float(lat) * 1e-6, 1e-6, float(upd) * 1e-6, 2e-6)
    for q in (50, 90, 99):
        assert within_one_bin(
            stats.lateness.percentile(q), float(np.percentile(lateness_us, q)), stats.lateness
        ), q
        assert within_one_bin(
            stats.update.percentile(q), float(np.percentile(update_us, q)), stats.update
        ), q
    snap = stats.snapshot()
    assert snap["lateness"]["mean_us"] == pytest.approx(float(np.mean(lateness_us)))
    assert snap["lateness"]["max_us"] == pytest.approx(float(np.max(lateness_us)))
    assert snap["stages"]["update"]["mean_us"] == pytest.approx(float(np.mean(update_us)))
    assert snap["stages"]["read"]["p50_us"] == pytest.approx(1.0, rel=0.07)
    assert snap["ticks"] == 20000
    json.dumps(snap)  # plain data for status/logs


def test_wire_time_is_split_from_the_own_work():
    stats = TimingStats(0.002)
    for k in range(100):
        # 30 us read + 40 us update + 10 us write, of which 100..199 us on the wire
        wire = (100 + k) * 1e-6
        stats.record(1e-5, 30e-6 + wire * 0.5, 40e-6, 10e-6 + wire * 0.5, wire_s=wire)
    snap = stats.snapshot()["stages"]
    assert snap["own"]["max_us"] == pytest.approx(80.0)
    assert snap["own"]["mean_us"] == pytest.approx(80.0)
    assert stats.own.min == pytest.approx(80.0)
    assert snap["wire"]["mean_us"] == pytest.approx(149.5)
    assert snap["work"]["mean_us"] == pytest.approx(229.5)
    assert within_one_bin(snap["wire"]["p50_us"], 149.5, stats.wire)
    stats.record(0.0)  # no wire given: all of it is own work
    assert stats.wire.count == stats.own.count == 101 and stats.wire.min == 0.0
    stats.reset()
    assert stats.wire.count == stats.own.count == 0


def test_overruns_skips_and_reset():
    stats = TimingStats(0.001)
    stats.record(0.0001, 0.0001, 0.0002, 0.0001)  # 0.5 ms: fine
    stats.record(0.0005, 0.0002, 0.0002, 0.0002)  # 1.1 ms: overrun
    stats.record(0.00002, 0.0, 0.0, 0.0, skipped=3)  # after 3 skipped deadlines
    stats.record(-1e-7)  # early (negative) lateness goes to the underflow bin
    assert (stats.ticks, stats.overruns, stats.skipped) == (4, 1, 3)
    assert stats.overrun_share == pytest.approx(4 / 7)
    assert stats.tick_overrun_share == pytest.approx(1 / 4)  # skipped ticks apart
    assert stats.skipped_share == pytest.approx(3 / 7)
    assert stats.lateness.counts[0] == 1
    assert stats.lateness.percentile(100) == pytest.approx(500.0)
    stats.reset()
    assert stats.ticks == 0 and stats.overrun_share == 0.0
    assert math.isnan(stats.snapshot()["lateness"]["p50_us"])
    assert sum(stats.lateness.counts) == 0
    hist = LogHistogram()
    hist.record(1e12)  # beyond the last edge: overflow bin, no error
    assert hist.counts[-1] == 1 and hist.percentile(50) == 1e12


def test_histogram_bins_are_log_spaced():
    h = LogHistogram(lo_us=1.0, decades=3, per_decade=10)
    assert h.bin_of(0.5) == 0 and h.bin_of(1.0) == 1 and h.bin_of(9.99) == 10
    assert h.bin_of(10.0) in (10, 11) and h.bin_of(5000.0) == 31
    lo, hi = h.bin_bounds(11)
    assert hi / lo == pytest.approx(10 ** 0.1)


def _allocated_delta(fn, n: int) -> int:
    fn(100)  # warm up (caches, first-time attribute creation)
    gc.collect()
    gc.disable()
    try:
        before = sys.getallocatedblocks()
        fn(n)
        after = sys.getallocatedblocks()
    finally:
        gc.enable()
    return after - before


def test_record_allocates_nothing():
    stats = TimingStats(0.001)

    def records(n):
        rec = stats.record
        for i in range(n):
            rec(i * 1e-8, 1e-6, 2e-6 + i * 1e-12, 3e-6, i & 1)

    assert _allocated_delta(records, 10000) < 50
    assert stats.ticks == 10100


def test_clock_wait_allocates_nothing():
    ft = FakeTime()
    clock = FixedRateClock(0.001, clock=ft.clock, sleep=ft.sleep)
    stats = TimingStats(0.001)

    def waits(n):
        for _ in range(n):
            stats.record_tick(clock.wait(), 1e-6, 1e-6, 1e-6)

    assert _allocated_delta(waits, 10000) < 50


# ---------------------------------------------------------------------------- rt set-up


def _in_thread(fn):
    out = []
    th = threading.Thread(target=lambda: out.append(fn()))
    th.start()
    th.join(10)
    assert out, "the thread raised or hung"
    return out[0]


def test_setup_realtime_applies_to_calling_thread_only():
    main_policy = os.sched_getscheduler(0)

    def body():
        report = setup_realtime(priority=10, lock_memory=False, timer_slack_ns=1)
        return report, os.sched_getscheduler(0), threading.get_native_id()

    report, policy, tid = _in_thread(body)
    assert isinstance(report, RtReport)
    assert report.thread_id == tid
    line = report.describe()
    assert "\n" not in line and line.startswith("rt: ")
    if report.fifo_priority is not None:
        assert report.fifo_priority == 10 and policy == os.SCHED_FIFO
        assert "SCHED_FIFO 10" in line
    else:
        assert policy != os.SCHED_FIFO and any("SCHED_FIFO" in r for r in report.reasons)
    assert os.sched_getscheduler(0) == main_policy != os.SCHED_FIFO
    assert report.timer_slack_ns is not None


def test_setup_realtime_bad_arguments_reported_not_raised():
    report = _in_thread(lambda: setup_realtime(priority=500, lock_memory=False, timer_slack_ns=0))
    assert report.fifo_priority is None
    assert any("outside" in r for r in report.reasons)
    assert any("timer slack" in r for r in report.reasons)
    report = _in_thread(lambda: setup_realtime(priority="high", lock_memory=False))  # type: ignore[arg-type]
    assert report.fifo_priority is None and not report.complete


_CHILD = r"""
import json, os, resource, sys, threading
from tmrctl.firmware.runtime.realtime import setup_realtime
if sys.argv[1] == "unprivileged":
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (65536, 65536))
    if os.geteuid() == 0:
        os.setgroups([]); os.setgid(65534); os.setuid(65534)
out = []
th = threading.Thread(target=lambda: out.append(setup_realtime(80, True, 1, 0)))
th.start(); th.join()
r = out[0]
print(json.dumps({"fifo": r.fifo_priority, "locked": r.memory_locked, "reasons": r.reasons,
                  "cpu_latency": r.cpu_latency_us,
                  "line": r.describe(), "root": os.geteuid() == 0}))
"""


def _child(mode: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, mode], capture_output=True, text=True, timeout=30
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_setup_realtime_without_privileges_reports_why():
    r = _child("unprivileged")
    assert r["fifo"] is None and r["locked"] is False
    text = " ".join(r["reasons"])
    assert "EPERM" in text and "CAP_SYS_NICE" in text and "LimitRTPRIO" in text
    assert "CAP_IPC_LOCK" in text and "RLIMIT_MEMLOCK" in text
    assert "SCHED_OTHER" in r["line"] and "memory NOT locked" in r["line"]
    if r["root"]:  # dropped to nobody: the PM QoS device is root's
        assert r["cpu_latency"] is None
        assert "/dev/cpu_dma_latency not writable (EACCES)" in text


def test_setup_realtime_with_privileges_gets_everything():
    r = _child("as-is")
    if os.geteuid() == 0:  # CI and the robot service (capabilities) have the rights
        assert r["fifo"] == 80 and r["locked"] is True, r
        assert r["cpu_latency"] == 0 and "CPU wake-up latency <= 0 us" in r["line"]
        assert r["reasons"] == []
    else:
        assert r["fifo"] is None or r["fifo"] == 80
        assert r["locked"] or any("memory not locked" in x for x in r["reasons"])


_LATENCY_CHILD = r"""
import json, os, sys
from tmrctl.firmware.runtime.realtime import release_cpu_latency, setup_realtime

def now():  # the kernel's effective request, over every holder (an s32)
    fd = os.open("/dev/cpu_dma_latency", os.O_RDONLY)
    try:
        return int.from_bytes(os.read(fd, 4), sys.byteorder, signed=True)
    finally:
        os.close(fd)

before = now()
r = setup_realtime(None, False, None, 7)
held = now()
again = setup_realtime(None, False, None, 9)  # replaces this process's request
held9 = now()
release_cpu_latency()
print(json.dumps({"before": before, "held": held, "held9": held9, "after": now(),
                  "got": [r.cpu_latency_us, again.cpu_latency_us],
                  "reasons": r.reasons + again.reasons}))
"""


def test_cpu_latency_request_is_held_and_released():
    # the request is the kernel's (PM QoS): read back through the device, over every
    # holder; this test's own is 7 us, then 9 us, then none
    if not os.access("/dev/cpu_dma_latency", os.R_OK | os.W_OK):
        r = setup_realtime(None, False, None, 0)
        assert r.cpu_latency_us is None and any("cpu_dma_latency" in x for x in r.reasons)
        return
    proc = subprocess.run([sys.executable, "-c", _LATENCY_CHILD], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["got"] == [7, 9] and r["reasons"] == []
    assert r["held"] == min(7, r["before"]) and r["held9"] == min(9, r["before"])
    assert r["after"] == r["before"] and r["before"] > 9


def test_cpu_latency_bad_values_reported_not_raised():
    for bad in (-1, True, "0", 2.5):
        r = setup_realtime(None, False, None, bad)  # type: ignore[arg-type]
        assert r.cpu_latency_us is None
        assert any("CPU latency" in x and "invalid" in x for x in r.reasons), bad


def test_freeze_gc():
    try:
        frozen = freeze_gc()
        assert frozen > 1000 and gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()


# ------------------------------------------------------------------ CPU pinning


def test_pin_to_cpu_pins_another_process_and_reports_what_it_cannot():
    from tmrctl.firmware.runtime.realtime import pin_to_cpu

    cpus = sorted(os.sched_getaffinity(0))
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert pin_to_cpu(-1, child.pid) == "CPU affinity unchanged"
        assert os.sched_getaffinity(child.pid) == set(cpus)
        assert pin_to_cpu(cpus[-1], child.pid) == f"pinned to CPU {cpus[-1]}"
        assert os.sched_getaffinity(child.pid) == {cpus[-1]}
        # a CPU the machine does not offer: said, not raised, affinity kept
        msg = pin_to_cpu(1023, child.pid)
        assert "not one of the CPUs" in msg and os.sched_getaffinity(child.pid) == {
            cpus[-1]}
        # a child of a pinned process may go where its parent could (allowed=)
        assert pin_to_cpu(cpus[0], child.pid, allowed=set(cpus)) == f"pinned to CPU {cpus[0]}"
        assert os.sched_getaffinity(child.pid) == {cpus[0]}
        assert "cannot read" in pin_to_cpu(0, 2**22 + 12345)  # no such process
    finally:
        child.kill()
        child.wait()


def test_cpu_config_keys_validated():
    from tmrctl.firmware import config

    cfg = config.load(overrides=["service.cpu=0", "service.recorder_cpu=1"])
    assert cfg.service.cpu == 0 and cfg.service.recorder_cpu == 1
    with pytest.raises(config.ConfigError, match=r"service\.cpu.*\[-1, 1023\]"):
        config.load(overrides=["service.cpu=-2"])


# ------------------------------------------------------------- children die with parent


def _gone(pid: int, timeout_s: float) -> bool:
    from tmrctl.hil.peers.plc.s7 import process_state

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process_state(pid) in ("Z", ""):  # dead (maybe not yet reaped), or gone
            return True
        time.sleep(0.02)
    return False


def test_a_plc_peer_process_dies_with_the_process_that_started_it():
    # the starter prints the peer's pid, then is SIGKILLed (no cleanup runs)
    starter = subprocess.Popen(
        [sys.executable, "-c", "import time\n"
         "from tmrctl.hil.peers.plc.s7 import PeerProcess\n"
         "p = PeerProcess('s7')\nprint(p.proc.pid, flush=True)\ntime.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        peer_pid = int(starter.stdout.readline())
        assert not _gone(peer_pid, 0.3)  # it runs while its starter does
        starter.kill()
        starter.wait()
        assert _gone(peer_pid, 5.0), "the PLC peer outlived its starter"
    finally:
        starter.kill()
        starter.wait()


def test_die_with_parent_signals_a_child_whose_parent_is_already_gone(monkeypatch):
    from tmrctl.firmware.runtime.realtime import die_with_parent

    # a hook made for another parent: to the child its parent is already gone
    monkeypatch.setattr(os, "getpid", lambda: 2**22 + 7)
    hook = die_with_parent(signal.SIGTERM)
    monkeypatch.undo()
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                             preexec_fn=hook)
    try:
        assert child.wait(5) == -signal.SIGTERM
    finally:
        child.kill()
        child.wait()
