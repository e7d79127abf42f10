"""Supervisor rules with simulated time: step() at 500 Hz with synthetic inputs."""

from __future__ import annotations

import math
import statistics
import time

import pytest

from tmrctl.firmware.devices.gnss.quality import Quality, from_gga
from tmrctl.firmware.safety.supervisor import (
    Mode,
    SafetyLimits,
    State,
    StopPhase,
    Supervisor,
    SupervisorInputs,
)

DT = 0.002  # 500 Hz


class Sim:
    """A supervisor fed by a synthetic robot: encoders every tick, GNSS at 10 Hz."""

    def __init__(self, limits: SafetyLimits | None = None) -> None:
        # a standstill hold of (almost) nothing, and a robot that stops at once outside a
        # controlled stop, so the rules other than standstill are seen without waiting
        self.sup = Supervisor(limits or SafetyLimits(standstill_hold_s=1e-9))
        self.inp = SupervisorInputs()
        self.inp.inner_period_s = DT
        self.inp.plc_link_up = True
        self.inp.plc_drive_ready = True
        self.inp.gnss_quality = Quality.FIXED
        self.inp.gnss_age_s = 0.0
        self.k = 0
        self.t = 0.0
        self.encoder_alive = True
        self.gnss_alive = True
        self.trace: list[tuple[float, State, Mode, float]] = []
        # a synthetic robot: cruise speed while RUN, the limits' deceleration while
        # RAMP_DOWN, at once otherwise; the PLC's brakes follow the release flag
        self.cruise = 1.0
        self.v = 0.0

    def tick(self):
        self.k += 1
        self.t = self.k * DT
        inp = self.inp
        if self.encoder_alive:
            inp.encoder_age_s = 0.0003
        else:
            inp.encoder_age_s += DT
        if self.gnss_alive:
            inp.gnss_age_s = (self.k % 50) * DT  # a fix every 0.1 s
        else:
            inp.gnss_age_s += DT
        mode = self.sup.output.mode
        if mode is Mode.RUN:
            self.v = self.cruise
        else:
            a = self.sup.limits.controlled_stop_decel if mode is Mode.RAMP_DOWN else math.inf
            self.v = max(0.0, self.v - a * DT)
        inp.track_speed_mps = self.v
        inp.brake_engaged = not self.sup.output.brake_release
        inp.loop_gap_s = DT
        out = self.sup.step(self.t, inp)
        self.trace.append((self.t, self.sup.state, out.mode, out.torque_scale))
        return out

    def run(self, seconds: float):
        out = None
        for _ in range(round(seconds / DT)):
            out = self.tick()
        return out

    def run_until(self, pred, max_s: float = 10.0) -> float:
        """Tick until pred(sim) is true; return the time it took."""
        t0 = self.t
        for _ in range(round(max_s / DT)):
            self.tick()
            if pred(self):
                return self.t - t0
        raise AssertionError(f"condition not reached in {max_s} s; state {self.sup.state}")

    def running(self) -> Sim:
        self.run(0.05)
        assert self.sup.state is State.DISARMED
        assert self.sup.arm() == (True, "armed")
        self.tick()
        ok, msg = self.sup.start()
        assert ok, msg
        self.tick()
        assert self.sup.state is State.RUNNING
        return self


def stop_time(sim: Sim) -> float:
    """Decelerating from cruise to the standstill speed (the hold is ~0 in Sim)."""
    lim = sim.sup.limits
    return (sim.cruise - lim.standstill_speed_mps) / lim.controlled_stop_decel


def test_starting_until_first_encoder_and_plc_status():
    sim = Sim()
    sim.inp.plc_link_up = False
    sim.run(0.1)
    assert sim.sup.state is State.STARTING
    assert sim.sup.output.mode is Mode.ZERO_TORQUE and not sim.sup.output.enable
    assert sim.sup.arm()[0] is False
    sim.inp.plc_link_up = True
    sim.encoder_alive = False
    sim.inp.encoder_age_s = math.inf
    sim.run(0.1)
    assert sim.sup.state is State.STARTING
    sim.encoder_alive = True
    sim.tick()
    assert sim.sup.state is State.DISARMED
    (ev,) = sim.sup.drain_events()
    assert (ev.from_state, ev.to_state) == (State.STARTING, State.DISARMED)
    assert "encoder" in ev.reason and "PLC" in ev.reason


def test_stale_encoders_zero_torque_within_stale_ticks_plus_one():
    sim = Sim().running()
    n = sim.sup.limits.encoder_stale_ticks
    sim.encoder_alive = False
    ticks = 0
    while sim.sup.output.mode is not Mode.ZERO_TORQUE:
        sim.tick()
        ticks += 1
        assert ticks <= n + 1
    assert ticks == n + 1  # n missed ticks are tolerated, one more trips
    assert sim.sup.state is State.SAFE_STOP
    assert not sim.sup.output.enable and sim.sup.output.torque_scale == 0.0
    assert "encoder data stale" in sim.sup.output.reason
    rec = sim.sup.stops[-1]
    assert rec.latency_s == pytest.approx((n + 1) * DT + 0.0003, abs=1e-6)
    # latched: fresh data alone does not resume
    sim.encoder_alive = True
    sim.run(0.1)
    assert sim.sup.state is State.SAFE_STOP
    assert sim.sup.start()[0] is False
    assert sim.sup.arm()[0] is True


def test_encoder_gap_shorter_than_limit_keeps_running():
    sim = Sim().running()
    sim.encoder_alive = False
    for _ in range(sim.sup.limits.encoder_stale_ticks):
        sim.tick()
    sim.encoder_alive = True
    sim.run(0.1)
    assert sim.sup.state is State.RUNNING


def test_nan_encoder_age_counts_as_stale():
    sim = Sim().running()
    sim.encoder_alive = False
    sim.inp.encoder_age_s = math.nan
    sim.tick()
    assert sim.sup.state is State.SAFE_STOP


def test_gnss_quality_is_ranked_worst_to_best_and_bad_input_is_no_fix():
    assert Quality.FIXED > Quality.FLOAT > Quality.DGPS > Quality.SINGLE > Quality.NONE
    assert [from_gga(c) for c in (0, 1, 2, 3, 4, 5, 6, 7, 8, 99)] == [
        Quality.NONE, Quality.SINGLE, Quality.DGPS, Quality.NONE, Quality.FIXED,
        Quality.FLOAT, Quality.NONE, Quality.NONE, Quality.NONE, Quality.NONE]
    for bad in ("4", 4.0, 99, -1, None):  # a garbled input is judged as no fix
        sim = Sim().running()
        sim.inp.gnss_quality = bad
        sim.run(0.05)
        assert sim.sup.state is State.DEGRADED, bad


def test_gnss_loss_of_one_second_continues_and_recovers():
    sim = Sim().running()
    sim.gnss_alive = False
    sim.inp.gnss_quality = Quality.NONE
    start = len(sim.trace)
    sim.run(1.0)
    assert sim.sup.state is State.DEGRADED
    sim.gnss_alive = True
    sim.inp.gnss_quality = Quality.FIXED
    sim.run(0.2)
    assert sim.sup.state is State.RUNNING
    modes = {m for _, _, m, _ in sim.trace[start:]}
    assert modes == {Mode.RUN}  # it drove on odometry + gyro throughout
    states = [e.to_state for e in sim.sup.drain_events()]
    assert states[-2:] == [State.DEGRADED, State.RUNNING]


def test_gnss_below_float_is_degraded_float_is_not():
    sim = Sim().running()
    sim.inp.gnss_quality = Quality.FLOAT
    sim.run(0.5)
    assert sim.sup.state is State.RUNNING
    sim.inp.gnss_quality = Quality.DGPS
    sim.tick()
    assert sim.sup.state is State.DEGRADED
    assert "GNSS degraded" in sim.sup.output.reason


def test_gnss_loss_of_five_seconds_ramps_down_after_timeout_and_stays_stopped():
    sim = Sim().running()
    lim = sim.sup.limits
    t_loss = sim.t
    sim.gnss_alive = False
    sim.inp.gnss_quality = Quality.SINGLE
    # the fix goes stale after gnss_max_age_s at the latest; quality drops at once here
    took = sim.run_until(lambda s: s.sup.output.mode is Mode.RAMP_DOWN)
    assert took == pytest.approx(lim.gnss_degraded_timeout_s, abs=2 * DT)
    assert sim.sup.state is State.CONTROLLED_STOP
    assert "GNSS degraded" in sim.sup.output.reason
    # the stop: decelerating until standstill (brakes released), brakes, disabled
    took = sim.run_until(lambda s: s.sup.output.mode is not Mode.RAMP_DOWN)
    assert took == pytest.approx(stop_time(sim), abs=3 * DT)
    assert sim.sup.state is State.DISARMED and sim.sup.output.mode is Mode.ZERO_TORQUE
    sim.run(5.0 - (sim.t - t_loss))
    sim.gnss_alive = True
    sim.inp.gnss_quality = Quality.FIXED
    sim.run(0.5)
    assert sim.sup.state is State.DISARMED  # GNSS back: still stopped
    ok, msg = sim.sup.start()
    assert not ok and "not armed" in msg
    assert sim.sup.arm()[0]
    assert sim.sup.start()[0]
    sim.tick()
    assert sim.sup.state is State.RUNNING


def test_start_refused_with_degraded_gnss():
    sim = Sim()
    sim.run(0.01)
    sim.sup.arm()
    sim.inp.gnss_quality = Quality.SINGLE
    ok, msg = sim.sup.start()
    assert not ok and "GNSS" in msg
    assert sim.sup.state is State.ARMED


def test_plc_link_loss_fault_then_reset_and_rearm():
    sim = Sim().running()
    sim.inp.plc_link_up = False
    out = sim.tick()
    assert sim.sup.state is State.FAULT
    assert out.mode is Mode.ZERO_TORQUE and not out.enable
    assert "PLC link lost" in out.reason
    ok, msg = sim.sup.arm()
    assert not ok and "reset" in msg
    ok, msg = sim.sup.reset()
    assert not ok and "PLC link still down" in msg
    ok, msg = sim.sup.disarm()  # always accepted; torque already zero, still FAULT
    assert ok and "FAULT" in msg
    assert sim.sup.state is State.FAULT
    sim.run(0.5)
    sim.inp.plc_link_up = True
    sim.run(0.5)
    assert sim.sup.state is State.FAULT  # the link is back, still not driving
    assert sim.sup.output.mode is Mode.ZERO_TORQUE
    assert sim.sup.start()[0] is False
    assert sim.sup.arm()[0] is False  # FAULT needs the operator's reset first
    assert sim.sup.reset() == (True, "reset: DISARMED")
    assert sim.sup.state is State.DISARMED
    assert "reset by operator (was FAULT" in sim.sup.output.reason
    assert sim.sup.arm() == (True, "armed")
    sim.tick()
    assert sim.sup.state is State.ARMED and sim.sup.output.enable
    assert sim.sup.start()[0]
    sim.tick()
    assert sim.sup.state is State.RUNNING
    ok, msg = sim.sup.start()
    assert not ok and "already running" in msg and "not armed" not in msg


def test_reset_of_a_safe_stop_waits_for_the_estop_release():
    sim = Sim().running()
    sim.inp.plc_estop = True
    sim.tick()
    assert sim.sup.state is State.SAFE_STOP
    ok, msg = sim.sup.reset()
    assert not ok and "e-stop" in msg
    sim.inp.plc_estop = False
    sim.tick()
    assert sim.sup.reset()[0] and sim.sup.state is State.DISARMED
    assert sim.sup.reset() == (True, "nothing to reset (state DISARMED)")


def test_plc_link_loss_while_disarmed_is_a_fault_too():
    sim = Sim()
    sim.run(0.01)
    sim.inp.plc_link_up = False
    sim.tick()
    assert sim.sup.state is State.FAULT
    sim.inp.plc_link_up = True
    sim.tick()
    assert sim.sup.disarm()[0] is True
    assert sim.sup.state is State.DISARMED


def test_estop_safe_stop_same_tick_and_blocks_arming():
    sim = Sim().running()
    sim.inp.plc_estop = True
    out = sim.tick()
    assert sim.sup.state is State.SAFE_STOP
    assert out.mode is Mode.ZERO_TORQUE and not out.enable
    assert "e-stop" in out.reason
    assert sim.sup.stops[-1].latency_s == 0.0
    ok, msg = sim.sup.arm()
    assert not ok and "e-stop" in msg
    sim.inp.plc_estop = False
    sim.tick()
    assert sim.sup.arm()[0]


def test_estop_while_armed():
    sim = Sim()
    sim.run(0.01)
    sim.sup.arm()
    sim.inp.plc_estop = True
    sim.tick()
    assert sim.sup.state is State.SAFE_STOP
    assert not sim.sup.stops  # torque was already zero: no stop to time


@pytest.mark.parametrize("where", ["any_nan", "tracking_error"])
def test_nan_cuts_torque_at_once(where):
    sim = Sim().running()
    if where == "any_nan":
        sim.inp.any_nan = True
    else:
        sim.inp.tracking_error_m = math.nan
    out = sim.tick()
    assert sim.sup.state is State.SAFE_STOP
    assert out.mode is Mode.ZERO_TORQUE  # not a ramp: the torque itself may be NaN
    assert "NaN" in out.reason
    assert sim.sup.arm()[0] is False
    sim.inp.any_nan = False
    sim.inp.tracking_error_m = 0.0
    sim.tick()
    assert sim.sup.arm()[0] is True


def test_nan_during_controlled_stop_escalates():
    sim = Sim().running()
    sim.sup.stop()
    sim.run(0.1)
    assert sim.sup.output.mode is Mode.RAMP_DOWN
    sim.inp.any_nan = True
    sim.tick()
    assert sim.sup.state is State.SAFE_STOP and sim.sup.output.mode is Mode.ZERO_TORQUE
    rec = sim.sup.stops[-1]
    assert rec.reason == "stop requested by operator"  # timed from the first trigger
    assert rec.latency_s == pytest.approx(0.1 + DT, abs=1e-9)


def test_tracking_error_controlled_stop():
    sim = Sim().running()
    sim.inp.tracking_error_m = -0.95
    sim.run(0.2)
    assert sim.sup.state is State.RUNNING
    sim.inp.tracking_error_m = 1.2
    out = sim.tick()
    assert sim.sup.state is State.CONTROLLED_STOP and out.mode is Mode.RAMP_DOWN
    assert out.enable and out.torque_scale == 1.0
    assert "tracking error 1.200 m" in out.reason
    sim.inp.tracking_error_m = 0.0
    sim.run(0.25)
    assert sim.sup.output.mode is Mode.RAMP_DOWN and sim.sup.output.brake_release
    assert 0.7 < sim.v < 0.8  # decelerating at 1 m/s^2
    sim.run_until(lambda s: s.sup.output.mode is Mode.ZERO_TORQUE)
    assert sim.sup.state is State.DISARMED


def test_torque_saturation_longer_than_limit():
    sim = Sim().running()
    lim = sim.sup.limits.torque_saturation_limit_s
    # intermittent saturation restarts the clock
    for _ in range(3):
        sim.inp.torque_saturated = True
        sim.run(0.8 * lim)
        sim.inp.torque_saturated = False
        sim.tick()
    assert sim.sup.state is State.RUNNING
    sim.inp.torque_saturated = True
    took = sim.run_until(lambda s: s.sup.state is not State.RUNNING)
    assert lim < took <= lim + 3 * DT  # "longer than" the limit, by a tick or two
    assert sim.sup.state is State.CONTROLLED_STOP
    assert "torque saturated" in sim.sup.output.reason


def test_trajectory_done_ramps_to_armed():
    sim = Sim().running()
    sim.inp.trajectory_done = True
    sim.tick()
    assert sim.sup.state is State.CONTROLLED_STOP
    sim.run_until(lambda s: s.sup.state is not State.CONTROLLED_STOP)
    assert sim.sup.state is State.ARMED
    sim.inp.trajectory_done = False
    assert sim.sup.start()[0]


def test_operator_commands():
    sim = Sim()
    ok, msg = sim.sup.start()
    assert not ok and "not armed" in msg
    sim.run(0.01)
    ok, msg = sim.sup.start()
    assert not ok and "not armed" in msg and "DISARMED" in msg
    assert sim.sup.arm() == (True, "armed")
    assert sim.sup.arm() == (True, "already armed")
    assert sim.sup.output.enable and sim.sup.output.mode is Mode.ZERO_TORQUE
    assert sim.sup.start() == (True, "running")
    assert sim.sup.output.mode is Mode.RUN  # takes effect at once
    ok, msg = sim.sup.arm()
    assert not ok and "RUNNING" in msg
    sim.run(0.1)
    assert sim.sup.stop() == (True, "stopping")
    assert sim.sup.output.mode is Mode.RAMP_DOWN
    took = sim.run_until(lambda s: s.sup.state is State.DISARMED)
    assert took == pytest.approx(stop_time(sim), abs=3 * DT)
    assert sim.sup.output.mode is Mode.ZERO_TORQUE and not sim.sup.output.enable
    assert sim.sup.stop()[0] is True  # stopping a stopped robot is fine
    sim.sup.arm()
    sim.sup.start()
    sim.run(0.1)
    assert sim.sup.disarm() == (True, "disarmed")
    assert sim.sup.state is State.DISARMED
    assert sim.sup.output.mode is Mode.ZERO_TORQUE and not sim.sup.output.enable
    sim.tick()
    assert sim.sup.stops[-1].latency_s == pytest.approx(DT)  # command -> next tick's output
    assert sim.sup.disarm() == (True, "already disarmed")


def test_shutdown_ramps_down_then_done():
    sim = Sim().running()
    sim.run(0.2)
    assert not sim.sup.shutdown_done
    ok, _ = sim.sup.shutdown()
    assert ok and sim.sup.output.mode is Mode.RAMP_DOWN
    sim.run(0.25)
    assert not sim.sup.shutdown_done
    took = sim.run_until(lambda s: s.sup.shutdown_done)
    assert 0.7 < took < 0.8  # 1 m/s at 1 m/s^2, 0.25 s of it gone
    assert sim.sup.output.mode is Mode.ZERO_TORQUE and sim.sup.state is State.DISARMED
    assert sim.sup.arm() == (False, "shutting down")
    assert "shutdown" in sim.sup.drain_events()[-1].reason


def test_shutdown_when_idle_is_done_at_once():
    sim = Sim()
    sim.run(0.01)
    sim.sup.arm()
    sim.sup.shutdown()
    assert sim.sup.shutdown_done and sim.sup.state is State.DISARMED


def test_events_have_time_states_and_reasons_and_are_bounded():
    sup = Supervisor(SafetyLimits(standstill_hold_s=1e-9), event_capacity=4)
    sim = Sim()
    sim.sup = sup
    sim.running()
    sim.inp.plc_estop = True
    sim.tick()
    events = list(sup.events)
    assert len(events) == 4
    assert [(e.from_state, e.to_state) for e in events] == [
        (State.STARTING, State.DISARMED),
        (State.DISARMED, State.ARMED),
        (State.ARMED, State.RUNNING),
        (State.RUNNING, State.SAFE_STOP),
    ]
    assert all(e.reason for e in events)
    assert [e.t for e in events] == sorted(e.t for e in events)
    assert events[-1].t == pytest.approx(sim.t)
    sim.inp.plc_estop = False
    sim.tick()
    assert sim.sup.arm()[0]
    assert len(sup.events) == 4  # bounded: the oldest fell off
    assert sup.drain_events()[-1].to_state is State.ARMED
    assert not sup.events


def test_steady_ticks_change_nothing_and_are_cheap():
    sim = Sim().running()
    sim.sup.drain_events()
    costs = []
    inp, sup = sim.inp, sim.sup
    for k in range(5000):
        t = sim.t + (k + 1) * DT
        t0 = time.perf_counter()
        sup.step(t, inp)
        costs.append(time.perf_counter() - t0)
    assert not sup.events and sup.state is State.RUNNING
    assert statistics.median(costs) < 20e-6


def test_stop_latency_records():
    sim = Sim().running()
    sim.sup.stop()
    sim.run_until(lambda s: s.sup.output.mode is Mode.ZERO_TORQUE)
    assert sim.sup.last_stop_latency_s == pytest.approx(stop_time(sim), abs=3 * DT)
    st = sim.sup.status()
    assert st["last_stop_latency_ms"] == pytest.approx(1e3 * stop_time(sim), abs=6)
    assert st["state"] == "DISARMED" and st["mode"] == "ZERO_TORQUE"
    sim.sup.arm()
    sim.sup.start()
    sim.run(0.1)
    sim.inp.plc_link_up = False
    sim.tick()
    assert len(sim.sup.stops) == 2
    assert sim.sup.stops[-1].reason == "PLC link lost"
    assert sim.sup.stops[-1].latency_s == 0.0


def test_limits_validation():
    with pytest.raises(ValueError, match="encoder_stale_ticks"):
        SafetyLimits(encoder_stale_ticks=0)
    with pytest.raises(ValueError, match="controlled_stop_decel"):
        SafetyLimits(controlled_stop_decel=math.nan)
    with pytest.raises(ValueError, match="gnss_min_quality"):
        SafetyLimits(gnss_min_quality=Quality.NONE)


# ---------------------------------------------------------------- stops that stop (issue 12)
def test_controlled_stop_phases_brakes_and_disable_in_the_timeline():
    sim = Sim(SafetyLimits(standstill_hold_s=0.04)).running()
    assert sim.sup.output.brake_release and sim.sup.driving
    sim.run(0.5)
    sim.sup.drain_events()
    sim.inp.trajectory_done = True
    sim.tick()
    sim.inp.trajectory_done = False
    releases = []
    sim.run_until(lambda s: releases.append(s.sup.output.brake_release)
                  or s.sup.state is not State.CONTROLLED_STOP, max_s=3.0)
    ev = sim.sup.drain_events()
    assert [(e.from_state, e.to_state) for e in ev] == [
        (State.RUNNING, State.CONTROLLED_STOP),
        (State.CONTROLLED_STOP, State.CONTROLLED_STOP),
        (State.CONTROLLED_STOP, State.CONTROLLED_STOP),
        (State.CONTROLLED_STOP, State.CONTROLLED_STOP),
        (State.CONTROLLED_STOP, State.ARMED),
    ]
    assert ev[0].reason == "trajectory done"  # the cause, then the phases
    assert ev[1].reason == "decelerating at 1.00 m/s^2 from 1.00 m/s (track speed)"
    assert ev[2].reason.startswith("standstill after") and "engaging the brakes" in ev[2].reason
    assert ev[3].reason.startswith("brakes engaged")
    assert ev[4].reason.startswith("controlled stop done: disabled")
    # standstill = the speed at or below the threshold for the hold time
    assert ev[2].t - ev[0].t == pytest.approx(stop_time(sim) + 0.04, abs=3 * DT)
    # brakes released while decelerating, applied from standstill on, never released again
    first_applied = releases.index(False)
    assert all(releases[:first_applied]) and not any(releases[first_applied:])
    assert sim.sup.state is State.ARMED and sim.sup.output.mode is Mode.ZERO_TORQUE
    assert sim.sup.output.enable and not sim.sup.output.brake_release  # ARMED: brakes on
    sim.run(1.0)
    assert sim.sup.state is State.ARMED and not sim.sup.output.brake_release
    assert sim.sup.start()[0] and sim.sup.output.brake_release  # driving again


def test_armed_and_idle_holds_the_brakes_and_only_driving_releases_them():
    sim = Sim()
    sim.run(0.01)
    sim.sup.arm()
    out = sim.run(0.5)
    assert sim.sup.state is State.ARMED and out.enable and not out.brake_release
    assert not sim.sup.driving
    sim.sup.start()
    assert sim.sup.driving and sim.sup.output.brake_release
    sim.sup.disarm()
    assert not sim.sup.output.enable and not sim.sup.output.brake_release
    sim.sup.arm()
    sim.sup.start()
    sim.inp.plc_estop = True
    sim.tick()
    assert sim.sup.state is State.SAFE_STOP and not sim.sup.output.brake_release


def test_arm_and_start_wait_for_standstill_and_start_says_already_running():
    sim = Sim(SafetyLimits(standstill_hold_s=0.04))
    sim.run(0.1)
    inp = sim.inp

    def still_for(seconds: float, speed: float = 0.0) -> None:
        for _ in range(round(seconds / DT)):
            sim.t += DT
            inp.track_speed_mps = speed
            sim.sup.step(sim.t, inp)

    still_for(DT, 0.3)  # pushed while disarmed
    ok, msg = sim.sup.arm()
    assert not ok and "still moving" in msg and "0.300 m/s" in msg
    still_for(DT)
    assert sim.sup.arm() == (True, "armed")
    still_for(DT, 0.5)
    ok, msg = sim.sup.start()
    assert not ok and "still moving" in msg
    still_for(0.1)
    assert sim.sup.start() == (True, "running")
    sim.tick()
    ok, msg = sim.sup.start()
    assert not ok and "already running" in msg and "not armed" not in msg
    sim.sup.stop()
    ok, msg = sim.sup.start()
    assert not ok and "controlled stop" in msg


def test_a_stop_that_never_reaches_standstill_brakes_after_the_timeout():
    lim = SafetyLimits(standstill_hold_s=0.04, stop_timeout_s=0.5)
    sim = Sim(lim).running()
    sim.sup.stop()
    t0 = sim.t
    took = sim.run_until(lambda s: (setattr(s, "v", 1.0) or True)
                         and s.sup.stop_phase is not StopPhase.DECELERATING, max_s=5.0)
    assert took == pytest.approx(1.0 / lim.controlled_stop_decel + 0.5, abs=3 * DT)
    assert "standstill not reached" in sim.sup.events[-1].reason
    assert not sim.sup.output.brake_release
    sim.run_until(lambda s: s.sup.state is State.DISARMED)
    assert sim.t - t0 < 2.0


def test_brakes_not_confirmed_by_the_plc_is_a_safe_stop():
    sim = Sim().running()
    sim.sup.stop()
    sim.run_until(lambda s: s.sup.stop_phase is StopPhase.BRAKING)
    t0 = sim.t
    sim.sup.output.brake_release = True  # make the synthetic PLC keep them released
    took = sim.run_until(lambda s: (setattr(s.sup.output, "brake_release", True) or True)
                         and s.sup.state is not State.CONTROLLED_STOP)
    sim.sup.output.brake_release = False
    assert sim.sup.state is State.SAFE_STOP and "brakes not confirmed" in sim.sup.output.reason
    assert took == pytest.approx(sim.sup.limits.brake_confirm_s, abs=2 * DT)
    assert sim.t - t0 == pytest.approx(took)


def test_loop_stall_beyond_the_limit_cuts_torque_shorter_ones_do_not():
    sim = Sim().running()
    lim = sim.sup.limits
    sim.inp.loop_gap_s = 0.9 * lim.loop_stall_limit_s
    sim.sup.step(sim.t + 0.9 * lim.loop_stall_limit_s, sim.inp)
    assert sim.sup.state is State.RUNNING
    sim.run(0.1)
    sim.inp.loop_gap_s = 0.030
    sim.sup.step(sim.t + 0.030, sim.inp)
    assert sim.sup.state is State.SAFE_STOP
    assert sim.sup.output.reason.startswith("loop stall: tick 30.0 ms")
    assert "encoder" not in sim.sup.output.reason
    assert sim.sup.stops[-1].latency_s == pytest.approx(0.030)
    # not while the torque is already zero (ARMED and idle)
    sim2 = Sim()
    sim2.run(0.01)
    sim2.sup.arm()
    sim2.inp.loop_gap_s = math.inf
    sim2.sup.step(sim2.t + 1.0, sim2.inp)
    assert sim2.sup.state is State.ARMED


def test_corrections_lost_degrades_within_a_tick_and_does_not_stop_by_itself():
    sim = Sim(SafetyLimits(standstill_hold_s=1e-9, max_correction_age_s=5.0)).running()
    sim.sup.drain_events()
    t_last = sim.t  # corrections stop arriving now
    while sim.sup.state is State.RUNNING and sim.t - t_last < 6.0:
        sim.inp.correction_age_s = sim.t + DT - t_last  # the age this coming tick
        sim.tick()
    assert sim.sup.state is State.DEGRADED
    assert 5.0 < sim.t - t_last <= 5.0 + DT + 1e-9  # max_correction_age plus one tick
    (ev,) = sim.sup.drain_events()
    assert ev.reason.startswith("corrections lost: age 5.00")
    # the fix decays to float, still usable: DEGRADED for far longer than the GNSS
    # timeout, no stop (the fix-quality rules would stop it below float)
    sim.inp.gnss_quality = Quality.FLOAT
    for _ in range(round(3 * sim.sup.limits.gnss_degraded_timeout_s / DT)):
        sim.inp.correction_age_s += DT
        sim.tick()
    assert sim.sup.state is State.DEGRADED and sim.sup.drain_events() == []
    sim.inp.correction_age_s = 0.1
    sim.inp.gnss_quality = Quality.FIXED
    sim.tick()
    assert sim.sup.state is State.RUNNING
    (ev,) = sim.sup.drain_events()
    assert ev.reason.startswith("corrections back")
