"""WGS-84 geodetic <-> ECEF <-> ENU conversions."""

import math
import random

import pytest
from pynmeagps.nmeahelpers import ecef2llh, llh2ecef

from tmrctl.firmware.control.robot import wrap_angle
from tmrctl.firmware.devices.gnss.geodesy import (
    WGS84_A,
    WGS84_B,
    LocalTangentPlane,
    compass_deg_to_enu_yaw,
    ecef_to_geodetic,
    enu_yaw_to_compass_deg,
    geodetic_to_ecef,
)


def test_ecef_known_points():
    assert geodetic_to_ecef(0.0, 0.0, 0.0) == pytest.approx((WGS84_A, 0.0, 0.0), abs=1e-9)
    assert geodetic_to_ecef(0.0, 90.0, 0.0) == pytest.approx((0.0, WGS84_A, 0.0), abs=1e-9)
    assert geodetic_to_ecef(90.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, WGS84_B), abs=1e-9)
    assert geodetic_to_ecef(-90.0, 0.0, 100.0) == pytest.approx(
        (0.0, 0.0, -WGS84_B - 100.0), abs=1e-9
    )
    assert WGS84_B == pytest.approx(6356752.314245, abs=1e-6)  # published value


@pytest.mark.parametrize(
    "llh", [(53.450657, -2.2404103, 104.5), (-33.86, 151.21, 30.0), (89.9, 45.0, -20.0)]
)
def test_ecef_matches_independent_implementation(llh):
    """pynmeagps' llh2ecef is an independent WGS-84 implementation."""
    assert geodetic_to_ecef(*llh) == pytest.approx(llh2ecef(*llh), abs=1e-6)
    x, y, z = llh2ecef(*llh)
    lat, lon, h = ecef_to_geodetic(x, y, z)
    assert (lat, lon) == pytest.approx(llh[:2], abs=1e-10)
    assert h == pytest.approx(llh[2], abs=1e-6)
    ref = ecef2llh(x, y, z)
    assert (lat, lon) == pytest.approx(ref[:2], abs=1e-8)


def test_ecef_to_geodetic_poles_and_centre_axis():
    assert ecef_to_geodetic(0.0, 0.0, WGS84_B + 5.0) == pytest.approx((90.0, 0.0, 5.0), abs=1e-9)
    assert ecef_to_geodetic(0.0, 0.0, -WGS84_B) == pytest.approx((-90.0, 0.0, 0.0), abs=1e-9)


def test_enu_of_origin_and_vertical():
    ltp = LocalTangentPlane(48.137154, 11.576124, 520.0)
    assert ltp.to_enu(48.137154, 11.576124, 520.0) == pytest.approx((0, 0, 0), abs=1e-9)
    assert ltp.to_enu(48.137154, 11.576124, 620.0) == pytest.approx((0, 0, 100.0), abs=1e-9)


def test_enu_known_values_on_equator():
    """Exact closed forms on the equator: a point dlon east on the ellipsoid sits at
    east = a sin(dlon), up = a (cos(dlon) - 1)."""
    ltp = LocalTangentPlane(0.0, 0.0, 0.0)
    dlon = 0.01
    e, n, u = ltp.to_enu(0.0, dlon, 0.0)
    assert e == pytest.approx(WGS84_A * math.sin(math.radians(dlon)), abs=1e-6)
    assert n == pytest.approx(0.0, abs=1e-6)
    assert u == pytest.approx(WGS84_A * (math.cos(math.radians(dlon)) - 1.0), abs=1e-6)
    assert e == pytest.approx(1113.1949, abs=1e-3)  # 0.01 deg of equator


def test_enu_north_matches_meridian_radius():
    """1e-4 deg north at 45 deg is M * dphi (M = meridian radius of curvature)."""
    lat0 = 45.0
    ltp = LocalTangentPlane(lat0, 7.0, 0.0)
    e2 = 1 - (WGS84_B / WGS84_A) ** 2
    m = WGS84_A * (1 - e2) / (1 - e2 * math.sin(math.radians(lat0)) ** 2) ** 1.5
    e, n, u = ltp.to_enu(lat0 + 1e-4, 7.0, 0.0)
    assert n == pytest.approx(m * math.radians(1e-4), abs=1e-4)
    assert abs(e) < 1e-9
    assert n == pytest.approx(11.1132, abs=1e-3)


def test_round_trip_below_a_millimetre_over_a_kilometre():
    rng = random.Random(42)
    for lat0, lon0, h0 in [(53.45, -2.24, 100.0), (-45.0, 170.0, 0.0), (80.0, 0.0, 2000.0)]:
        ltp = LocalTangentPlane(lat0, lon0, h0)
        worst = 0.0
        for _ in range(200):
            enu = (rng.uniform(-1000, 1000), rng.uniform(-1000, 1000), rng.uniform(-50, 50))
            back = ltp.to_enu(*ltp.to_geodetic(*enu))
            worst = max(worst, *(abs(a - b) for a, b in zip(enu, back, strict=True)))
        assert worst < 1e-3
        assert worst < 1e-6  # in fact numerically exact


def test_origin_validation():
    for bad in [(91.0, 0.0), (0.0, 181.0), (float("nan"), 0.0)]:
        with pytest.raises(ValueError):
            LocalTangentPlane(*bad)


@pytest.mark.parametrize(
    "deg,yaw",
    [(0.0, math.pi / 2), (90.0, 0.0), (180.0, -math.pi / 2), (270.0, math.pi), (45.0, math.pi / 4)],
)
def test_compass_to_enu_yaw(deg, yaw):
    assert compass_deg_to_enu_yaw(deg) == pytest.approx(yaw, abs=1e-12)
    assert enu_yaw_to_compass_deg(yaw) == pytest.approx(deg, abs=1e-9)


def test_wrap_pi_range():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    for k in range(-20, 21):
        a = wrap_angle(k * 0.7)
        assert -math.pi < a <= math.pi
