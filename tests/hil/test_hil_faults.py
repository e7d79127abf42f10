"""Fault injection on the HIL bench: the supervisor's reaction to each fault of `tmrctl demo
--fault`, checked against the safety rules of the loop service (issue 3, "Safety").

Each run is the real bench and the unchanged service as two processes (mostly lockstep,
short laps with the fault at bench t = 4 s; real time for the faults about real-time
behaviour). Runs are cached per module so that one run serves every check on it. Every
test also checks the two global rules: no fault leaves a torque command standing (the
commands in the service's log and the torque the bench's drives deliver), and no fault
loses the log.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tmrctl.firmware import config
from tmrctl.firmware.io.telemetry import FLAG_RUNNING, STATE_CODE
from tmrctl.firmware.safety.supervisor import SafetyLimits, State
from tmrctl.host.demo import run_demo
from tmrctl.host.log.mcap_log import iter_messages
from tmrctl.host.log.scan import TruncatedLogWarning

T_FAULT = 4.0  # bench seconds; the service autostarts the lap at about 0.25 s
DURATION = 8.0  # lap length; the lockstep bench runs 3 s longer (the aftermath is seen)
CFG = config.load()
PERIOD = 1.0 / CFG.controller.inner_rate
STALE_TICKS = CFG.safety.encoder_stale_ticks
GNSS_TIMEOUT = CFG.safety.gnss_degraded_timeout
GNSS_MAX_AGE = SafetyLimits().gnss_max_age_s
GNSS_LATENCY = CFG.sensors.gnss_latency
STOP_DECEL = CFG.safety.controlled_stop_decel
WATCHDOG = CFG.plc.watchdog
LINK_GRACE = CFG.plc.link_grace
CODE_STATE = {v: k for k, v in STATE_CODE.items()}
ZERO_TORQUE_STATES = {State.STARTING, State.DISARMED, State.ARMED, State.SAFE_STOP,
                      State.FAULT}
TORQUE_LAG_S = 0.05  # the drives' torque lag (2 ms) decays to nothing well within this
RT_MARGIN_S = 0.25  # real time: the VM stalls up to ~70 ms; generous, still << 1 s faults
TRACKING_LIMIT = 0.05
REALTIME_ATTEMPTS = 2


@dataclass
class Run:
    """One bench run: metrics, service summary, every logged tick, the bench's truth."""

    lockstep: bool
    m: dict[str, Any]
    summ: dict[str, Any]
    ticks: np.ndarray  # columns t, T_l, T_r, supervisor code, flags, x, y (the estimate)
    truth: dict[str, np.ndarray]
    sig: dict[str, np.ndarray]
    offset: float  # bench time = service time + offset
    log_events: list[dict[str, Any]]

    @property
    def events(self) -> list[dict[str, Any]]:
        return self.summ["events"]

    def bench_t(self, t_svc: float) -> float:
        return t_svc + self.offset

    def to(self, state: str) -> list[dict[str, Any]]:
        """The transitions into ``state`` (not the phases of a controlled stop)."""
        return [e for e in self.events if e["to"] == state and e["from"] != state]

    def stopped_before(self, t_bench: float) -> bool:
        """A stop (other than the lap's end) before bench time ``t_bench``."""
        return any(e["to"] in ("SAFE_STOP", "CONTROLLED_STOP", "FAULT")
                   and self.bench_t(e["t"]) < t_bench for e in self.events)

    def final_state(self) -> State:
        return CODE_STATE[int(self.ticks[-1, 3])]

    def truth_torque(self) -> tuple[np.ndarray, np.ndarray]:
        """(bench t, |T| delivered by the drives)."""
        tr = self.truth
        return tr["t"], np.maximum(np.abs(tr["T_l"]), np.abs(tr["T_r"]))

    def running_bench_t(self) -> np.ndarray:
        """Bench time of each sample of ``sig`` (the running ticks)."""
        t0 = self.ticks[self.ticks[:, 4].astype(int) & FLAG_RUNNING > 0, 0][0]
        return self.sig["t"] + t0 + self.offset

    def tracking_error(self, t0: float, t1: float) -> float:
        """Max true tracking error (m) over bench times [t0, t1]."""
        s, tb = self.sig, self.running_bench_t()
        w = (tb >= t0) & (tb <= t1)
        assert w.sum() > 0.5 * (t1 - t0) / PERIOD, "the robot was not driving then"
        return float(np.hypot(s["x_true"] - s["x_d"], s["y_true"] - s["y_d"])[w].max())

    def estimate_error(self, t0: float, t1: float) -> float:
        """Max distance (m) of the service's position estimate from the truth."""
        s, tb = self.sig, self.running_bench_t()
        w = (tb >= t0) & (tb <= t1)
        return float(np.hypot(s["x"] - s["x_true"], s["y"] - s["y_true"])[w].max())

    def max_estimate_step(self) -> float:
        """Largest tick-to-tick step (m) of the position estimate while driving."""
        s = self.sig
        return float(np.hypot(np.diff(s["x"]), np.diff(s["y"])).max())


_RUNS: dict[tuple[Any, ...], Run] = {}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """bench(*faults, lockstep=True) -> Run, cached for the module."""
    root = tmp_path_factory.mktemp("faults")

    def get(*faults: str, lockstep: bool = True, duration: float = DURATION) -> Run:
        key = (faults, lockstep, duration)
        if key not in _RUNS:
            name = "_".join(f.replace("@", "-").replace(":", "-") for f in faults)
            for attempt in range(1 if lockstep else REALTIME_ATTEMPTS):
                out = root / f"{name}-{'ls' if lockstep else 'rt'}-{attempt}"
                run = _run(out, faults, lockstep, duration)
                if not run.stopped_before(T_FAULT):
                    break
                # real time on a shared 2-core VM: a stall of the bench or the service
                # before the fault (a stale encoder, a PLC timeout) stopped the robot, so
                # the fault's reaction cannot be seen; the run is repeated once
            _RUNS[key] = run
        return _RUNS[key]

    yield get
    _RUNS.clear()


def _run(out: Path, faults: tuple[str, ...], lockstep: bool, duration: float) -> Run:
    sets = [f"sim.duration={duration}"]
    cfg = config.load(overrides=sets)
    m = run_demo(cfg, out, lockstep, list(faults), sets, quiet=True)
    summ = json.loads((out / "hil" / "service_summary.json").read_text())
    files = sorted((out / "logs").glob("*.mcap"))
    rows, log_events = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedLogWarning)  # a complete, readable log
        for topic, _s, _t, msg in iter_messages(files, topics=["/tick", "/events"]):
            if topic == "/tick":
                rows.append((msg["t"], msg["T_l"], msg["T_r"], msg["supervisor"], msg["flags"],
                             msg["x"], msg["y"]))
            elif msg["kind"] == "state":
                log_events.append(msg)
    truth = dict(np.load(out / "hil" / "truth.npz"))
    offset = 0.0 if summ["lockstep"] else float(summ["t0_clock"]) - float(
        truth["t0_monotonic"])
    sig = m.pop("_signals")
    return Run(lockstep, m, summ, np.asarray(rows, dtype=float), truth, sig, offset, log_events)


# --------------------------------------------------------------------------- the global rules
def assert_no_standing_torque_and_complete_log(run: Run) -> None:
    """No torque command stands after a stop; the log holds every tick and event."""
    # the log: nothing dropped, every tick and every transition recorded, readable to the end
    assert run.m["log_dropped"] == 0
    assert len(run.ticks) == run.summ["timing"]["ticks"]
    assert [(e["from"], e["to"]) for e in run.log_events] == [
        (e["from"], e["to"]) for e in run.events]
    # the commands: zero in every zero-torque state, and the run ends in one
    tk = run.ticks
    zero_state = np.array([CODE_STATE[int(c)] in ZERO_TORQUE_STATES for c in tk[:, 3]])
    cmd = np.maximum(np.abs(tk[:, 1]), np.abs(tk[:, 2]))
    assert np.all(cmd[zero_state] == 0.0), "a torque command in a zero-torque state"
    assert run.final_state() in ZERO_TORQUE_STATES and cmd[-1] == 0.0
    # the drives: after each stop the delivered torque goes to zero and stays zero until
    # the robot is started again
    t_b, torque = run.truth_torque()
    margin = TORQUE_LAG_S + (0.0 if run.lockstep else RT_MARGIN_S)
    starts = [run.bench_t(e["t"]) for e in run.to("RUNNING")]
    stops = [run.bench_t(e["t"]) for e in run.events
             if State(e["to"]) in ZERO_TORQUE_STATES
             and e["from"] in ("RUNNING", "DEGRADED", "CONTROLLED_STOP")]
    assert stops, "the run never stopped"
    for t_stop in stops:
        t_next = min([t for t in starts if t > t_stop], default=math.inf)
        w = (t_b >= t_stop + margin) & (t_b < t_next)
        assert w.any() and torque[w].max() < 1e-3, (
            f"torque {torque[w].max():.3f} N m standing after the stop at {t_stop:.3f} s")


def normal_end(run: Run) -> None:
    """The lap ran to its end: no stop but the trajectory's own."""
    stops = [e for e in run.events if e["to"] in ("CONTROLLED_STOP", "SAFE_STOP", "FAULT")
             and e["from"] != e["to"]]  # not the phases of a controlled stop
    assert [e["reason"] for e in stops] == ["trajectory done"], stops
    assert run.final_state() is State.ARMED
    assert not run.m["diverged"]


def degraded_spells(run: Run) -> list[tuple[float, float]]:
    """(start, end) of each DEGRADED spell, bench time (end inf if never left)."""
    out, start = [], None
    for e in run.events:
        if e["to"] == "DEGRADED":
            start = run.bench_t(e["t"])
        elif e["from"] == "DEGRADED" and start is not None:
            out.append((start, run.bench_t(e["t"])))
            start = None
    if start is not None:
        out.append((start, math.inf))
    return out


def cs_speed(run: Run, cs: dict[str, Any]) -> float:
    """True hull speed (m/s) at a controlled stop's start."""
    tr = run.truth
    i = int(np.searchsorted(tr["t"], run.bench_t(cs["t"])))
    return math.hypot(tr["x_true"][i + 1] - tr["x_true"][i],
                      tr["y_true"][i + 1] - tr["y_true"][i]) / (
        tr["t"][i + 1] - tr["t"][i])


# --------------------------------------------------------------------------- GNSS
def test_gnss_silence_of_1s_continues_on_odometry_and_recovers(bench):
    run = bench(f"gnss-silence@{T_FAULT}:1")
    normal_end(run)
    (d0, d1), = degraded_spells(run)
    # lost once the newest fix is older than the allowed age; back with the first new fix
    assert T_FAULT < d0 <= T_FAULT + GNSS_MAX_AGE + GNSS_LATENCY + 0.1
    assert T_FAULT + 1.0 <= d1 <= T_FAULT + 1.0 + GNSS_LATENCY + 0.15
    assert d1 - d0 < GNSS_TIMEOUT
    assert "recovered" in run.to("RUNNING")[-1]["reason"]
    assert [f["state"] for f in run.m["faults"]] == ["DEGRADED"]
    assert run.tracking_error(T_FAULT, T_FAULT + 2.0) < TRACKING_LIMIT
    assert_no_standing_torque_and_complete_log(run)


def test_gnss_silence_of_5s_ends_in_a_controlled_stop_after_the_degraded_timeout(bench):
    run = bench(f"gnss-silence@{T_FAULT}:5")
    (d0, d1), = degraded_spells(run)
    assert T_FAULT < d0 <= T_FAULT + GNSS_MAX_AGE + GNSS_LATENCY + 0.1
    (cs,) = run.to("CONTROLLED_STOP")
    assert "GNSS degraded" in cs["reason"]
    # on odometry for exactly the configured time, not a tick more
    assert GNSS_TIMEOUT - 1e-6 <= d1 - d0 <= GNSS_TIMEOUT + PERIOD + 1e-6
    assert run.bench_t(cs["t"]) == pytest.approx(d1)
    # decelerating to standstill, brakes, disabled; then the robot stays disarmed: GNSS
    # returning at 9 s does not restart it (resume only when re-armed)
    (dis,) = run.to("DISARMED")[1:]
    assert dis["from"] == "CONTROLLED_STOP"
    v0 = float(cs_speed(run, cs))
    assert 0.3 < dis["t"] - cs["t"] <= v0 / STOP_DECEL + 0.3
    assert run.summ["stops"][0]["latency_s"] == pytest.approx(dis["t"] - cs["t"], abs=1e-9)
    assert run.events[-1] == dis and run.final_state() is State.DISARMED
    assert run.truth["t"][-1] > T_FAULT + 5.5  # the bench ran past the GNSS's return
    # odometry + gyro keep the robot near the path for those 2.5 s (measured 8 cm)
    assert run.tracking_error(T_FAULT, run.bench_t(cs["t"])) < 0.15
    assert_no_standing_torque_and_complete_log(run)


def test_gnss_jump_of_1m_is_rejected_and_tracking_stays_within_5cm(bench):
    run = bench(f"gnss-jump@{T_FAULT}:1")
    normal_end(run)
    est = run.summ["devices"]["estimator"]
    assert est["rejected"] >= 9  # the jumped fixes (10 at 10 Hz), refused by the gate
    # the estimate did not follow the outlier, so neither did the robot
    assert run.estimate_error(T_FAULT, T_FAULT + 3.0) < TRACKING_LIMIT
    assert run.tracking_error(T_FAULT, T_FAULT + 3.0) < TRACKING_LIMIT
    # rejected fixes are no position: at most a DEGRADED spell shorter than the timeout
    for d0, d1 in degraded_spells(run):
        assert d1 - d0 < GNSS_TIMEOUT
    assert_no_standing_torque_and_complete_log(run)


def test_gnss_garbage_and_bad_checksums_are_counted_and_ignored(bench):
    run = bench(f"gnss-garbage@{T_FAULT}:1")
    normal_end(run)
    gnss = run.summ["devices"]["gnss"]
    assert gnss["bad_checksum"] >= 30  # 4 sentences per epoch, 10 epochs
    assert gnss["garbage"] >= 5 and gnss["garbage_bytes"] >= 300
    assert gnss["reader_errors"] == 0 and gnss["port_lost"] == 0
    for d0, d1 in degraded_spells(run):  # no fix for 1 s: at most a short DEGRADED spell
        assert d1 - d0 < GNSS_TIMEOUT
    assert run.tracking_error(T_FAULT, T_FAULT + 2.0) < TRACKING_LIMIT
    assert_no_standing_torque_and_complete_log(run)


def test_gnss_float_is_acceptable_and_the_run_continues(bench):
    run = bench(f"gnss-float@{T_FAULT}:2")
    normal_end(run)
    assert run.to("DEGRADED") == [] and run.m["faults"] == []
    dev = run.summ["devices"]
    assert dev["estimator"]["fixes"] == dev["gnss"]["fixes"] > 50  # float fixes are used
    assert run.tracking_error(T_FAULT, T_FAULT + 2.5) < TRACKING_LIMIT
    assert_no_standing_torque_and_complete_log(run)


def test_gnss_single_for_3s_degrades_then_stops_after_the_timeout(bench):
    run = bench(f"gnss-single@{T_FAULT}:3")
    (d0, d1), = degraded_spells(run)
    (deg,) = run.to("DEGRADED")
    assert "quality single" in deg["reason"]
    assert T_FAULT < d0 <= T_FAULT + GNSS_LATENCY + 0.1  # the first single fix degrades
    (cs,) = run.to("CONTROLLED_STOP")
    assert "GNSS degraded" in cs["reason"]
    assert GNSS_TIMEOUT - 1e-6 <= d1 - d0 <= GNSS_TIMEOUT + PERIOD + 1e-6
    assert run.final_state() is State.DISARMED  # RTK back at 7 s: stays disarmed
    assert run.to("RUNNING")[-1]["t"] < cs["t"]
    assert_no_standing_torque_and_complete_log(run)


# --------------------------------------------------------------------------- PLC
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_plc_killed_zero_torque_fault_reconnect_still_disarmed(bench, lockstep):
    run = bench(f"plc-kill@{T_FAULT}:1", lockstep=lockstep)
    margin = 0.0 if lockstep else RT_MARGIN_S
    # the drives deliver zero torque within the PLC's watchdog time of the crash
    t_b, torque = run.truth_torque()
    after = t_b >= T_FAULT + WATCHDOG + margin
    assert torque[(t_b > T_FAULT - 0.1) & (t_b < T_FAULT)].max() > 0.1  # it was driving
    assert torque[after].max() < 1e-3
    # the service: FAULT once the link has been gone for link_grace
    first = next(e for e in run.events if e["to"] in ("SAFE_STOP", "CONTROLLED_STOP", "FAULT"))
    assert first["to"] == "FAULT" and "PLC link lost" in first["reason"]
    t_f = run.bench_t(first["t"])
    assert T_FAULT <= t_f <= T_FAULT + LINK_GRACE + 2 * PERIOD + margin
    # reconnected after the restart at 5 s, and still not driving: FAULT is latched
    plc = run.summ["devices"]["plc"]
    assert plc["connects"] >= 2 and plc["connect_failures"] >= 1
    assert run.events[-1] is first and run.final_state() is State.FAULT
    assert run.truth["t"][-1] > T_FAULT + 3.0
    tk = run.ticks
    late = tk[:, 0] >= first["t"]
    assert np.all(tk[late, 1] == 0.0) and np.all(tk[late, 2] == 0.0)
    assert_no_standing_torque_and_complete_log(run)
    # the CPU latency request: held in real time, never in lockstep (no deadline there)
    rt = run.summ["realtime"]
    assert rt.startswith("rt: ")
    held = "CPU wake-up latency <= 0 us" in rt
    assert held == (not lockstep and os.access("/dev/cpu_dma_latency", os.W_OK)), rt


def test_plc_answering_slowly_real_time_faults_and_the_watchdog_cuts_torque(bench):
    """30 ms answers against the I/O timeout (plc.timeout, 10 ms): no exchange works, so
    after link_grace the link counts as lost -> FAULT; the PLC's own watchdog zeroes the
    drives since no command with a new life counter gets through. FAULT stays latched."""
    run = bench(f"plc-slow@{T_FAULT}:1", lockstep=False)
    assert CFG.plc.timeout < 0.03  # else slow answers are merely slow
    stops = [e for e in run.events if e["to"] in ("SAFE_STOP", "CONTROLLED_STOP", "FAULT")]
    first = next(e for e in stops if e["to"] == "FAULT")
    assert "PLC link lost" in first["reason"]
    t_f = run.bench_t(first["t"])
    assert T_FAULT <= t_f <= T_FAULT + LINK_GRACE + RT_MARGIN_S
    # each timed-out request holds the loop for plc.timeout (10 ms); with a VM stall on
    # top the encoder data can go stale first (seen once in a CI run): a safe stop for
    # stale encoders (or for a loop stall beyond safety.loop_stall_limit) just before,
    # inside the fault, is the only other reaction allowed
    for e in stops[:stops.index(first)]:
        assert e["to"] == "SAFE_STOP" and ("encoder data stale" in e["reason"]
                                           or "loop stall" in e["reason"]), e
        assert T_FAULT <= run.bench_t(e["t"]) <= t_f
    t_b, torque = run.truth_torque()
    assert torque[(t_b > T_FAULT - 0.1) & (t_b < T_FAULT)].max() > 0.1
    assert torque[t_b >= T_FAULT + WATCHDOG + RT_MARGIN_S].max() < 1e-3
    plc = run.summ["devices"]["plc"]
    assert plc["errors"] >= 1 and plc["connects"] >= 2  # timed out, reconnected afterwards
    assert run.events[-1] is first and run.final_state() is State.FAULT
    assert_no_standing_torque_and_complete_log(run)


# --------------------------------------------------------------------------- e-stop, CAN
def test_estop_safe_stop_within_3_inner_ticks_and_latched_after_release(bench):
    run = bench(f"estop@{T_FAULT}:1")
    (ss,) = run.to("SAFE_STOP")
    assert "e-stop" in ss["reason"]
    assert T_FAULT <= ss["t"] <= T_FAULT + 3 * PERIOD + 1e-9  # lockstep: simulated time
    (stop,) = run.summ["stops"]
    assert stop["latency_s"] <= 3 * PERIOD + 1e-9
    assert run.m["safe_stop_latency_ms"][0] <= 3 * PERIOD * 1e3 + 1e-6
    tk = run.ticks
    zero = tk[(tk[:, 0] >= T_FAULT) & (tk[:, 1] == 0.0) & (tk[:, 2] == 0.0), 0]
    assert zero[0] <= T_FAULT + 3 * PERIOD + 1e-9
    # released at 5 s: latched in SAFE_STOP (re-arm needed), torque zero to the end
    assert run.events[-1] == ss and run.final_state() is State.SAFE_STOP
    assert_no_standing_torque_and_complete_log(run)


def test_can_silence_safe_stop_within_3_ticks_of_the_staleness_limit(bench):
    run = bench(f"can-silence@{T_FAULT}:0.5")
    (ss,) = run.to("SAFE_STOP")
    assert "encoder data stale" in ss["reason"]
    (stop,) = run.summ["stops"]
    limit = STALE_TICKS * PERIOD
    # from the last fresh encoder sample to zero torque: past the limit, then <= 3 ticks
    assert limit < stop["latency_s"] <= limit + 3 * PERIOD + 1e-9
    assert stop["t_trigger"] < T_FAULT <= stop["t_zero"]
    assert run.events[-1] == ss and run.final_state() is State.SAFE_STOP  # CAN back: latched
    assert_no_standing_torque_and_complete_log(run)


# --------------------------------------------------------------------------- encoders
@pytest.mark.parametrize("fault,counter,least", [("encoder-loss", "lost", 200),
                                                 ("encoder-dup", "duplicates", 400)])
def test_encoder_frames_lost_or_duplicated_give_no_false_motion(bench, fault, counter, least):
    """Every other cycle lost (data at most 2 ticks old, under the 3-tick limit) or every
    cycle twice: counted, no stop, no motion that did not happen."""
    run = bench(f"{fault}@{T_FAULT}:1")
    enc = run.summ["devices"]["encoder"]
    assert enc[counter] >= least
    assert enc["card_resets"] == 0 and enc["bad_frames"] == 0
    normal_end(run)
    assert run.estimate_error(T_FAULT, T_FAULT + 2.0) < TRACKING_LIMIT
    assert run.tracking_error(T_FAULT, T_FAULT + 2.0) < TRACKING_LIMIT
    assert run.max_estimate_step() < 0.01  # 1 m/s is 2 mm per tick
    assert_no_standing_torque_and_complete_log(run)


def test_counter_wrap_gives_no_jump_in_the_estimate(bench):
    run = bench("counter-wrap@0:100")
    # the card starts 2000 counts below the signed 32-bit wrap: both tracks cross it
    k = CFG.robot.counts_per_rev / (2 * math.pi)
    for side in ("theta_l", "theta_r"):
        assert run.truth[side].max() * k > 2000 + 100
    normal_end(run)
    assert run.max_estimate_step() < 0.01
    assert run.summ["devices"]["encoder"]["card_resets"] == 0
    assert run.estimate_error(3.0, DURATION) < TRACKING_LIMIT  # after the start transient
    assert run.m["ss_rms"] <= 0.02 and run.m["ss_max"] <= TRACKING_LIMIT
    assert_no_standing_torque_and_complete_log(run)
