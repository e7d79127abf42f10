"""Supervisor rules with simulated time: step() at 500 Hz with synthetic inputs."""

from __future__ import annotations

import math
import statistics
import time

import pytest

from tmrctl.firmware.supervisor import (
    GNSS_DGPS,
    GNSS_FIXED,
    GNSS_FLOAT,
    GNSS_NONE,
    GNSS_SINGLE,
    CommandLimiter,
    LimitFilter,
    Mode,
    SafetyLimits,
    State,
    Supervisor,
    SupervisorInputs,
    gnss_rank,
)

DT = 0.002  # 500 Hz


class Sim:
    """A supervisor fed by a synthetic robot: encoders every tick, GNSS at 10 Hz."""

    def __init__(self, limits: SafetyLimits | None = None) -> None:
        self.sup = Supervisor(limits)
        self.inp = SupervisorInputs()
        self.inp.inner_period_s = DT
        self.inp.plc_link_up = True
        self.inp.plc_drive_ready = True
        self.inp.gnss_quality = GNSS_FIXED
        self.inp.gnss_age_s = 0.0
        self.k = 0
        self.t = 0.0
        self.encoder_alive = True
        self.gnss_alive = True
        self.trace: list[tuple[float, State, Mode, float]] = []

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
        self.run(0.01)
        assert self.sup.state is State.DISARMED
        assert self.sup.arm() == (True, "armed")
        self.tick()
        ok, msg = self.sup.start()
        assert ok, msg
        self.tick()
        assert self.sup.state is State.RUNNING
        return self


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


def test_gnss_rank_order():
    assert gnss_rank(GNSS_FIXED) > gnss_rank(GNSS_FLOAT) > gnss_rank(GNSS_DGPS)
    assert gnss_rank(GNSS_DGPS) > gnss_rank(GNSS_SINGLE) > gnss_rank(GNSS_NONE)
    assert gnss_rank(6) == gnss_rank(99) == gnss_rank(-1) == gnss_rank("x") == 0
    assert gnss_rank("4") == gnss_rank(GNSS_FIXED)


def test_gnss_loss_of_one_second_continues_and_recovers():
    sim = Sim().running()
    sim.gnss_alive = False
    sim.inp.gnss_quality = GNSS_NONE
    start = len(sim.trace)
    sim.run(1.0)
    assert sim.sup.state is State.DEGRADED
    sim.gnss_alive = True
    sim.inp.gnss_quality = GNSS_FIXED
    sim.run(0.2)
    assert sim.sup.state is State.RUNNING
    modes = {m for _, _, m, _ in sim.trace[start:]}
    assert modes == {Mode.RUN}  # it drove on odometry + gyro throughout
    states = [e.to_state for e in sim.sup.drain_events()]
    assert states[-2:] == [State.DEGRADED, State.RUNNING]


def test_gnss_below_float_is_degraded_float_is_not():
    sim = Sim().running()
    sim.inp.gnss_quality = GNSS_FLOAT
    sim.run(0.5)
    assert sim.sup.state is State.RUNNING
    sim.inp.gnss_quality = GNSS_DGPS
    sim.tick()
    assert sim.sup.state is State.DEGRADED
    assert "GNSS degraded" in sim.sup.output.reason


def test_gnss_loss_of_five_seconds_ramps_down_after_timeout_and_stays_stopped():
    sim = Sim().running()
    lim = sim.sup.limits
    t_loss = sim.t
    sim.gnss_alive = False
    sim.inp.gnss_quality = GNSS_SINGLE
    # the fix goes stale after gnss_max_age_s at the latest; quality drops at once here
    took = sim.run_until(lambda s: s.sup.output.mode is Mode.RAMP_DOWN)
    assert took == pytest.approx(lim.gnss_degraded_timeout_s, abs=2 * DT)
    assert sim.sup.state is State.CONTROLLED_STOP
    assert "GNSS degraded" in sim.sup.output.reason
    # the ramp: torque_scale falls monotonically to zero in controlled_stop_ramp_s
    scales = []
    while sim.sup.output.mode is Mode.RAMP_DOWN:
        sim.tick()
        scales.append(sim.sup.output.torque_scale)
    assert all(a >= b for a, b in zip(scales, scales[1:], strict=False))
    assert len(scales) == pytest.approx(lim.controlled_stop_ramp_s / DT, abs=2)
    assert sim.sup.state is State.DISARMED and sim.sup.output.mode is Mode.ZERO_TORQUE
    sim.run(5.0 - (sim.t - t_loss))
    sim.gnss_alive = True
    sim.inp.gnss_quality = GNSS_FIXED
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
    sim.inp.gnss_quality = GNSS_SINGLE
    ok, msg = sim.sup.start()
    assert not ok and "GNSS" in msg
    assert sim.sup.state is State.ARMED


def test_plc_link_loss_fault_then_rearm():
    sim = Sim().running()
    sim.inp.plc_link_up = False
    out = sim.tick()
    assert sim.sup.state is State.FAULT
    assert out.mode is Mode.ZERO_TORQUE and not out.enable
    assert "PLC link lost" in out.reason
    ok, msg = sim.sup.arm()
    assert not ok and "PLC link down" in msg
    ok, msg = sim.sup.disarm()
    assert not ok and "PLC link down" in msg
    sim.run(0.5)
    sim.inp.plc_link_up = True
    sim.run(0.5)
    assert sim.sup.state is State.FAULT  # the link is back, still not driving
    assert sim.sup.output.mode is Mode.ZERO_TORQUE
    assert sim.sup.start()[0] is False
    assert sim.sup.arm() == (True, "armed")
    sim.tick()
    assert sim.sup.state is State.ARMED and sim.sup.output.enable
    assert sim.sup.start()[0]
    sim.tick()
    assert sim.sup.state is State.RUNNING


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
    assert 0.4 < sim.sup.output.torque_scale < 0.6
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
    assert took == pytest.approx(sim.sup.limits.controlled_stop_ramp_s, abs=2 * DT)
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
    assert 0.2 < took < 0.3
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
    sup = Supervisor(event_capacity=4)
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
    assert sim.sup.last_stop_latency_s == pytest.approx(0.5, abs=2 * DT)
    st = sim.sup.status()
    assert st["last_stop_latency_ms"] == pytest.approx(500, abs=4)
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
    with pytest.raises(ValueError, match="max_torque"):
        SafetyLimits(max_torque=math.nan)
    with pytest.raises(ValueError, match="gnss_min_quality"):
        SafetyLimits(gnss_min_quality=3)


def test_limit_filter_clamps_value_and_rate():
    f = LimitFilter(25.0, 100.0)
    assert f.step(10.0, DT) == pytest.approx(0.2)  # 100 rad/s^2 * 2 ms
    for _ in range(1000):
        f.step(40.0, DT)
    assert f.value == 25.0 and f.clamped > 0
    assert f.step(-40.0, DT) == pytest.approx(24.8)
    assert f.step(math.nan, DT) == pytest.approx(24.6) and f.nan_inputs == 1
    assert f.step(0.0, 0.0) == pytest.approx(24.6)  # dt 0 holds


def test_command_limiter():
    lim = CommandLimiter(SafetyLimits())
    left, right = lim.wheel_speeds(30.0, -30.0, 1.0)
    assert (left, right) == (25.0, -25.0)
    assert lim.torque(12.0) == 10.0 and lim.torque(-12.0) == -10.0
    assert lim.torque(3.5) == 3.5
    assert lim.torque(math.nan) == 0.0 and lim.torque_nan == 1
    lim.reset(1.0, -1.0)
    assert lim.wheel_speeds(1.0, 5.0, DT) == pytest.approx((1.0, -0.8))
