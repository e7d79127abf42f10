"""The pose signals' names: one vocabulary for the telemetry, the simulator, the logs, the
bench's truth and the analysis tools.

- ``x``, ``y``, ``phi``: ALWAYS the controller's pose estimate (what the robot believes).
- ``x_true``, ``y_true``, ``phi_true``: the true pose, known only to a simulator or the
  bench (a robot's telemetry carries NaN, as the TICK record's optional fields).

Units m, m, rad; world frame ENU on a local tangent plane (x east, y north), ``phi`` the
heading from +x, counter-clockwise, wrapped to (-pi, pi] (docs/model.md, conventions).
These are the names of the TICK record (firmware/io/telemetry.py) and so of every MCAP
log; ``tmrctl.hil.sim.SIGNALS``, the batch engine, ``tmrctl.host.log.load`` and the demo
use them too, so no tool renames one into the other.

A consumer that wants "where the robot actually went" (tracking metrics, figures) asks
:func:`actual_path`, which says which of the two it chose (:func:`path_source`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

ESTIMATE: tuple[str, str, str] = ("x", "y", "phi")
"""The controller's pose estimate: m, m, rad, world frame."""
TRUTH: tuple[str, str, str] = ("x_true", "y_true", "phi_true")
"""The true pose (simulator, bench): m, m, rad, world frame; NaN on a robot."""
SPROCKET: tuple[str, str] = ("w_l", "w_r")
"""The sprocket speeds the controller measures (the encoders' speed trackers), rad/s."""
SPROCKET_TRUE: tuple[str, str] = ("w_l_true", "w_r_true")
"""The true sprocket speeds (simulator, bench), rad/s. The simulator's true body
velocities are ``v_x_true, v_y_true, w_true`` (m/s, m/s, rad/s, body frame REP-103)."""
SLIP_ESTIMATE: tuple[str, str] = ("s_l_hat", "s_r_hat")
"""The slip observer's estimate of the longitudinal slip ratios (eq 3)."""
SLIP_TRUE: tuple[str, str] = ("s_l", "s_r")
"""The true slip ratios (simulator, bench; NaN on a robot). The slip is the one signal
with the hat on its estimate: a robot has no measurement of it, only the observer's."""


def has_truth(sig: Mapping[str, Any]) -> bool:
    """True if ``sig`` carries the true position at every sample (a simulator's or
    bench's signals); a robot's have none (absent or NaN)."""
    xt, yt = sig.get("x_true"), sig.get("y_true")
    if xt is None or yt is None or len(xt) == 0:
        return False
    return bool(np.isfinite(xt).all() and np.isfinite(yt).all())


def path_source(sig: Mapping[str, Any]) -> str:
    """Which pose :func:`actual_path` gives: "true" or "estimate"."""
    return "true" if has_truth(sig) else "estimate"


def actual_path(sig: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The path the robot drove, (x, y) arrays: the true position where the signals know
    it (:func:`has_truth`), else the controller's estimate."""
    if has_truth(sig):
        return sig["x_true"], sig["y_true"]
    return sig["x"], sig["y"]


def actual_sprocket_speeds(sig: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The sprocket speeds, (w_l, w_r) arrays: the true ones where the signals carry them
    (a simulator's), else the measured ones (a robot's log)."""
    wl, wr = sig.get("w_l_true"), sig.get("w_r_true")
    if wl is not None and wr is not None and len(wl) and np.isfinite(wl).all() \
            and np.isfinite(wr).all():
        return wl, wr
    return sig["w_l"], sig["w_r"]


def without_truth(sig: Mapping[str, Any]) -> dict[str, Any]:
    """The signals without the true pose and sprocket speeds: what a robot would have
    recorded (so that :func:`actual_path` of it is the estimate, e.g. to draw the
    estimate beside the truth)."""
    return {k: v for k, v in sig.items() if k not in TRUTH and k not in SPROCKET_TRUE}
