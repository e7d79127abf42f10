import math

import pytest

from tmrctl.firmware.control import robot


def test_track_and_body_velocity_consistent():
    # eqs 3, 5, 6: a right track faster than the left turns counter-clockwise (w > 0)
    v_l, v_r = robot.track_speeds(0.1, 10.0, 12.0, 0.1, 0.05)
    assert v_l == pytest.approx(0.9) and v_r == pytest.approx(1.14)
    v, w = robot.body_velocity(v_l, v_r, 0.65)
    assert v == pytest.approx(1.02)
    assert w == pytest.approx(0.24 / 0.65) and w > 0
    # and back: the tracks' speeds are v -+ b w / 2
    assert v - 0.325 * w == pytest.approx(v_l) and v + 0.325 * w == pytest.approx(v_r)


def test_icr_offset_and_side_slip_point_out_of_the_turn():
    eps = robot.icr_offset(1.0, 0.5, 0.681, 0.5)
    assert eps == pytest.approx(0.681 * 0.5 / (2 * 0.5 * robot.G))
    assert eps > 0  # forward of the CoM when driving forward
    assert robot.side_slip_velocity(0.5, eps) < 0  # left turn: the CoM slides right
    assert robot.icr_offset(50.0, 3.0, 0.681, 0.5) < 0.681 / 2  # limited
    assert robot.icr_offset(-1.0, 0.5, 0.681, 0.5) == pytest.approx(-eps)


def test_pose_rates_rotate_body_velocity():
    dx, dy, dphi = robot.pose_rates(math.pi / 2, 1.0, -0.1, 0.3)
    assert dx == pytest.approx(0.1) and dy == pytest.approx(1.0) and dphi == 0.3


@pytest.mark.parametrize("a, want", [(0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi),
                                     (3 * math.pi, math.pi), (7.0, 7.0 - 2 * math.pi),
                                     (-4.0, -4.0 + 2 * math.pi)])
def test_wrap_angle(a, want):
    assert robot.wrap_angle(a) == pytest.approx(want)


def test_side_slip_angle():
    assert robot.side_slip_angle(1.0, -0.1) == pytest.approx(math.atan(-0.1))
    assert robot.side_slip_angle(0.0, 0.0) == 0.0
