"""Tracking, observer and actuation metrics: one implementation for sim, bench and replay.

Inputs are arrays sampled on a uniform time grid (the inner loop's ticks).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from tmrctl.firmware import signals

SS_START = 5.0  # s: "steady state" starts here
SLIP_DEFINED_SPEED = 0.2  # m/s: obs_* only where both sprockets drive at least this
DIVERGE_XT = 0.5  # m: cross-track error beyond this after SS_START: diverged
STALL_WINDOW = 2.0  # s: a stall is the robot covering < STALL_SHARE of the path's way
STALL_SHARE = 0.2  # in a window of this length while the path moves >= STALL_MIN
STALL_MIN = 0.2  # m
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


def path_errors(x: np.ndarray, y: np.ndarray, x_d: np.ndarray, y_d: np.ndarray,
                phi_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross-track error (distance from the robot to the nearest point of the path the
    run's reference traced, projected onto that point's segments) and along-track error
    (time-indexed position error along the reference heading, + ahead), both in m.

    Cross-track does not depend on timing: a robot that lags behind on the path has
    none. Where a path crosses itself (the figure-8's centre) the nearest branch is
    taken, which can only understate the error there.

    The nearest sample is the one a k-d tree over the samples finds; a compiled grid
    search (``tmrctl.firmware.nearest``) finds it for almost every point and leaves the
    rest (ties, points far from the path) to the k-d tree itself (all of them while the
    search is not compiled)."""
    n = len(x)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    along = np.cos(phi_d) * (x - x_d) + np.sin(phi_d) * (y - y_d)
    ok = np.isfinite(x_d) & np.isfinite(y_d)
    finite = int(ok.sum())
    if finite < 2:
        return np.hypot(x - x_d, y - y_d), along
    if finite == len(ok):
        px, py, guess = x_d, y_d, None  # the guess: the same tick's sample
    else:
        px, py, guess = x_d[ok], y_d[ok], np.cumsum(ok) - 1
    i = nearest_sample(px, py, x, y, guess)
    pts = np.stack([px, py], 1)
    best = np.full(n, np.inf)
    p = np.stack([x, y], 1)
    for j0 in (i - 1, i):  # the segments on either side of the nearest sample
        j0 = np.clip(j0, 0, len(pts) - 2)
        a, b = pts[j0], pts[j0 + 1]
        ab = b - a
        L2 = np.einsum("ij,ij->i", ab, ab)
        u = np.where(L2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1), 0)
        u = np.clip(u, 0.0, 1.0)
        d = np.hypot(*(p - a - u[:, None] * ab).T)
        best = np.minimum(best, d)
    best[~np.isfinite(x) | ~np.isfinite(y)] = np.inf
    return best, along


def nearest_sample(px: np.ndarray, py: np.ndarray, x: np.ndarray, y: np.ndarray,
                   guess: np.ndarray | None = None) -> np.ndarray:
    """Index of the sample (px, py) (finite) nearest to each point (x, y): the index
    ``scipy.spatial.cKDTree(np.stack([px, py], 1)).query`` gives. ``guess`` (per point,
    optional; by default the point's own index): a sample likely near it, which only
    speeds the search up."""
    from tmrctl.firmware import nearest

    if nearest.ready():
        i, flag = nearest.nearest_vertex(px, py, x, y, guess)
    else:  # not compiled yet (a cold cache): the k-d tree, the same answer
        i, flag = np.zeros(len(x), dtype=np.int64), np.isfinite(x) & np.isfinite(y)
    if flag.any():
        from scipy.spatial import cKDTree

        i[flag] = cKDTree(np.stack([px, py], 1)).query(np.stack([x[flag], y[flag]], 1))[1]
    return i


def path_tracking(t: np.ndarray, x: np.ndarray, y: np.ndarray, x_d: np.ndarray,
                  y_d: np.ndarray, phi_d: np.ndarray) -> dict[str, Any]:
    """xt_rms/xt_max (cross-track, whole run), xt_ss_rms/xt_ss_max (t >= 5 s), and the
    same for along-track (at_*); ``diverged_by`` names why a run diverged (cross-track
    error beyond DIVERGE_XT in steady state, a stall, a non-finite state) or is None."""
    xt, at = path_errors(x, y, x_d, y_d, phi_d)
    out: dict[str, Any] = {}
    ss = t >= SS_START
    for name, e in (("xt", xt), ("at", np.abs(at))):
        for suffix, m in (("", np.ones(len(t), dtype=bool)), ("_ss", ss)):
            v = e[m]
            out[f"{name}{suffix}_rms"] = _f(np.sqrt(np.mean(v * v))) if len(v) else None
            out[f"{name}{suffix}_max"] = _f(v.max()) if len(v) else None
    why = None
    if len(t) and not (np.isfinite(x).all() and np.isfinite(y).all()):
        why = "a non-finite state"
    elif ss.any() and xt[ss].max() > DIVERGE_XT:
        k = int(np.argmax(ss & (xt > DIVERGE_XT)))
        why = f"cross-track error {xt[k]:.2f} m > {DIVERGE_XT} m at t = {t[k]:.2f} s"
    elif len(t) > 2:
        dt = float(t[1] - t[0])
        w = max(1, int(round(STALL_WINDOW / dt)))
        if len(t) > w:
            sr = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
            sd = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x_d), np.diff(y_d)))])
            dr, dd = sr[w:] - sr[:-w], sd[w:] - sd[:-w]
            stall = (dd >= STALL_MIN) & (dr < STALL_SHARE * dd)
            if stall.any():
                k = int(np.argmax(stall)) + w
                why = (f"stalled: moved {dr[k - w]:.2f} m while the path moved "
                       f"{dd[k - w]:.2f} m in the {STALL_WINDOW:g} s before t = {t[k]:.2f} s")
    out["diverged_by"] = why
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


ABUSE_SAT_FRAC = 0.01  # share of ticks at the torque limit that is abuse
ABUSE_HP_SHARE = 0.01  # torque_hp_rms beyond this share of torque_max is abuse


def actuator_abuse(m: Mapping[str, Any], torque_max: float) -> str | None:
    """One line saying how the drives are abused (torque at its limit too often, torque
    content above 10 Hz too high), or None; judged even where tracking is good."""
    parts = []
    sat, hp = m.get("sat_frac"), m.get("torque_hp_rms")
    if sat is not None and sat > ABUSE_SAT_FRAC:
        parts.append(f"{100 * sat:.1f} % of ticks at the torque limit "
                     f"(threshold {100 * ABUSE_SAT_FRAC:g} %)")
    if hp is not None and hp > ABUSE_HP_SHARE * torque_max:
        parts.append(f"torque RMS above {HP_CUTOFF:g} Hz {hp:.3g} N m "
                     f"(threshold {ABUSE_HP_SHARE * torque_max:.3g} N m)")
    return "actuator abuse: " + "; ".join(parts) if parts else None


def compute(sig: Mapping[str, np.ndarray], torque_max: float, r: float = 0.1,
            hold_speed: float = 0.05, path: dict[str, Any] | None = None) -> dict[str, Any]:
    """All metrics of a run from its recorded signals (names of tmrctl.firmware.signals,
    as tmrctl.hil.sim.SIGNALS). Tracking is judged on :func:`signals.actual_path`: the true
    pose where the signals have it, else the estimate. ``path``: path_tracking's result on
    that path, where the caller has it already."""
    t = sig["t"]
    out: dict[str, Any] = {}
    x, y = signals.actual_path(sig)
    out.update(tracking(t, x, y, sig["x_d"], sig["y_d"]))
    if "phi_d" in sig:
        out.update(path if path is not None else
                   path_tracking(t, x, y, sig["x_d"], sig["y_d"], sig["phi_d"]))
    if "speed_limited" in sig:
        out["speed_limited_frac"] = _f(float(np.mean(sig["speed_limited"] > 0.5))) \
            if len(t) else None
    if "s_l_hat" in sig and np.isfinite(sig["s_l_hat"]).any():
        # slip is judged only where it is defined: both tracks driven at a speed where
        # 1 - v/(r w) does not blow up (near a reversing track it is meaningless)
        vmin = max(hold_speed, SLIP_DEFINED_SPEED)
        w_l, w_r = signals.actual_sprocket_speeds(sig)
        valid = (np.abs(r * w_l) > vmin) & (np.abs(r * w_r) > vmin)
        out.update(observer(t, [sig["s_l"], sig["s_r"]], [sig["s_l_hat"], sig["s_r_hat"]],
                            valid))
    else:
        out.update(obs_max=None, obs_rms=None)
    out.update(actuation(t, [sig["T_l"], sig["T_r"]], torque_max, sig.get("sat")))
    return out
