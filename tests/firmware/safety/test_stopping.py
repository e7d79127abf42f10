"""The controlled stop's speed-reference ramp (firmware/safety/stopping.py)."""

import math

import pytest

from tmrctl.firmware.safety.stopping import SpeedRampStop


def test_ramp_keeps_the_curvature_and_reaches_zero_at_speed_over_decel():
    st = SpeedRampStop(0.1, 1.0)
    st.begin(10.0, 12.0, 16.0, v_hull=1.4)  # refs: 1.4 m/s of track centre speed
    assert st.duration == pytest.approx(1.4)
    for h in (0.0, 0.35, 0.7, 1.05):
        wl, wr, dwl, dwr = st.references(10.0 + h)
        assert wl / wr == pytest.approx(12.0 / 16.0)  # same factor: same curvature
        assert wl == pytest.approx(12.0 * (1 - h / 1.4))
        assert (dwl, dwr) == pytest.approx((-12.0 / 1.4, -16.0 / 1.4))
    assert st.references(11.4) == (0.0, 0.0, 0.0, 0.0)
    assert st.references(20.0) == (0.0, 0.0, 0.0, 0.0)


def test_ramp_length_trusts_the_hull_speed_only_near_the_references():
    st = SpeedRampStop(0.1, 2.0)
    st.begin(0.0, 10.0, 10.0, v_hull=0.1)  # a hull estimate far too low: 80 % of refs
    assert st.duration == pytest.approx(0.8 * 1.0 / 2.0)
    st.begin(0.0, 10.0, 10.0, v_hull=5.0)  # too high: the references' own speed
    assert st.duration == pytest.approx(0.5)
    st.begin(0.0, -10.0, 10.0)  # turning on the spot: the track speed decelerates
    assert st.duration == pytest.approx(0.5)
    st.begin(0.0, math.nan, math.inf)  # nothing sane to ramp from: zero at once
    assert st.duration == 0.0 and st.references(0.0) == (0.0, 0.0, 0.0, 0.0)


def test_bad_parameters_refused():
    for args in ((0.0, 1.0), (0.1, 0.0), (0.1, 1.0, 0.5), (0.1, math.nan)):
        with pytest.raises(ValueError):
            SpeedRampStop(*args)
