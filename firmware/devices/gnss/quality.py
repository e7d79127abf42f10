"""GNSS solution quality: one ranked encoding for the receiver, the estimator and the
supervisor (NMEA GGA's codes are read once, here)."""

from __future__ import annotations

import enum


class Quality(enum.IntEnum):
    """GNSS solution quality, ordered from worst to best (GGA quality 0, 1, 2, 5, 4)."""

    NONE = 0
    SINGLE = 1
    DGPS = 2
    FLOAT = 3
    FIXED = 4


# GGA quality indicator -> Quality; 3 (PPS), 6 (dead reckoning), 7 (manual), 8 (simulator)
# are not GNSS positions the controller may trust: NONE.
GGA_QUALITY: dict[int, Quality] = {
    0: Quality.NONE,
    1: Quality.SINGLE,
    2: Quality.DGPS,
    4: Quality.FIXED,
    5: Quality.FLOAT,
}




def from_gga(code: int) -> Quality:
    """NMEA GGA quality indicator -> Quality (codes that are no trusted position: NONE)."""
    return GGA_QUALITY.get(code, Quality.NONE)


def quality_from_name(name: str) -> Quality:
    """'fixed' | 'float' | 'dgps' | 'single' | 'none' -> Quality; ValueError otherwise."""
    try:
        return Quality[str(name).upper()]
    except KeyError:
        raise ValueError(
            f"unknown GNSS quality {name!r}; use one of fixed, float, dgps, single"
        ) from None
