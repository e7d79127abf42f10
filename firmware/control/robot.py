"""The robot: parameters (Table 1 + assumed values) and the slip kinematics (eqs 1-8).

Conventions (docs/model.md): body x forward, y left; yaw rate w > 0 counter-clockwise,
i.e. when the RIGHT track is faster; left track at y = +b/2, right track at y = -b/2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from tmrctl.firmware.config_records import RobotConfig

G = 9.81  # m/s^2


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of the tracked robot; every field is a config key [robot]."""

    m: float = 16.3
    b: float = 0.65
    L: float = 0.681
    track_width: float = 0.11
    r: float = 0.10
    Iz: float = 1.5
    J: float = 0.05
    mu_w: float = 0.05
    torque_max: float = 10.0
    wheel_speed_max: float = 25.0
    torque_lag: float = 0.002
    counts_per_rev: int = 8192

    @classmethod
    def from_config(cls, section: RobotConfig) -> RobotParams:
        """The parameters of the validated [robot] section (its record)."""
        return cls(**{f.name: getattr(section, f.name) for f in fields(cls)})


def track_speeds(r: float, w_l: float, w_r: float, s_l: float, s_r: float) -> tuple[float, float]:
    """Eq 3: track speeds over ground from sprocket speeds and longitudinal slip."""
    return r * w_l * (1.0 - s_l), r * w_r * (1.0 - s_r)


def body_velocity(v_l: float, v_r: float, b: float) -> tuple[float, float]:
    """Eqs 5-6 (corrected): forward speed and yaw rate from the two track speeds."""
    return 0.5 * (v_l + v_r), (v_r - v_l) / b


def icr_offset(v_x: float, w: float, L: float, mu_t: float) -> float:
    """Eq 2 (corrected): forward offset eps of the instantaneous centre of rotation.

    The lateral friction of the tracks must supply the centripetal force m v_x w; with a
    uniform load that needs eps = L v_x |w| / (2 mu_t g), limited to |eps| < L/2.
    """
    if mu_t <= 0.0:
        return 0.0
    eps = L * v_x * abs(w) / (2.0 * mu_t * G)
    lim = 0.5 * L * 0.999
    return lim if eps > lim else (-lim if eps < -lim else eps)


def side_slip_velocity(w: float, eps: float) -> float:
    """Eq 8: lateral body velocity v_y = -w eps (the CoM slides out of the turn)."""
    return -w * eps


def side_slip_angle(v_x: float, v_y: float) -> float:
    """Eq 2, second line (corrected): alpha = atan(v_y / v_x)."""
    return math.atan2(v_y, v_x) if v_x != 0.0 or v_y != 0.0 else 0.0


def pose_rates(phi: float, v_x: float, v_y: float, w: float) -> tuple[float, float, float]:
    """Eq 7 (corrected): world-frame pose rates from body velocity (x', y', phi')."""
    c = math.cos(phi)
    s = math.sin(phi)
    return v_x * c - v_y * s, v_x * s + v_y * c, w


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi
