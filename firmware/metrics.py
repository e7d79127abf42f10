"""Tracking, observer and actuation metrics: one implementation for sim, bench and replay.

Inputs are arrays sampled on a uniform time grid (the inner loop's ticks).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

SS_START = 5.0  # s: "steady state" starts here
OBS_START = 2.0  # s: the observer is judged from here
HP_CUTOFF = 10.0  # Hz: torque_hp_rms is the torque content above this


def _f(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def tracking(t: np.ndarray, x: np.ndarray, y: np.ndarray, x_d: np.ndarray, y_d: np.ndarray
             ) -> dict[str, float | None]:
    """e_max, e_mean, e_mse (whole run) and ss_rms, ss_max (t >= 5 s) of the position error."""
    e = np.hypot(x - x_d, y - y_d)
    out: dict[str, float | None] = {"e_max": None, "e_mean": None, "e_mse": None,
                                    "ss_rms": None, "ss_max": None}
    if len(e) == 0:
        return out
    out.update(e_max=_f(e.max()), e_mean=_f(e.mean()), e_mse=_f(np.mean(e * e)))
    ss = e[t >= SS_START]
    if len(ss):
        out.update(ss_rms=_f(np.sqrt(np.mean(ss * ss))), ss_max=_f(ss.max()))
    return out


def observer(t: np.ndarray, s_true: list[np.ndarray], s_hat: list[np.ndarray],
             valid: np.ndarray | None = None) -> dict[str, float | None]:
    """obs_max, obs_rms: slip estimate against the true slip, both tracks, t >= 2 s."""
    m = t >= OBS_START
    if valid is not None:
        m &= valid
    errs = [np.abs(h[m] - s[m]) for s, h in zip(s_true, s_hat, strict=True)]
    err = np.concatenate(errs) if errs else np.array([])
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {"obs_max": None, "obs_rms": None}
    return {"obs_max": _f(err.max()), "obs_rms": _f(np.sqrt(np.mean(err * err)))}


def high_pass(x: np.ndarray, dt: float, cutoff_hz: float) -> np.ndarray:
    """x minus its Gaussian low-pass, edges reflected (no leakage from the window's ends).

    The low-pass gain is 1/2 (-6 dB in amplitude) at cutoff_hz, where low-pass and
    high-pass cross."""
    sigma = math.sqrt(math.log(2.0)) / (math.sqrt(2.0) * math.pi * cutoff_hz)  # seconds
    half = max(1, int(4.0 * sigma / dt))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) * dt / sigma) ** 2)
    k /= k.sum()
    if len(x) <= half:
        return x - x.mean()
    padded = np.pad(x, half, mode="reflect")
    return x - np.convolve(padded, k, mode="valid")


def actuation(t: np.ndarray, torques: list[np.ndarray], torque_max: float,
              sat: np.ndarray | None = None) -> dict[str, float | None]:
    """torque_tv (total variation per second, t >= 5 s, mean over tracks), torque_hp_rms
    (RMS of the torque content above 10 Hz, t >= 5 s), sat_frac (share of ticks at the
    torque limit on either track, whole run)."""
    out: dict[str, float | None] = {"torque_tv": None, "torque_hp_rms": None, "sat_frac": None}
    if len(t) < 4:
        return out
    dt = float(np.median(np.diff(t)))
    m = t >= SS_START
    if m.sum() >= 4:
        span = m.sum() * dt
        out["torque_tv"] = _f(np.mean([np.abs(np.diff(T[m])).sum() / span for T in torques]))
        hp = [high_pass(T, dt, HP_CUTOFF)[m] for T in torques]
        out["torque_hp_rms"] = _f(np.sqrt(np.mean(np.concatenate(hp) ** 2)))
    if sat is None:
        at = np.zeros(len(t), dtype=bool)
        for T in torques:
            at |= np.abs(T) >= 0.999 * torque_max
    else:
        at = sat > 0.5
    out["sat_frac"] = _f(at.mean())
    return out


def compute(sig: Mapping[str, np.ndarray], torque_max: float, r: float = 0.1,
            hold_speed: float = 0.05) -> dict[str, Any]:
    """All metrics of a run from its recorded signals (names as in tmrctl.hil.sim.SIGNALS)."""
    t = sig["t"]
    out: dict[str, Any] = {}
    out.update(tracking(t, sig["x"], sig["y"], sig["x_d"], sig["y_d"]))
    if "s_l_hat" in sig and np.isfinite(sig["s_l_hat"]).any():
        valid = (np.abs(r * sig["w_l"]) > hold_speed) & (np.abs(r * sig["w_r"]) > hold_speed)
        out.update(observer(t, [sig["s_l"], sig["s_r"]], [sig["s_l_hat"], sig["s_r_hat"]],
                            valid))
    else:
        out.update(obs_max=None, obs_rms=None)
    out.update(actuation(t, [sig["T_l"], sig["T_r"]], torque_max, sig.get("sat")))
    return out
