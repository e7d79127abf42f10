import math

import pytest

from tmrctl.firmware.control.kinematic import IntegralSlidingModeKinematics, PidKinematics
from tmrctl.firmware.control.observer import SlipObserver
from tmrctl.firmware.control.speed_loops import PiSpeedLoop, SuperTwistingSpeedLoop

R, B = 0.1, 0.65


def feed(obs, T, dt, slip_l, slip_r, wl=10.0, wr=12.0):
    worst = 0.0
    for k in range(int(T / dt)):
        t = k * dt
        sl, sr = slip_l(t), slip_r(t)
        v_l, v_r = R * wl * (1 - sl), R * wr * (1 - sr)
        v, w = 0.5 * (v_l + v_r), (v_r - v_l) / B
        el, er = obs.update(t, dt, wl, wr, v, w)
        if t > 2.0:
            worst = max(worst, abs(el - sl), abs(er - sr))
    return worst


def test_observer_converges_on_prescribed_slip_within_the_bound():
    # error bounded by about sup|zeta'| / kappa: 0.2 cos(t) with kappa = 100 -> ~0.002
    obs = SlipObserver(100.0, R, B)
    worst = feed(obs, 10.0, 0.002, lambda t: 0.2 * math.cos(t), lambda t: 0.2 * math.cos(t))
    assert worst < 0.004
    slow = SlipObserver(5.0, R, B)
    worst_slow = feed(slow, 10.0, 0.002, lambda t: 0.2 * math.cos(t),
                      lambda t: 0.2 * math.cos(t))
    assert worst_slow > 5 * worst  # the bound scales with 1/kappa


def test_observer_is_rate_independent_and_exact_on_constant_slip():
    for dt in (0.001, 0.005, 0.02):
        obs = SlipObserver(100.0, R, B)
        assert feed(obs, 4.0, dt, lambda t: 0.1, lambda t: -0.05) < 1e-9


def test_observer_holds_at_standstill_clips_and_freezes():
    obs = SlipObserver(50.0, R, B)
    feed(obs, 3.0, 0.002, lambda t: 0.1, lambda t: 0.1)
    held = (obs.s_l, obs.s_r)
    for _ in range(500):  # wheels stopped: no division by ~0, estimate held
        obs.update(0, 0.002, 0.0, 0.0, 0.0, 0.0)
    assert (obs.s_l, obs.s_r) == pytest.approx(held)
    for _ in range(500):  # the robot does not move at all while the wheels spin
        obs.update(0, 0.002, 10.0, 10.0, 0.0, 0.0)
    assert obs.s_l == obs.s_max
    frozen = obs.s_l
    # saturated or limited: the estimate never follows the measured slip up; it is
    # released towards 0 at the filter's rate (the compensation must not hold the limit)
    obs.update(0, 0.002, 10.0, 10.0, 0.0, 0.0, saturated=True)
    assert 0.0 < obs.s_l < frozen
    for _ in range(500):  # 1 s at kappa 50
        obs.update(0, 0.002, 10.0, 10.0, 0.0, 0.0, saturated=True)
    assert abs(obs.s_l) < 1e-6


def spin(loop, T, dt, w_ref, load, J=0.05, mu_w=0.05):
    w = 0.0
    for k in range(int(T / dt)):
        tq = loop.update(k * dt, dt, w_ref, 0.0, w)
        w += dt * (tq - load - mu_w * w) / J
    return w


@pytest.mark.parametrize("rate", [200, 500, 1000])
def test_super_twisting_converges_on_a_step_under_load(rate):
    dt = 1.0 / rate
    stl = SuperTwistingSpeedLoop(0.05, 0.05, 10.0, 0.002, mu3=30.0, delta_s=18.0)
    w = spin(stl, 3.0, dt, 10.0, 2.0)  # 2 N m unknown load
    assert w == pytest.approx(10.0, abs=0.02)  # the integral term took the load
    assert abs(stl.mu2 * stl.x2 * 0.05 - 2.0) < 0.05


def test_super_twisting_anti_windup():
    stl = SuperTwistingSpeedLoop(0.05, 0.05, 10.0, 0.002)
    spin(stl, 2.0, 0.002, 50.0, 9.9)  # unreachable: pinned at the limit
    assert stl.saturated and stl.torque == 10.0
    assert abs(stl.J * stl.mu2 * stl.x2) <= 10.0 + 1e-9
    w = spin(stl, 0.5, 0.002, 5.0, 0.0)  # then a reachable reference: recovers quickly
    assert abs(w - 5.0) < 0.5


def test_pi_speed_loop_converges():
    pi = PiSpeedLoop(0.05, 0.05, 10.0, kp=2.0, ki=20.0)
    assert spin(pi, 3.0, 0.002, 10.0, 1.0) == pytest.approx(10.0, abs=0.05)


def unicycle_loop(ctrl, T=20.0, dt=0.02):
    # a perfect kinematic robot driven by the upper law on a straight line at 1 m/s
    x, y, phi = 0.0, 0.5, 0.3
    for k in range(int(T / dt)):
        t = k * dt
        ref = (t, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        wl, wr = ctrl.update(t, dt, x, y, phi, ref)
        v, w = 0.5 * R * (wl + wr), R * (wr - wl) / B
        x += dt * v * math.cos(phi)
        y += dt * v * math.sin(phi)
        phi += dt * w
    return x - T, y, phi


@pytest.mark.parametrize("make", [
    lambda: IntegralSlidingModeKinematics(R, B, 25.0),
    lambda: PidKinematics(R, B, 25.0),
])
def test_upper_laws_converge_on_a_kinematic_robot(make):
    ex, ey, ep = unicycle_loop(make())
    assert abs(ex) < 0.01 and abs(ey) < 0.01 and abs(ep) < 0.01


def test_upper_errors_follow_eq32_and_slip_compensation():
    c = IntegralSlidingModeKinematics(R, B, 25.0)
    ref = (1.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    c.update(0.0, 0.02, 1.5, 2.0, math.pi / 2, ref)  # robot 0.5 m east of ref, facing north
    assert c.e_x == pytest.approx(0.0, abs=1e-12) and c.e_y == pytest.approx(-0.5)
    assert c.e_phi == pytest.approx(math.pi / 2)
    c0 = IntegralSlidingModeKinematics(R, B, 25.0)
    c1 = IntegralSlidingModeKinematics(R, B, 25.0)
    ref = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    a = c0.update(0.0, 0.02, 0.0, 0.0, 0.0, ref, 0.0, 0.0)
    b = c1.update(0.0, 0.02, 0.0, 0.0, 0.0, ref, 0.2, 0.1)
    assert b[0] == pytest.approx(a[0] / 0.8) and b[1] == pytest.approx(a[1] / 0.9)  # eq 39


def test_adaptive_gains_stay_bounded():
    c = IntegralSlidingModeKinematics(R, B, 1e6, k_a_max=5.0, k_b_max=20.0)
    ref = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    for k in range(20000):  # a persistent 2 m error the robot never removes
        c.update(k * 0.02, 0.02, -2.0, 0.0, 0.0, ref)
    assert c.k1 == 5.0 and c.k2 == 20.0
    c.int_ex = c.int_sigma = 0.0
    for k in range(5000):  # then no error at all: leakage pulls them back
        c.update(k * 0.02, 0.02, 0.0, 0.0, 0.0, ref)
    assert c.k1 < 1.0 and c.k2 < 3.0


def test_no_adaptation_or_integration_while_speed_limited():
    c = IntegralSlidingModeKinematics(R, B, 25.0)
    ref = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    for k in range(2000):
        c.update(k * 0.02, 0.02, -2.0, 0.0, 0.0, ref)
    assert c.limited
    assert max(abs(c.w_l_ref), abs(c.w_r_ref)) <= 25.0 + 1e-9
    assert c.k1 < 1.0 and abs(c.int_ex) < 0.1  # frozen: no wind-up against the limit
