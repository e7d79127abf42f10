"""WGS-84 geodesy: geodetic <-> ECEF <-> local ENU tangent plane, in plain math.

Conventions:
- geodetic: latitude and longitude in degrees (north and east positive), height in
  metres above the WGS-84 ellipsoid (not above mean sea level);
- ECEF: metres, earth-centred earth-fixed;
- ENU: east, north, up in metres around a fixed origin (the robot's world frame,
  REP-103 "map"/"odom" ENU).

The conversions go through ECEF and are exact (no flat-earth approximation); the ECEF to
geodetic step iterates to below 1e-12 rad, i.e. far below a millimetre anywhere near the
surface. Headings: NMEA and compasses give true-north-clockwise degrees; ENU yaw is
radians from east, counter-clockwise positive, in (-pi, pi].
"""

from __future__ import annotations

import math

from tmrctl.firmware.control.robot import wrap_angle

WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  # semi-minor axis, m
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared

def compass_deg_to_enu_yaw(heading_deg: float) -> float:
    """True-north-clockwise degrees (NMEA HDT, RMC/VTG course) -> ENU yaw in (-pi, pi].

    0 deg (north) -> pi/2, 90 deg (east) -> 0, 180 deg (south) -> -pi/2, 270 deg -> pi.
    """
    return wrap_angle(0.5 * math.pi - math.radians(heading_deg))


def enu_yaw_to_compass_deg(yaw_rad: float) -> float:
    """ENU yaw (radians from east, CCW) -> true-north-clockwise degrees in [0, 360)."""
    deg = math.fmod(90.0 - math.degrees(yaw_rad), 360.0)
    if deg < 0.0:
        deg += 360.0
    return 0.0 if deg >= 360.0 else deg


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h: float = 0.0) -> tuple[float, float, float]:
    """WGS-84 geodetic (deg, deg, m above ellipsoid) -> ECEF (m)."""
    lat = math.radians(lat_deg)
    lon = math.radians(lon_deg)
    s = math.sin(lat)
    c = math.cos(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)  # prime vertical radius
    return (
        (n + h) * c * math.cos(lon),
        (n + h) * c * math.sin(lon),
        (n * (1.0 - WGS84_E2) + h) * s,
    )


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF (m) -> WGS-84 geodetic (lat deg, lon deg, h m above ellipsoid).

    Fixed-point iteration on latitude with the pole-safe height formula
    h = p cos(lat) + z sin(lat) - a sqrt(1 - e2 sin^2(lat)); converges in 2-4 steps
    near the surface.
    """
    p = math.hypot(x, y)
    lon = math.atan2(y, x)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    h = 0.0
    for _ in range(20):
        s = math.sin(lat)
        c = math.cos(lat)
        w = math.sqrt(1.0 - WGS84_E2 * s * s)
        n = WGS84_A / w
        h = p * c + z * s - WGS84_A * w
        new_lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
        if abs(new_lat - lat) < 1e-13:
            lat = new_lat
            break
        lat = new_lat
    s = math.sin(lat)
    h = p * math.cos(lat) + z * s - WGS84_A * math.sqrt(1.0 - WGS84_E2 * s * s)
    return math.degrees(lat), math.degrees(lon), h


class LocalTangentPlane:
    """East-north-up frame tangent to the WGS-84 ellipsoid at a fixed origin.

    ``to_enu`` is closed form (a few trig calls per fix, fine per tick); ``to_geodetic``
    iterates (see :func:`ecef_to_geodetic`).
    """

    def __init__(self, lat0_deg: float, lon0_deg: float, h0: float = 0.0) -> None:
        for label, value in (("lat0", lat0_deg), ("lon0", lon0_deg), ("h0", h0)):
            if not math.isfinite(value):
                raise ValueError(f"origin {label} must be finite, got {value!r}")
        if not -90.0 <= lat0_deg <= 90.0:
            raise ValueError(f"origin latitude {lat0_deg} deg outside [-90, 90]")
        if not -180.0 <= lon0_deg <= 180.0:
            raise ValueError(f"origin longitude {lon0_deg} deg outside [-180, 180]")
        self.lat0_deg = float(lat0_deg)
        self.lon0_deg = float(lon0_deg)
        self.h0 = float(h0)
        self._x0, self._y0, self._z0 = geodetic_to_ecef(lat0_deg, lon0_deg, h0)
        lat0 = math.radians(lat0_deg)
        lon0 = math.radians(lon0_deg)
        self._sl = math.sin(lat0)
        self._cl = math.cos(lat0)
        self._so = math.sin(lon0)
        self._co = math.cos(lon0)

    @property
    def origin(self) -> tuple[float, float, float]:
        """The origin as (lat0 deg, lon0 deg, h0 m)."""
        return self.lat0_deg, self.lon0_deg, self.h0

    def ecef_to_enu(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """ECEF (m) -> (east, north, up) m in this plane."""
        dx = x - self._x0
        dy = y - self._y0
        dz = z - self._z0
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        east = -so * dx + co * dy
        north = -sl * co * dx - sl * so * dy + cl * dz
        up = cl * co * dx + cl * so * dy + sl * dz
        return east, north, up

    def enu_to_ecef(self, east: float, north: float, up: float) -> tuple[float, float, float]:
        """(east, north, up) m in this plane -> ECEF (m)."""
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        x = self._x0 - so * east - sl * co * north + cl * co * up
        y = self._y0 + co * east - sl * so * north + cl * so * up
        z = self._z0 + cl * north + sl * up
        return x, y, z

    def to_enu(self, lat_deg: float, lon_deg: float, h: float = 0.0) -> tuple[float, float, float]:
        """WGS-84 geodetic (deg, deg, m) -> (east, north, up) m around the origin."""
        return self.ecef_to_enu(*geodetic_to_ecef(lat_deg, lon_deg, h))

    def to_geodetic(self, east: float, north: float, up: float) -> tuple[float, float, float]:
        """(east, north, up) m around the origin -> WGS-84 (lat deg, lon deg, h m)."""
        return ecef_to_geodetic(*self.enu_to_ecef(east, north, up))

    def __repr__(self) -> str:
        return f"LocalTangentPlane({self.lat0_deg!r}, {self.lon0_deg!r}, {self.h0!r})"
