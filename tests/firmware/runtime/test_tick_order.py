"""The tick's order, read -> supervise -> step -> write -> publish: the supervisor judges
this tick's estimate and this tick's step, so a NaN is zero torque and a SAFE_STOP in the
very tick it appears (the loop service on a fake clock, real S7 and CAN card adapters)."""

import math

import pytest

from tmrctl.hil.fakeclock import FakeClockService
from tmrctl.hil.peers.plc.s7 import S7Peer


@pytest.fixture
def running():
    peer = S7Peer().start()
    m = FakeClockService(peer.port, tracking_error_limit=100.0)
    try:
        m.bring_up_running(100)
        m.svc.sup.drain_events()
        yield m
    finally:
        m.close()
        peer.stop()


def _tick_and_events(m: FakeClockService):
    """One tick; the command it wrote and the supervisor's events of that tick."""
    svc = m.svc
    svc.sup.drain_events()
    now = m.t0 + m.k * m.period
    t = now - svc.t0_clock  # this tick's loop time
    m.emu.publish(now - m.t0, m.plant.theta_l, m.plant.theta_r, None)
    svc.step(now, m.period)
    m.k += 1
    return svc.plc.command, list(svc.sup.events), t


def test_a_nan_pose_is_zero_torque_and_a_safe_stop_in_the_same_tick(running):
    m = running
    cmd, events, _ = _tick_and_events(m)
    assert cmd.torque_l != 0.0 and m.state() == "RUNNING"  # driving before
    m.svc.stack.est.x = math.nan  # the estimate blows up (between two ticks)
    cmd, events, t = _tick_and_events(m)
    assert cmd.torque_l == 0.0 and cmd.torque_r == 0.0
    assert not cmd.enable
    assert m.state() == "SAFE_STOP"
    assert [e.to_state.name for e in events] == ["SAFE_STOP"]
    assert "NaN" in events[0].reason and events[0].t == pytest.approx(t)
    assert m.svc.sup.stops[-1].latency_s == 0.0  # triggered and zero in one tick


def test_a_nan_torque_from_a_finite_estimate_is_judged_in_the_same_tick(running):
    m = running
    m.svc.stack.ctrl.lower_l.x2 = math.nan  # the speed loop's integral blows up
    cmd, events, t = _tick_and_events(m)
    assert math.isfinite(m.svc.stack.x)
    assert cmd.torque_l == 0.0 and cmd.torque_r == 0.0  # the step's guard
    assert m.state() == "SAFE_STOP"  # and the supervisor's reaction, this tick
    assert [e.to_state.name for e in events] == ["SAFE_STOP"]
    assert events[0].t == pytest.approx(t)
    cmd, _, _ = _tick_and_events(m)  # latched: still zero, drives disabled
    assert cmd.torque_l == 0.0 and not cmd.enable


def test_the_steps_torque_clamp_nan_guard_and_unreachable_drives():
    """One torque clamp: the step's, after the scale and a commissioning task's torques."""
    from tmrctl.firmware import config as config_mod
    from tmrctl.firmware.control.step import ControlStack, StepInput

    cfg = config_mod.load()
    tm = cfg.robot.torque_max
    stack = ControlStack(cfg, 0.0, 0.0, 0.0)
    inp = StepInput()
    inp.dt = 0.002
    inp.direct = True
    for given, want in (((2 * tm, -3 * tm), (tm, -tm)), ((0.5, -0.25), (0.5, -0.25)),
                        ((math.nan, 1.0), (0.0, 0.0))):
        inp.T_direct_l, inp.T_direct_r = given
        out = stack.step(inp)
        assert (out.T_l, out.T_r) == want
        assert out.nan is (given[0] != given[0])
    inp.T_direct_l = inp.T_direct_r = 1.0
    inp.drives_reachable = False
    out = stack.step(inp)
    assert (out.T_l, out.T_r) == (0.0, 0.0) and not out.nan


def test_a_nan_in_the_simulated_step_ends_the_run_as_diverged_naming_it():
    from tmrctl.firmware import config as config_mod
    from tmrctl.hil import sim

    sc = sim.build(config_mod.load(base={"sim": {"duration": 1.0}}))
    sc.stack.ctrl.lower_r.x2 = math.nan  # the speed loop's integral blows up at once
    res = sim.run(sc)
    assert res.diverged and "NaN in the control step" in res.info["diverged_by"]
    assert len(res.signals["t"]) == 1 and res.signals["T_r"][0] == 0.0  # zeroed, then ended
