"""The batch engine: campaign runs stepped fast, numba-compiled over plain-float state.

A twin of `tmrctl sim`'s closed loop (``tmrctl.hil.sim.run``): the terrain plant
(``TerrainPlant``), the simulated sensors (``SimSensors``, with CPython's own Mersenne
Twister and Gaussian so that a run draws exactly the noise the object path draws), and
the firmware's control step (``ControlStack``: wheel-speed trackers and pose estimator,
slip observer, upper SMC or PID law, lower super-twisting or PI loops, the chained
controller between them), each a compiled function over a float64 state array.

There is still one control law: the twin takes every parameter and every initial state
from the firmware's own objects, built by ``sim.build`` from the run's config, and
tests/hil/test_batch_engine.py holds every metric of a run equal to the object path's
(within 1e-6 relative; in practice bit for bit: the same IEEE operations in the same
order, no fast-math). Whatever the twin does not implement is refused by
:func:`unsupported`, and the caller runs that config on the object path.

Runs of one shape (trajectory, soft start, duration, inner rate) share their reference
table: the trajectory is sampled once per shape in Python (so every trajectory kind,
CSV files included, is the firmware's own ``Trajectory.sample``), and each run is one
call of the compiled loop. The metrics are ``sim.result_metrics`` on the recorded
signals, as in `tmrctl sim`.

The estimator is one group of functions (``tracker_update``, ``est_propagate``,
``est_correct_gnss``, ``est_fuse`` and ``estimate``: the firmware's error-state EKF), so
that a new estimator is ported in one place. Where CPython's ``math`` differs from libm
in the last bit, the twin computes as CPython does (``hypot``, ``sq``).
"""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys
import tempfile
import time
import zlib
from collections import OrderedDict
from typing import Any

import numpy as np
from numba import njit

from tmrctl.firmware import signals
from tmrctl.firmware.config import Config
from tmrctl.firmware.control import kinematic as upper_mod
from tmrctl.firmware.control import robot as robot_mod
from tmrctl.firmware.control.kinematic import IntegralSlidingModeKinematics
from tmrctl.firmware.control.speed_loops import SuperTwistingSpeedLoop
from tmrctl.hil import plant as plant_mod
from tmrctl.hil import sim
from tmrctl.hil.plant import TerrainPlant


def _probe() -> None:
    """Nothing: decorated once to learn whether numba can cache this module's code."""


def _can_cache() -> bool:
    """Whether numba can keep the compiled engine on disk: in ``__pycache__`` beside this
    file, else (a read-only install) in the user's cache folder, or NUMBA_CACHE_DIR. With
    none writable numba refuses ``cache=True`` outright (RuntimeError at decoration); the
    engine then compiles in each process instead of failing to import."""
    try:
        njit(cache=True)(_probe)
    except RuntimeError:
        return False
    return True


JIT = {"cache": _can_cache(), "fastmath": False, "error_model": "numpy", "nogil": True}
TWOPI = 2.0 * math.pi

# --- state and parameter layouts (indices into float64 arrays) ---

# plant state
(P_X, P_Y, P_PHI, P_VX, P_VY, P_W, P_WL, P_WR, P_THL, P_THR, P_TL, P_TR, P_SL, P_SR, P_FL,
 P_FR, P_T, P_ZL, P_ZR, P_N) = range(20)
# plant parameters
(Q_M, Q_B, Q_L, Q_R, Q_IZ, Q_J, Q_MUW, Q_TMAX, Q_LAG, Q_MU, Q_K, Q_MUROLL, Q_MUT, Q_SLOPE,
 Q_SIGMA, Q_G, Q_VROLL, Q_VTURN, Q_LAGA, Q_COSA, Q_NLOAD, Q_N) = range(22)
# sensors: parameters and state (the GNSS fixes in flight are a ring in their own array)
(S_KENC, S_PERIOD, S_NOISE, S_LAT, S_VNOISE, S_HASGYRO, S_GNOISE, S_GBIAS, S_HASHD,
 S_HNOISE, S_NEXT, S_HEAD, S_COUNT, S_N) = range(14)
# the random generator: CPython's MT19937 words, its index, and the cached Gaussian
(R_INDEX, R_HASNEXT, R_NEXT, R_N) = range(4)
# wheel-speed tracker
(T_THETA, T_W, T_DT, T_L1, T_L2, T_STARTED, T_BW, T_RATE, T_N) = range(9)
# pose estimator (the EKF): parameters and state (E_CX, E_CY, E_CP: every correction so
# far, applied or pending; less E_PX, E_PY, E_PP the part applied)
(E_R, E_B, E_L, E_MUT, E_HASGYRO, E_LAT, E_MINCOURSE, E_BLEND, E_REINIT, E_HN, E_X, E_Y,
 E_PHI, E_VX, E_VY, E_W, E_SSCALE, E_YSCALE, E_GBIAS, E_STURN, E_GVX, E_GOK, E_PX,
 E_PY, E_PP, E_CX, E_CY, E_CP, E_HI, E_NH, E_FIXES, E_REJ, E_REJROW, E_HKNOWN, E_LFT, E_LFE,
 E_LFN, E_TF, E_PSIG, E_VSIG, E_HSIG, E_ARW, E_BIASRW, E_SPEEDRW, E_TURNRW, E_ODOA, E_ODOC,
 E_YAWREL, E_ODOT, E_SIDE, E_G, E_TWO, E_ODOACC, E_VEF, E_ACCERR, E_SFORCE, E_FRW, E_FLP,
 E_FLIN, E_SOUT, E_J, E_MUW, E_FL, E_FR, E_WLP, E_WRP, E_DTC, E_GLP, E_JDT, E_FM,
 E_STILL2, E_N) = range(72)
# the stack's outputs to the controller
(C_X, C_Y, C_PHI, C_WL, C_WR, C_VMEAS, C_WMEAS, C_VOBS, C_N) = range(9)
# slip observer
(O_KAPPA, O_R, O_B, O_HOLD, O_SMIN, O_SMAX, O_FREEZE, O_VF, O_WF, O_VBF, O_WBF, O_SL, O_SR,
 O_ZV, O_ZW, O_DT, O_ALPHA, O_STARTED, O_N) = range(19)
# upper (kinematic) controller: parameters and state
(U_R, U_B, U_KY, U_WMAX, U_INTLIM, U_SCMIN, U_SCMAX, U_CRABC, U_EPSMAX, U_DWMAX, U_YAWTOL,
 U_LAM, U_A1, U_A2, U_KA0, U_KB0, U_KAMAX, U_KBMAX, U_DEAD, U_LEAK, U_SLIPCOMP, U_LAGDECAY,
 U_KR, U_KP, U_KI, U_EX, U_EY, U_EPHI, U_SIGMA, U_VCMD, U_WCMD, U_WLREF, U_WRREF, U_DWLREF,
 U_DWRREF, U_INTEX, U_INTSIG, U_LIMITED, U_CRAB, U_DCRAB, U_VYD, U_LAGGING, U_K1, U_K2, U_K5,
 U_K6, U_S1, U_S3, U_CRABMAX, U_YAWDB, U_SPEEDTOL, U_SPEEDLAG, U_N) = range(53)
# lower (wheel-speed) loop: parameters and state
(L_J, L_MUW, L_TMAX, L_LAG, L_MU1, L_MU2, L_MU3, L_MU4, L_DELTAS, L_X2MAX, L_INVDI, L_KP,
 L_KI, L_TORQUE, L_SAT, L_E, L_X2, L_DT, L_INVD, L_INTEG, L_N) = range(21)
# chained controller
(K_SMC, K_HASOBS, K_OUTER, K_TICK, K_TOUTER, K_WLREF, K_WRREF, K_TL, K_TR, K_STARTED,
 K_N) = range(11)

# the EKF's error state (x, y, phi, u, k_v, k_w, k_f)
(X_X, X_Y, X_P, X_U, X_K, X_KW, X_KF) = range(7)
X_N = 7
E_NACC = 16  # the odometry integrals
E_HW = 28  # a history entry's values

MT_N, MT_M = 624, 397
RING = 64  # GNSS fixes in flight, at least (latency x rate + 2 is allocated)


# --- CPython's random.Random, for the same noise as SimSensors ---

@njit(**JIT)
def _mt_refill(mt: np.ndarray) -> None:
    """MT19937's generation step, as _randommodule.c genrand_uint32 does it."""
    for kk in range(MT_N - MT_M):
        y = (mt[kk] & 0x80000000) | (mt[kk + 1] & 0x7FFFFFFF)
        mt[kk] = mt[kk + MT_M] ^ (y >> 1) ^ (0x9908B0DF if y & 1 else 0)
    for kk in range(MT_N - MT_M, MT_N - 1):
        y = (mt[kk] & 0x80000000) | (mt[kk + 1] & 0x7FFFFFFF)
        mt[kk] = mt[kk + (MT_M - MT_N)] ^ (y >> 1) ^ (0x9908B0DF if y & 1 else 0)
    y = (mt[MT_N - 1] & 0x80000000) | (mt[0] & 0x7FFFFFFF)
    mt[MT_N - 1] = mt[MT_M - 1] ^ (y >> 1) ^ (0x9908B0DF if y & 1 else 0)


@njit(**JIT)
def _genrand(mt: np.ndarray, rs: np.ndarray) -> int:
    i = int(rs[R_INDEX])
    if i >= MT_N:
        _mt_refill(mt)
        i = 0
    y = mt[i]
    rs[R_INDEX] = i + 1
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y


@njit(**JIT)
def rng_random(mt: np.ndarray, rs: np.ndarray) -> float:
    """random.random(): 53 bits from two words."""
    a = _genrand(mt, rs) >> 5
    b = _genrand(mt, rs) >> 6
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0)


@njit(**JIT)
def rng_gauss(mt: np.ndarray, rs: np.ndarray, mu: float, sigma: float) -> float:
    """random.gauss(mu, sigma), with its cached second value."""
    if rs[R_HASNEXT] != 0.0:
        z = rs[R_NEXT]
        rs[R_HASNEXT] = 0.0
    else:
        x2pi = rng_random(mt, rs) * TWOPI
        g2rad = math.sqrt(-2.0 * math.log(1.0 - rng_random(mt, rs)))
        z = math.cos(x2pi) * g2rad
        rs[R_NEXT] = math.sin(x2pi) * g2rad
        rs[R_HASNEXT] = 1.0
    return mu + z * sigma


def rng_state(rng: random.Random) -> tuple[np.ndarray, np.ndarray]:
    """The state of a ``random.Random`` as the compiled functions take it."""
    _, words, gauss_next = rng.getstate()
    mt = np.array(words[:MT_N], dtype=np.int64)
    rs = np.zeros(R_N)
    rs[R_INDEX] = words[MT_N]
    if gauss_next is not None:
        rs[R_HASNEXT], rs[R_NEXT] = 1.0, gauss_next
    return mt, rs


# --- small functions shared by the parts (as in tmrctl.firmware.control.robot) ---

@njit(**JIT)
def wrap_angle(a: float) -> float:
    a = np.fmod(a + math.pi, 2.0 * math.pi)  # exact, as math.fmod
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


@njit(**JIT)
def icr_offset(v_x: float, w: float, L: float, mu_t: float, G: float) -> float:
    if mu_t <= 0.0:
        return 0.0
    eps = L * v_x * abs(w) / (2.0 * mu_t * G)
    lim = 0.5 * L * 0.999
    return lim if eps > lim else (-lim if eps < -lim else eps)


# --- the terrain plant (tmrctl.hil.plant.TerrainPlant) ---

@njit(**JIT)
def janosi(j: float, K: float) -> float:
    x = abs(j) / K
    g = x * (0.5 - x / 6.0) if x < 1e-4 else 1.0 - (1.0 - math.exp(-x)) / x
    return g if j >= 0.0 else -g


@njit(**JIT)
def turning_resistance(w: float, v_x: float, eps: float, m: float, L: float, b: float,
                       mu_t: float, G: float, V_TURN: float) -> float:
    return (mu_t * m * G * (L * L - 4.0 * eps * eps) / (4.0 * L)
            / (0.925 * abs(w) + 0.15 * (abs(v_x) + V_TURN) / b))


@njit(**JIT)
def lateral_velocity(v_y: float, v_y_grip: float, v_x: float, w: float, mu_t: float,
                     dt: float, G: float) -> float:
    demand = w * v_x
    lim = mu_t * G
    if -lim < demand < lim:
        return v_y_grip
    return v_y + dt * ((lim if demand > 0.0 else -lim) - demand)


@njit(**JIT)
def plant_constants(q: np.ndarray, dt: float) -> None:
    """What TerrainPlant.step computes afresh each step but is fixed for a run at step dt
    (the same expressions, so the same values): the drive lag's factor, cos of the grade,
    the load per track."""
    tau = q[Q_LAG]
    q[Q_LAGA] = 1.0 - math.exp(-dt / tau) if tau > 0.0 else 1.0
    grade = q[Q_SLOPE]
    cos_a = 1.0 / math.sqrt(1.0 + grade * grade)
    q[Q_COSA] = cos_a
    q[Q_NLOAD] = 0.5 * q[Q_M] * q[Q_G] * cos_a


@njit(**JIT)
def plant_step(s: np.ndarray, q: np.ndarray, dt: float, T_l: float, T_r: float) -> None:
    """TerrainPlant.step (brakes released, as in simulation); plant_constants(q, dt) first."""
    G, V_ROLL = q[Q_G], q[Q_VROLL]
    tm = q[Q_TMAX]
    T_l = tm if T_l > tm else (-tm if T_l < -tm else T_l)
    T_r = tm if T_r > tm else (-tm if T_r < -tm else T_r)
    a = q[Q_LAGA]
    s[P_TL] += a * (T_l - s[P_TL])
    s[P_TR] += a * (T_r - s[P_TR])
    grade = q[Q_SLOPE]
    cos_a = q[Q_COSA]
    m = q[Q_M]
    N = q[Q_NLOAD]
    muN = q[Q_MU] * N
    L = q[Q_L]
    sg = q[Q_SIGMA]
    jf = L / sg
    K = q[Q_K]
    F_l = muN * janosi(s[P_ZL] * jf, K)
    F_r = muN * janosi(s[P_ZR] * jf, K)
    s[P_FL] = F_l
    s[P_FR] = F_r
    r, J, mu_w = q[Q_R], q[Q_J], q[Q_MUW]
    w_l = s[P_WL] + dt * (s[P_TL] - r * F_l - mu_w * s[P_WL]) / J
    w_r = s[P_WR] + dt * (s[P_TR] - r * F_r - mu_w * s[P_WR]) / J
    s[P_WL] = w_l
    s[P_WR] = w_r
    b = q[Q_B]
    hb = 0.5 * b
    v_x, v_y, w = s[P_VX], s[P_VY], s[P_W]
    v_l = v_x - hb * w
    v_r = v_x + hb * w
    rr = q[Q_MUROLL] * N
    R_l = rr * math.tanh(v_l / V_ROLL)
    R_r = rr * math.tanh(v_r / V_ROLL)
    phi = s[P_PHI]
    c_phi = math.cos(phi)
    g_along = G * grade * cos_a * c_phi
    v_x += dt * ((F_l + F_r - R_l - R_r) / m - g_along + w * v_y)
    mu_t = q[Q_MUT]
    eps = icr_offset(v_x, w, L, mu_t, G)
    c = turning_resistance(w, v_x, eps, m, L, b, mu_t, G, q[Q_VTURN])
    Iz = q[Q_IZ]
    w = ((w + dt * hb * (F_r - F_l + R_l - R_r) / Iz)
         / (1.0 + dt * c / Iz))
    eps = icr_offset(v_x, w, L, mu_t, G)
    v_y = lateral_velocity(v_y, -w * eps, v_x, w, mu_t, dt, G)
    s[P_VX], s[P_VY], s[P_W] = v_x, v_y, w
    v_l = v_x - hb * w
    v_r = v_x + hb * w
    ul, ur = r * w_l, r * w_r
    s[P_ZL] = (s[P_ZL] + dt * (ul - v_l)) / (1.0 + dt * max(abs(ul), abs(v_l)) / sg)
    s[P_ZR] = (s[P_ZR] + dt * (ur - v_r)) / (1.0 + dt * max(abs(ur), abs(v_r)) / sg)
    s[P_SL] = 1.0 - v_l / ul if abs(ul) > 0.05 else 0.0
    s[P_SR] = 1.0 - v_r / ur if abs(ur) > 0.05 else 0.0
    c, sn = c_phi, math.sin(phi)
    s[P_X] += (v_x * c - v_y * sn) * dt
    s[P_Y] += (v_x * sn + v_y * c) * dt
    ph = phi + w * dt
    s[P_PHI] = ph - 2.0 * math.pi * np.floor((ph + math.pi) / (2.0 * math.pi))
    s[P_THL] += w_l * dt
    s[P_THR] += w_r * dt
    s[P_T] += dt


# --- the simulated sensors (tmrctl.hil.sensors.SimSensors) ---

@njit(**JIT)
def sensors_gnss(se: np.ndarray, ring: np.ndarray, mt: np.ndarray, rs: np.ndarray, t: float,
                 ps: np.ndarray, fix: np.ndarray) -> bool:
    """SimSensors.gnss: measure a fix when one is due; the oldest fix whose latency has
    passed goes to ``fix`` (east, north, v_east, v_north, heading or NaN)."""
    size = ring.shape[0]
    if t >= se[S_NEXT] - 1e-9:
        se[S_NEXT] += se[S_PERIOD]
        phi = ps[P_PHI]
        c, s = math.cos(phi), math.sin(phi)
        ve = ps[P_VX] * c - ps[P_VY] * s
        vn = ps[P_VX] * s + ps[P_VY] * c
        nv = se[S_VNOISE]
        hd = math.nan
        if se[S_HASHD] != 0.0:
            hd = phi + rng_gauss(mt, rs, 0.0, se[S_HNOISE])
        j = (int(se[S_HEAD]) + int(se[S_COUNT])) % size
        ring[j, 0] = t
        ring[j, 1] = t + se[S_LAT]
        ring[j, 2] = ps[P_X] + rng_gauss(mt, rs, 0.0, se[S_NOISE])
        ring[j, 3] = ps[P_Y] + rng_gauss(mt, rs, 0.0, se[S_NOISE])
        ring[j, 4] = ve + rng_gauss(mt, rs, 0.0, nv)
        ring[j, 5] = vn + rng_gauss(mt, rs, 0.0, nv)
        ring[j, 6] = hd
        se[S_COUNT] += 1.0
    if se[S_COUNT] > 0.0:
        h = int(se[S_HEAD])
        if ring[h, 1] <= t + 1e-9:
            for k in range(5):
                fix[k] = ring[h, k + 2]
            se[S_HEAD] = (h + 1) % size
            se[S_COUNT] -= 1.0
            return True
    return False


# --- the estimator (tmrctl.firmware.control.estimator) and ControlStack.estimate ---

@njit(**JIT)
def tracker_update(tr: np.ndarray, dt: float, theta: float) -> float:
    """WheelSpeedTracker.update."""
    if tr[T_STARTED] == 0.0:
        tr[T_THETA] = theta
        tr[T_STARTED] = 1.0
    if dt != tr[T_DT]:
        tr[T_DT] = dt
        wb = min(tr[T_BW], 0.3 / dt)
        tr[T_L1] = 1.4 * wb
        tr[T_L2] = wb * wb
    e = theta - tr[T_THETA]
    rate = tr[T_W] + tr[T_L1] * e
    tr[T_RATE] = rate
    tr[T_THETA] += dt * rate
    tr[T_W] += dt * tr[T_L2] * e
    return tr[T_W]


@njit(**JIT)
def _dl_mul(x: float, y: float) -> tuple[float, float]:
    t = x * 134217729.0
    xh = t - (t - x)
    xl = x - xh
    t = y * 134217729.0
    yh = t - (t - y)
    yl = y - yh
    p = xh * yh
    q = xh * yl + xl * yh
    z = p + q
    return z, p - z + q + xl * yl


@njit(**JIT)
def hypot(x: float, y: float) -> float:
    """math.hypot(x, y) as CPython 3.11 computes it (its vector_norm: lossless scaling
    and squaring, compensated sums, one differential correction), not libm's hypot."""
    ax, ay = abs(x), abs(y)
    mx = ax if ax > ay else ay
    if math.isinf(mx):
        return mx
    if math.isnan(x) or math.isnan(y):
        return math.nan
    if mx == 0.0:
        return mx
    _, max_e = math.frexp(mx)
    if max_e < -1023:
        return math.hypot(x, y)  # subnormal: not met in a run
    scale = math.ldexp(1.0, -max_e)
    csum, frac1, frac2 = 1.0, 0.0, 0.0
    for v in (x, y):
        v *= scale
        hi, lo = _dl_mul(v, v)
        sm = csum + hi
        frac2 += (csum - sm) + hi
        csum = sm
        frac1 += lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _dl_mul(-h, h)
    sm = csum + hi
    frac2 += (csum - sm) + hi
    csum = sm
    frac1 += lo
    v = csum - 1.0 + (frac1 + frac2)
    h += v / (2.0 * h)
    return h / scale


@njit(**JIT)
def sq(x: float, two: float) -> float:
    """x ** 2 as CPython computes it: libm's pow(x, 2.0), which may differ from x * x in
    the last bit (the exponent comes at run time, so the compiler cannot make it x * x)."""
    return math.pow(x, two)


@njit(**JIT)
def est_shift_history(es: np.ndarray, eh: np.ndarray, dx: float, dy: float, dphi: float
                      ) -> None:
    for j in range(int(es[E_HN])):
        eh[j, 1] = eh[j, 1] + dx
        eh[j, 2] = eh[j, 2] + dy
        eh[j, 3] = wrap_angle(eh[j, 3] + dphi)


@njit(**JIT)
def est_set_heading(es: np.ndarray, eh: np.ndarray, phi: float) -> None:
    d = wrap_angle(phi - es[E_PHI])
    es[E_PHI] = wrap_angle(phi)
    est_shift_history(es, eh, 0.0, 0.0, d)


@njit(**JIT)
def est_propagate(es: np.ndarray, ek: np.ndarray, eh: np.ndarray, t: float, dt: float,
                  w_l: float, w_r: float, has_gyro: bool, gyro: float, T_l: float,
                  T_r: float) -> None:
    """PoseEstimator.propagate."""
    r = es[E_R]
    ve = 0.5 * r * (w_l + w_r)
    if dt != es[E_DTC]:
        es[E_DTC] = dt
        es[E_GLP] = 1.0 - math.exp(-2.0 * math.pi * es[E_FLP] * dt)
        es[E_JDT] = es[E_J] / dt
    g, jdt, mw = es[E_GLP], es[E_JDT], es[E_MUW]
    fl = es[E_FL]
    fl += g * (T_l - jdt * (w_l - es[E_WLP]) - mw * w_l - fl)
    fr = es[E_FR]
    fr += g * (T_r - jdt * (w_r - es[E_WRP]) - mw * w_r - fr)
    es[E_FL], es[E_FR], es[E_WLP], es[E_WRP] = fl, fr, w_l, w_r
    fm = es[E_FM]
    out = 1.0 if fl > fm or fl < -fm or fr > fm or fr < -fm else 0.0
    pf = 0.0 if out != 0.0 else -0.5 * (abs(w_l) * fl + abs(w_r) * fr)
    A = ek[0]
    if has_gyro and es[E_HASGYRO] != 0.0:
        w = gyro - es[E_GBIAS]
        dth = -dt
        A[14] += gyro * dt
    else:
        we = r * (w_r - w_l) / es[E_B]
        w = we * es[E_YSCALE]
        dth = we * dt
    fw = abs(w)
    v = ve * (es[E_SSCALE] + es[E_STURN] * fw) + es[E_SFORCE] * pf
    vym = -w * icr_offset(v, w, es[E_L], es[E_MUT], es[E_G])  # eqs 2 and 8
    vy = vym
    phi = es[E_PHI]
    c, s = math.cos(phi), math.sin(phi)
    dx = (v * c - vy * s) * dt
    dy = (v * s + vy * c) * dt
    bt = es[E_BLEND]
    a = dt / bt if dt < bt else 1.0
    px, py, pp = es[E_PX], es[E_PY], es[E_PP]
    ax, ay, ap = a * px, a * py, a * pp
    px -= ax
    py -= ay
    pp -= ap
    es[E_PX], es[E_PY], es[E_PP] = px, py, pp
    es[E_X] += dx + ax
    es[E_Y] += dy + ay
    ph = phi + w * dt + ap
    es[E_PHI] = ph if -math.pi < ph <= math.pi else wrap_angle(ph)
    es[E_VX], es[E_VY], es[E_W] = v, vy, w
    th = A[2]
    A[0] += dx
    A[1] += dy
    A[2] = th + dth
    A[3] += th * dx
    A[4] += th * dy
    vc, vs = ve * c * dt, ve * s * dt
    A[5] += vc
    A[6] += vs
    A[7] += fw * vc
    A[8] += fw * vs
    vw = ve * w
    A[9] += vw * vw * dt
    A[10] += vym * vym * dt
    A[11] += pf * c * dt
    A[12] += pf * s * dt
    if out != 0.0:
        A[13] += abs(ve) * dt
    A[15] += (w_l * w_l + w_r * w_r) * dt
    i = int(es[E_HI])
    e = eh[i]
    e[0], e[1], e[2], e[3], e[4] = t, es[E_X], es[E_Y], es[E_PHI], ve
    e[5], e[6], e[7], e[8], e[9] = vym, es[E_CX] - px, es[E_CY] - py, es[E_CP] - pp, fw
    e[10], e[11] = pf, out
    for k in range(E_NACC):
        e[12 + k] = A[k]
    hn = int(es[E_HN])
    es[E_HI] = (i + 1) % hn
    if es[E_NH] < hn:
        es[E_NH] += 1.0


@njit(**JIT)
def est_at(es: np.ndarray, ek: np.ndarray, eh: np.ndarray, t: float, out: np.ndarray
           ) -> None:
    """The history interpolated at t, into out (E_HW values)."""
    n, h, hi = int(es[E_NH]), int(es[E_HN]), int(es[E_HI])
    if n == 0:
        out[0], out[1], out[2], out[3], out[4] = t, es[E_X], es[E_Y], es[E_PHI], 0.0
        out[5], out[6], out[7] = 0.0, es[E_CX] - es[E_PX], es[E_CY] - es[E_PY]
        out[8], out[9] = es[E_CP] - es[E_PP], 0.0
        out[10], out[11] = 0.0, 0.0
        for k in range(E_NACC):
            out[12 + k] = ek[0, k]
        return
    newer = eh[(hi - 1) % h]
    if newer[0] <= t:
        out[:] = newer
        return
    for k in range(2, n + 1):
        e = eh[(hi - k) % h]
        if e[0] <= t:
            f = (t - e[0]) / (newer[0] - e[0])
            for m in range(E_HW):
                out[m] = e[m] + f * (newer[m] - e[m])
            out[3] = wrap_angle(e[3] + f * wrap_angle(newer[3] - e[3]))
            return
        newer = e
    out[:] = newer


@njit(**JIT)
def est_transition(a0: np.ndarray, a1: np.ndarray, gv: np.ndarray) -> None:
    """G's non-zero values: rows X, Y over columns (P, U, K, KW, KF), row P over (U)."""
    dx, dy = a1[0] - a0[0], a1[1] - a0[1]
    th0 = a0[2]
    gv[0, 0] = -dy
    gv[0, 1] = -((a1[4] - a0[4]) - th0 * dy)
    gv[0, 2] = a1[5] - a0[5]
    gv[0, 3] = a1[7] - a0[7]
    gv[0, 4] = a1[11] - a0[11]
    gv[1, 0] = dx
    gv[1, 1] = (a1[3] - a0[3]) - th0 * dx
    gv[1, 2] = a1[6] - a0[6]
    gv[1, 3] = a1[8] - a0[8]
    gv[1, 4] = a1[12] - a0[12]
    gv[2, 0] = a1[2] - th0


@njit(**JIT)
def est_ftp(P: np.ndarray, gv: np.ndarray) -> np.ndarray:
    """_ftp: F P F' for F = I + G (the same sums in the same order)."""
    cols = (X_P, X_U, X_K, X_KW, X_KF)
    rows = (X_X, X_Y)
    FP = P.copy()
    for ri in range(2):
        i = rows[ri]
        for ci in range(5):
            k = cols[ci]
            v = gv[ri, ci]
            for j in range(X_N):
                FP[i, j] += v * P[k, j]
    v = gv[2, 0]
    for j in range(X_N):
        FP[X_P, j] += v * P[X_U, j]
    out = FP.copy()
    for i in range(X_N):
        for ri in range(2):
            j = rows[ri]
            s = 0.0
            for ci in range(5):
                s += gv[ri, ci] * FP[i, cols[ci]]
            out[i, j] += s
        out[i, X_P] += 0.0 + gv[2, 0] * FP[i, X_U]
    return out


@njit(**JIT)
def est_predict_cov(es: np.ndarray, ek: np.ndarray, eP: np.ndarray, t: float,
                    acc: np.ndarray, ve: float) -> None:
    tau = t - es[E_TF]
    a0 = ek[1].copy()
    ve0 = es[E_VEF]
    es[E_TF] = t
    ek[1, :] = acc
    es[E_VEF] = ve
    es[E_ACCERR] = 0.0
    if not tau > 0.0:
        return
    es[E_ACCERR] = es[E_ODOACC] * (ve - ve0) / tau
    gv = np.zeros((3, 5))
    est_transition(a0, acc, gv)
    P = est_ftp(eP, gv)
    dx, dy = acc[0] - a0[0], acc[1] - a0[1]
    dist = hypot(dx, dy)
    v = dist / tau
    qa = sq(es[E_ODOA] * v, es[E_TWO]) + 1e-6 + sq(es[E_ODOT], es[E_TWO]) * (acc[9] - a0[9]) / tau
    qc = sq(es[E_ODOC] * v, es[E_TWO]) + 1e-6 + sq(es[E_SIDE], es[E_TWO]) * (acc[10] - a0[10]) / tau
    qo = sq(es[E_SOUT] * (acc[13] - a0[13]), es[E_TWO]) / tau
    qa += qo
    if dist > 1e-9:
        c, s = dx / dist, dy / dist
    else:
        c, s = 1.0, 0.0
    P[X_X, X_X] += (qa * c * c + qc * s * s) * tau
    P[X_Y, X_Y] += (qa * s * s + qc * c * c) * tau
    P[X_X, X_Y] += (qa - qc) * c * s * tau
    P[X_Y, X_X] = P[X_X, X_Y]
    gyro = es[E_HASGYRO] != 0.0
    if gyro:
        P[X_P, X_P] += sq(es[E_ARW], es[E_TWO]) * tau
    else:
        dphi = acc[2] - a0[2]
        P[X_P, X_P] += sq(es[E_YAWREL] * dphi, es[E_TWO]) + sq(es[E_ARW], es[E_TWO]) * tau
    P[X_U, X_U] += sq(es[E_BIASRW], es[E_TWO]) * tau if gyro else 1e-6 * tau
    P[X_K, X_K] += sq(es[E_SPEEDRW], es[E_TWO]) * tau
    P[X_KW, X_KW] += sq(es[E_TURNRW], es[E_TWO]) * tau
    P[X_KF, X_KF] += sq(es[E_FRW], es[E_TWO]) * tau
    eP[:, :] = P


@njit(**JIT)
def est_update(eP: np.ndarray, d: np.ndarray, h: np.ndarray, nu: float, rr: float,
               gate: float) -> bool:
    P = eP
    ph = np.zeros(X_N)
    for i in range(X_N):
        s = 0.0
        for j in range(X_N):
            if h[j] != 0.0:
                s += P[i, j] * h[j]
        ph[i] = s
    S = 0.0
    for j in range(X_N):
        if h[j] != 0.0:
            S += h[j] * ph[j]
    S = S + rr
    s = 0.0
    for j in range(X_N):
        if h[j] != 0.0:
            s += h[j] * d[j]
    nu -= s
    if gate > 0.0 and nu * nu > gate * gate * S:
        return False
    for i in range(X_N):
        ki = ph[i] / S
        d[i] += ki * nu
        for j in range(X_N):
            P[i, j] -= ki * ph[j]
    return True


@njit(**JIT)
def est_take_heading(es: np.ndarray, eh: np.ndarray, eP: np.ndarray, dphi: float,
                     sigma: float) -> None:
    es[E_HKNOWN] = 1.0
    est_set_heading(es, eh, wrap_angle(es[E_PHI] + dphi))
    for i in range(X_N):
        eP[X_P, i] = 0.0
        eP[i, X_P] = 0.0
    eP[X_P, X_P] = sigma * sigma


@njit(**JIT)
def est_fuse(es: np.ndarray, ek: np.ndarray, eP: np.ndarray, eh: np.ndarray, t_fix: float,
             acc: np.ndarray, has_pos: bool, pdx: float, pdy: float, has_dpsi: bool,
             dpsi: float, hst: np.ndarray, has_vel: bool, v_e: float, v_n: float, c: float,
             s: float, pp: float) -> None:
    a0 = ek[1].copy()
    tau = t_fix - es[E_TF]
    est_predict_cov(es, ek, eP, t_fix, acc, hst[4])
    d = np.zeros(X_N)
    if es[E_HASGYRO] != 0.0 and tau > 0.0 and acc[15] - a0[15] < es[E_STILL2] * tau:
        h = np.zeros(X_N)
        h[X_U] = 1.0
        est_update(eP, d, h, (acc[14] - a0[14]) / tau - es[E_GBIAS], es[E_ARW] * es[E_ARW]
                   / tau, 5.0)
    if es[E_HKNOWN] == 0.0:
        if has_dpsi:
            est_take_heading(es, eh, eP, dpsi, es[E_HSIG])
            has_dpsi = False
        elif has_vel:
            speed = hypot(v_e, v_n)
            if speed > es[E_MINCOURSE] and hst[4] > 0.0:
                alpha = math.atan2(hst[5], hst[4] * es[E_SSCALE])
                est_take_heading(es, eh, eP, wrap_angle(math.atan2(v_n, v_e) - alpha - pp),
                                 es[E_VSIG] / speed)
            has_vel = False
    rp = sq(es[E_PSIG], es[E_TWO])
    h = np.zeros(X_N)
    if has_pos:
        h[X_X] = 1.0
        est_update(eP, d, h, pdx, rp, 0.0)
        h[X_X] = 0.0
        h[X_Y] = 1.0
        est_update(eP, d, h, pdy, rp, 0.0)
        h[X_Y] = 0.0
    if has_vel:
        ve, vym, fw, pf = hst[4], hst[5], hst[9], hst[10]
        bx = ve * (es[E_SSCALE] + es[E_STURN] * fw) + es[E_SFORCE] * pf
        by = vym
        zx, zy = c * v_e + s * v_n, -s * v_e + c * v_n
        rv = sq(es[E_VSIG], es[E_TWO])
        aq = es[E_ACCERR]
        rx = rv + sq(es[E_ODOT] * ve * fw, es[E_TWO]) + aq * aq + sq(
            es[E_SOUT] * ve * hst[11], es[E_TWO])
        ry = rv + sq(es[E_SIDE] * vym, es[E_TWO])
        h[X_P], h[X_K], h[X_KW], h[X_KF] = -by, ve, ve * fw, pf
        est_update(eP, d, h, zx - bx, rx, 5.0)
        h[X_K] = h[X_KW] = h[X_KF] = 0.0
        h[X_P] = bx
        est_update(eP, d, h, zy - by, ry, 5.0)
        h[X_P] = 0.0
    if has_dpsi:
        h[X_P] = 1.0
        est_update(eP, d, h, dpsi, sq(es[E_HSIG], es[E_TWO]), 5.0)
    gv = np.zeros((3, 5))
    est_transition(acc, ek[0], gv)
    dn = d.copy()
    dn[X_X] += 0.0 + gv[0, 0] * d[X_P] + gv[0, 1] * d[X_U] + gv[0, 2] * d[X_K] \
        + gv[0, 3] * d[X_KW] + gv[0, 4] * d[X_KF]
    dn[X_Y] += 0.0 + gv[1, 0] * d[X_P] + gv[1, 1] * d[X_U] + gv[1, 2] * d[X_K] \
        + gv[1, 3] * d[X_KW] + gv[1, 4] * d[X_KF]
    dn[X_P] += 0.0 + gv[2, 0] * d[X_U]
    es[E_PX] += dn[X_X]
    es[E_PY] += dn[X_Y]
    es[E_PP] += dn[X_P]
    es[E_CX] += dn[X_X]
    es[E_CY] += dn[X_Y]
    es[E_CP] += dn[X_P]
    if es[E_HASGYRO] != 0.0:
        es[E_GBIAS] = min(0.5, max(-0.5, es[E_GBIAS] + dn[X_U]))
    else:
        es[E_YSCALE] = min(1.5, max(0.3, es[E_YSCALE] + dn[X_U]))
    es[E_SSCALE] = min(1.5, max(0.2, es[E_SSCALE] + dn[X_K]))
    es[E_STURN] = min(0.5, max(-0.5, es[E_STURN] + dn[X_KW]))
    es[E_SFORCE] = min(0.05, max(-0.01, es[E_SFORCE] + dn[X_KF]))


@njit(**JIT)
def est_correct_gnss(es: np.ndarray, ek: np.ndarray, eP: np.ndarray, eh: np.ndarray,
                     t_fix: float, e: float, n: float, has_v: bool, v_e: float, v_n: float,
                     has_hd: bool, heading: float, gate: float) -> bool:
    """PoseEstimator.correct_gnss (a missing velocity or heading: has_v / has_hd False)."""
    if not (math.isfinite(t_fix) and math.isfinite(e) and math.isfinite(n)) or (
            has_v and not (math.isfinite(v_e) and math.isfinite(v_n))) or (
            has_hd and not math.isfinite(heading)):
        es[E_REJ] += 1.0
        es[E_REJROW] = max(1.0, es[E_REJROW])
        return False
    hst = np.empty(E_HW)
    est_at(es, ek, eh, t_fix, hst)
    px = hst[1] + es[E_CX] - hst[6]
    py = hst[2] + es[E_CY] - hst[7]
    pp = wrap_angle(hst[3] + es[E_CP] - hst[8])
    acc = hst[12:].copy()
    if t_fix == es[E_LFT] and e == es[E_LFE] and n == es[E_LFN]:
        if has_hd:
            est_fuse(es, ek, eP, eh, t_fix, acc, False, 0.0, 0.0, True,
                     wrap_angle(heading - pp), hst, False, 0.0, 0.0, 0.0, 0.0, 0.0)
        es[E_REJROW] = 0.0
        return True
    dx, dy = e - px, n - py
    if es[E_FIXES] > 10 and dx * dx + dy * dy > gate * gate:
        es[E_REJ] += 1.0
        es[E_REJROW] += 1.0
        if es[E_REJROW] < es[E_REINIT]:
            return False
    reinit = es[E_REJROW] >= es[E_REINIT]
    es[E_REJROW] = 0.0
    es[E_FIXES] += 1.0
    es[E_LFT], es[E_LFE], es[E_LFN] = t_fix, e, n
    if es[E_FIXES] == 1.0 or reinit:
        es[E_X] += dx
        es[E_Y] += dy
        est_shift_history(es, eh, dx, dy, 0.0)
        for i in range(X_N):
            eP[X_X, i] = 0.0
            eP[i, X_X] = 0.0
            eP[X_Y, i] = 0.0
            eP[i, X_Y] = 0.0
        eP[X_X, X_X] = eP[X_Y, X_Y] = sq(es[E_PSIG], es[E_TWO])
        es[E_TF] = t_fix
        ek[1, :] = acc
        es[E_VEF] = hst[4]
        if has_hd:
            est_fuse(es, ek, eP, eh, t_fix, acc, False, 0.0, 0.0, True,
                     wrap_angle(heading - pp), hst, False, 0.0, 0.0, 0.0, 0.0, 0.0)
        es[E_GOK] = 1.0
        return True
    c = s = 0.0
    if has_v:
        c, s = math.cos(pp), math.sin(pp)
        es[E_GVX] = c * v_e + s * v_n
    est_fuse(es, ek, eP, eh, t_fix, acc, True, dx, dy, has_hd,
             wrap_angle(heading - pp) if has_hd else 0.0, hst, has_v, v_e, v_n, c, s, pp)
    es[E_GOK] = 1.0
    return True


@njit(**JIT)
def estimate(st: np.ndarray, trl: np.ndarray, trr: np.ndarray, es: np.ndarray,
             ek: np.ndarray, eP: np.ndarray, eh: np.ndarray, t: float, dt: float,
             theta_l: float, theta_r: float, has_gyro: bool, gyro: float, fix: bool,
             fix_t: float, fx: np.ndarray, T_l: float, T_r: float) -> None:
    """ControlStack.estimate with sensors: pose, sprocket speeds and observer inputs
    (T_l, T_r: the torques the drives got since the last tick)."""
    wl = tracker_update(trl, dt, theta_l)
    wr = tracker_update(trr, dt, theta_r)
    est_propagate(es, ek, eh, t, dt, trl[T_RATE], trr[T_RATE], has_gyro, gyro, T_l, T_r)
    if fix:
        hd = fx[4]
        est_correct_gnss(es, ek, eP, eh, fix_t - es[E_LAT], fx[0], fx[1], True, fx[2], fx[3],
                         hd == hd, hd, 0.5)
    st[C_X], st[C_Y], st[C_PHI] = es[E_X], es[E_Y], es[E_PHI]
    st[C_WL], st[C_WR] = wl, wr
    fixes = es[E_FIXES] != 0.0
    st[C_VMEAS] = es[E_GVX] if fixes else es[E_VX]
    st[C_VOBS] = es[E_VX]
    st[C_WMEAS] = gyro - es[E_GBIAS] if has_gyro else es[E_W]


# --- slip observer (tmrctl.firmware.control.observer.SlipObserver) ---

@njit(**JIT)
def observer_update(o: np.ndarray, dt: float, w_l: float, w_r: float, v_x: float, w: float,
                    saturated: bool) -> None:
    r, b = o[O_R], o[O_B]
    vb = 0.5 * r * (w_l + w_r)
    wb = r * (w_r - w_l) / b
    if o[O_STARTED] == 0.0:
        o[O_VF], o[O_WF], o[O_VBF], o[O_WBF] = v_x, w, vb, wb
        o[O_STARTED] = 1.0
    if dt != o[O_DT]:
        o[O_DT] = dt
        o[O_ALPHA] = 1.0 - math.exp(-o[O_KAPPA] * dt)
    a = o[O_ALPHA]
    dv, dw = v_x - o[O_VF], w - o[O_WF]
    dvb, dwb = vb - o[O_VBF], wb - o[O_WBF]
    o[O_VF] += a * dv
    o[O_WF] += a * dw
    o[O_VBF] += a * dvb
    o[O_WBF] += a * dwb
    k = o[O_KAPPA]
    o[O_ZV] = k * (dv - dvb)
    o[O_ZW] = k * (dw - dwb)
    if saturated and o[O_FREEZE] != 0.0:
        o[O_SL] -= a * o[O_SL]
        o[O_SR] -= a * o[O_SR]
        return
    hb = 0.5 * b
    lo, hi, hold = o[O_SMIN], o[O_SMAX], o[O_HOLD]
    den = o[O_VBF] - hb * o[O_WBF]
    if abs(den) > hold:
        s = 1.0 - (o[O_VF] - hb * o[O_WF]) / den
        o[O_SL] = lo if s < lo else (hi if s > hi else s)
    den = o[O_VBF] + hb * o[O_WBF]
    if abs(den) > hold:
        s = 1.0 - (o[O_VF] + hb * o[O_WF]) / den
        o[O_SR] = lo if s < lo else (hi if s > hi else s)


# --- upper controllers (tmrctl.firmware.control.kinematic) ---

@njit(**JIT)
def upper_crab(u: np.ndarray, ref: np.ndarray) -> None:
    c = u[U_CRABC]
    v_d, w_d, dv_d, dw_d = ref[3], ref[4], ref[5], ref[6]
    aw = abs(w_d)
    eps = c * v_d * aw
    em = u[U_EPSMAX]
    if -em < eps < em or v_d == 0.0:
        q = -c * w_d * aw
        dq = -2.0 * c * aw * dw_d
    else:
        e = em if eps > 0.0 else -em
        q = -w_d * e / v_d
        dq = -(dw_d * e) / v_d + w_d * e * dv_d / (v_d * v_d)
    qm = u[U_CRABMAX]
    if q > qm or q < -qm:
        q = qm if q > 0.0 else -qm
        dq = 0.0
    u[U_VYD] = q * v_d
    u[U_CRAB] = math.asin(q)
    u[U_DCRAB] = dq / math.sqrt(1.0 - q * q)


@njit(**JIT)
def upper_errors(u: np.ndarray, x: float, y: float, phi: float, ref: np.ndarray) -> None:
    dx, dy = x - ref[0], y - ref[1]
    c, s = math.cos(phi), math.sin(phi)
    u[U_EX] = c * dx + s * dy
    u[U_EY] = -s * dx + c * dy
    u[U_EPHI] = wrap_angle(phi - ref[2])
    if u[U_CRABC] > 0.0:
        upper_crab(u, ref)
    at = math.atan(u[U_KY] * u[U_EY])
    u[U_SIGMA] = u[U_EPHI] + u[U_CRAB] + (at if ref[3] >= 0.0 else -at)


@njit(**JIT)
def upper_feedforward(u: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    v_d, w_d = ref[3], ref[4]
    e_y, k_y = u[U_EY], u[U_KY]
    v = v_d * math.cos(u[U_EPHI]) - w_d * e_y
    ey_rate = v_d * math.sin(u[U_EPHI]) + u[U_VYD]
    if v_d < 0.0:
        ey_rate = -ey_rate
    w = w_d - u[U_DCRAB] - k_y * ey_rate / (1.0 + k_y * k_y * e_y * e_y)
    return v, w


@njit(**JIT)
def upper_to_wheels(u: np.ndarray, v: float, w: float, ref: np.ndarray, s_l: float,
                    s_r: float) -> None:
    hb = 0.5 * u[U_B]
    lo, hi = u[U_SCMIN], u[U_SCMAX]
    s_l = lo if s_l < lo else (hi if s_l > hi else s_l)
    s_r = lo if s_r < lo else (hi if s_r > hi else s_r)
    cl = u[U_R] * (1.0 - s_l)
    cr = u[U_R] * (1.0 - s_r)
    wl = (v - hb * w) / cl
    wr = (v + hb * w) / cr
    dv, dw = ref[5], ref[6]
    dwl = (dv - hb * dw) / cl
    dwr = (dv + hb * dw) / cr
    big = abs(wl) if abs(wl) > abs(wr) else abs(wr)
    wmax = u[U_WMAX]
    limited = big > wmax
    u[U_LIMITED] = 1.0 if limited else 0.0
    if limited:
        k = wmax / big
        wl *= k
        wr *= k
        v *= k
        w *= k
        dwl *= k
        dwr *= k
    am = u[U_DWMAX]
    big = abs(dwl) if abs(dwl) > abs(dwr) else abs(dwr)
    if big > am:
        k = am / big
        dwl *= k
        dwr *= k
    u[U_VCMD], u[U_WCMD] = v, w
    u[U_WLREF], u[U_WRREF] = wl, wr
    u[U_DWLREF], u[U_DWRREF] = dwl, dwr


@njit(**JIT)
def upper_integrate(u: np.ndarray, dt: float, yaw_lagging: bool) -> None:
    if u[U_LIMITED] != 0.0:
        return
    lim = u[U_INTLIM]
    ix = u[U_INTEX] + u[U_EX] * dt
    u[U_INTEX] = lim if ix > lim else (-lim if ix < -lim else ix)
    if yaw_lagging:
        return
    isg = u[U_INTSIG] + u[U_SIGMA] * dt
    u[U_INTSIG] = lim if isg > lim else (-lim if isg < -lim else isg)


@njit(**JIT)
def upper_adapt(u: np.ndarray, s: float, ka: float, kb: float, dt: float
                ) -> tuple[float, float]:
    a = abs(s)
    if a > u[U_DEAD]:
        ka += u[U_A1] * math.sqrt(a) * dt
        kb += u[U_A2] * a * dt
    ka -= u[U_LEAK] * (ka - u[U_KA0]) * dt
    kb -= u[U_LEAK] * (kb - u[U_KB0]) * dt
    ka = u[U_KAMAX] if ka > u[U_KAMAX] else (u[U_KA0] if ka < u[U_KA0] else ka)
    kb = u[U_KBMAX] if kb > u[U_KBMAX] else (u[U_KB0] if kb < u[U_KB0] else kb)
    return ka, kb


@njit(**JIT)
def upper_smc(u: np.ndarray, dt: float, x: float, y: float, phi: float, ref: np.ndarray,
              s_l: float, s_r: float, w_meas: float, v_meas: float) -> None:
    """IntegralSlidingModeKinematics.update."""
    upper_errors(u, x, y, phi, ref)
    lagging = abs(u[U_WCMD] - w_meas) > u[U_YAWTOL] * (1.0 + abs(w_meas))
    u[U_LAGGING] = 1.0 if lagging else 0.0
    speed_lagging = abs(u[U_VCMD] - v_meas) > u[U_SPEEDTOL] * (1.0 + abs(v_meas))
    u[U_SPEEDLAG] = 1.0 if speed_lagging else 0.0
    upper_integrate(u, dt, lagging)
    lam = u[U_LAM]
    s1 = u[U_EX] + lam * u[U_INTEX]
    s3 = u[U_SIGMA] + lam * u[U_INTSIG]
    u[U_S1], u[U_S3] = s1, s3
    if lagging:
        a = 1.0 - math.exp(-u[U_LAGDECAY] * dt)
        u[U_K5] -= a * (u[U_K5] - u[U_KA0])
        u[U_K6] -= a * (u[U_K6] - u[U_KB0])
    if speed_lagging:
        a = 1.0 - math.exp(-u[U_LAGDECAY] * dt)
        u[U_K1] -= a * (u[U_K1] - u[U_KA0])
        u[U_K2] -= a * (u[U_K2] - u[U_KB0])
    elif u[U_LIMITED] == 0.0:
        u[U_K1], u[U_K2] = upper_adapt(u, s1, u[U_K1], u[U_K2], dt)
        if not lagging:
            u[U_K5], u[U_K6] = upper_adapt(u, s3, u[U_K5], u[U_K6], dt)
    d = u[U_DEAD]
    u1 = -u[U_K1] * s1 / math.sqrt(abs(s1) + d) - u[U_K2] * s1
    u3 = -u[U_K5] * s3 / math.sqrt(abs(s3) + d) - u[U_K6] * s3
    v, w = upper_feedforward(u, ref)
    r, b = u[U_R], u[U_B]
    v += -lam * u[U_EX] + r * u1
    w += -lam * u[U_SIGMA] + (2.0 * r / b) * u3
    if u[U_SLIPCOMP] == 0.0:
        s_l = s_r = 0.0
    if w_meas == w_meas:
        e = w - w_meas
        db = u[U_YAWDB]
        w += u[U_KR] * (e - db if e > db else (e + db if e < -db else 0.0))
    upper_to_wheels(u, v, w, ref, s_l, s_r)


@njit(**JIT)
def upper_pid(u: np.ndarray, dt: float, x: float, y: float, phi: float, ref: np.ndarray,
              w_meas: float) -> None:
    """PidKinematics.update."""
    upper_errors(u, x, y, phi, ref)
    lagging = abs(u[U_WCMD] - w_meas) > u[U_YAWTOL] * (1.0 + abs(w_meas))
    u[U_LAGGING] = 1.0 if lagging else 0.0
    upper_integrate(u, dt, lagging)
    kp, ki = u[U_KP], u[U_KI]
    u1 = -(kp * u[U_EX] + ki * u[U_INTEX])
    u3 = -(kp * u[U_SIGMA] + ki * u[U_INTSIG])
    v, w = upper_feedforward(u, ref)
    r, b = u[U_R], u[U_B]
    v += r * u1
    w += (2.0 * r / b) * u3
    upper_to_wheels(u, v, w, ref, 0.0, 0.0)


# --- lower loops (tmrctl.firmware.control.speed_loops) ---

@njit(**JIT)
def lower_st(lo: np.ndarray, dt: float, w_ref: float, dw_ref: float, w: float) -> float:
    """SuperTwistingSpeedLoop.update."""
    if dt != lo[L_DT]:
        lo[L_DT] = dt
        lo[L_INVD] = 1.0 / max(lo[L_DELTAS], lo[L_MU4] * (dt + lo[L_LAG]) / (0.5 * lo[L_J]))
    e = w - w_ref
    lo[L_E] = e
    z = e * lo[L_INVD]
    sat = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
    J = lo[L_J]
    T = (J * (dw_ref - lo[L_MU1] * math.sqrt(abs(e)) * sat + lo[L_MU2] * lo[L_X2])
         + lo[L_MUW] * w - lo[L_MU4] * sat)
    tm = lo[L_TMAX]
    zi = e * lo[L_INVDI]
    dx2 = -lo[L_MU3] * (1.0 if zi > 1.0 else (-1.0 if zi < -1.0 else zi))
    if T > tm:
        T = tm
        lo[L_SAT] = 1.0
        if dx2 > 0.0:
            dx2 = 0.0
    elif T < -tm:
        T = -tm
        lo[L_SAT] = 1.0
        if dx2 < 0.0:
            dx2 = 0.0
    else:
        lo[L_SAT] = 0.0
    x2 = lo[L_X2] + dx2 * dt
    xm = lo[L_X2MAX]
    lo[L_X2] = xm if x2 > xm else (-xm if x2 < -xm else x2)
    lo[L_TORQUE] = T
    return T


@njit(**JIT)
def lower_pi(lo: np.ndarray, dt: float, w_ref: float, dw_ref: float, w: float) -> float:
    """PiSpeedLoop.update."""
    e = w - w_ref
    lo[L_E] = e
    integ = lo[L_INTEG] + e * dt
    T = lo[L_J] * dw_ref + lo[L_MUW] * w - lo[L_KP] * e - lo[L_KI] * integ
    tm = lo[L_TMAX]
    if T > tm:
        T = tm
        lo[L_SAT] = 1.0
        if e < 0.0:
            integ = lo[L_INTEG]
    elif T < -tm:
        T = -tm
        lo[L_SAT] = 1.0
        if e > 0.0:
            integ = lo[L_INTEG]
    else:
        lo[L_SAT] = 0.0
    lo[L_INTEG] = integ
    lo[L_TORQUE] = T
    return T


# --- the chained controller (tmrctl.firmware.control.chained.ChainedController) ---

@njit(**JIT)
def chained_update(kc: np.ndarray, u: np.ndarray, ll: np.ndarray, lr: np.ndarray,
                   o: np.ndarray, ref: np.ndarray, t: float, dt: float, st: np.ndarray
                   ) -> None:
    """ChainedController.update (the reference ``ref`` is the trajectory sampled at t)."""
    x, y, phi, w_l, w_r = st[C_X], st[C_Y], st[C_PHI], st[C_WL], st[C_WR]
    v_meas, w_meas, v_obs = st[C_VMEAS], st[C_WMEAS], st[C_VOBS]
    smc = kc[K_SMC] != 0.0
    if kc[K_HASOBS] != 0.0:
        observer_update(o, dt, w_l, w_r, v_meas if v_obs != v_obs else v_obs, w_meas,
                        ll[L_SAT] != 0.0 or lr[L_SAT] != 0.0 or u[U_LIMITED] != 0.0
                        or u[U_LAGGING] != 0.0 or u[U_SPEEDLAG] != 0.0)
        s_l, s_r = o[O_SL], o[O_SR]
    else:
        s_l = s_r = 0.0
    outer = int(kc[K_OUTER])
    tick = int(kc[K_TICK])
    if tick % outer == 0:
        if smc:
            upper_smc(u, dt * outer, x, y, phi, ref, s_l, s_r, w_meas, v_meas)
        else:
            upper_pid(u, dt * outer, x, y, phi, ref, w_meas)
        kc[K_TOUTER] = t
    kc[K_TICK] = tick + 1
    h = t - kc[K_TOUTER]
    wl_ref = u[U_WLREF] + u[U_DWLREF] * h
    wr_ref = u[U_WRREF] + u[U_DWRREF] * h
    if kc[K_STARTED] != 0.0:
        a = 1.0 / outer
        wl_ref = kc[K_WLREF] + u[U_DWLREF] * dt + a * (wl_ref - kc[K_WLREF])
        wr_ref = kc[K_WRREF] + u[U_DWRREF] * dt + a * (wr_ref - kc[K_WRREF])
    kc[K_STARTED] = 1.0
    kc[K_WLREF], kc[K_WRREF] = wl_ref, wr_ref
    if smc:
        kc[K_TL] = lower_st(ll, dt, wl_ref, u[U_DWLREF], w_l)
        kc[K_TR] = lower_st(lr, dt, wr_ref, u[U_DWRREF], w_r)
    else:
        kc[K_TL] = lower_pi(ll, dt, wl_ref, u[U_DWLREF], w_l)
        kc[K_TR] = lower_pi(lr, dt, wr_ref, u[U_DWRREF], w_r)


# --- the closed loop (tmrctl.hil.sim.run) ---

@njit(**JIT)
def closed_loop(table: np.ndarray, n: int, dt: float, nsub: int, ideal: bool,
                ps: np.ndarray, q: np.ndarray, se: np.ndarray, ring: np.ndarray,
                mt: np.ndarray, rs: np.ndarray, trl: np.ndarray, trr: np.ndarray,
                es: np.ndarray, ek: np.ndarray, eP: np.ndarray, eh: np.ndarray,
                st: np.ndarray, kc: np.ndarray,
                u: np.ndarray, ll: np.ndarray, lr: np.ndarray, o: np.ndarray,
                out: np.ndarray, inp: np.ndarray, diverge_m: float, runaway_m: float) -> int:
    """Run to the end or to divergence; every tick's signals (sim.SIGNALS) into the
    columns of ``out`` and, if ``inp`` has columns, every tick's sensed step input
    (INPUT_ROWS) into ``inp``. Returns the number of ticks recorded, negated if the step's
    NaN guard ended the run (as sim.run: that tick's torque zeroed, then the end)."""
    dtp = dt / nsub
    plant_constants(q, dtp)
    fx = np.empty(5)
    has_obs = kc[K_HASOBS] != 0.0
    rec = inp.shape[1] > 0
    # the last fix as the StepInput holds it (a tick without a fix keeps the fields)
    fix_t = fix_e = fix_n = 0.0
    fix_ve = fix_vn = fix_hd = math.nan
    T_l = T_r = 0.0  # the last tick's torques (StepOutput's)
    for k in range(n):
        t = k * dt
        ref = table[k]
        if ideal:
            st[C_X], st[C_Y], st[C_PHI] = ps[P_X], ps[P_Y], ps[P_PHI]
            st[C_WL], st[C_WR] = ps[P_WL], ps[P_WR]
            st[C_VMEAS], st[C_WMEAS] = ps[P_VX], ps[P_W]
        else:
            kenc = se[S_KENC]
            theta_l = np.floor(ps[P_THL] * kenc) / kenc
            theta_r = np.floor(ps[P_THR] * kenc) / kenc
            has_gyro = se[S_HASGYRO] != 0.0
            gyro = 0.0
            if has_gyro:
                gyro = ps[P_W] + se[S_GBIAS] + rng_gauss(mt, rs, 0.0, se[S_GNOISE])
            fix = sensors_gnss(se, ring, mt, rs, t, ps, fx)
            if rec:
                if fix:
                    fix_t, fix_e, fix_n = t, fx[0], fx[1]
                    fix_ve, fix_vn, fix_hd = fx[2], fx[3], fx[4]
                inp[0, k] = theta_l
                inp[1, k] = theta_r
                inp[2, k] = gyro if has_gyro else math.nan
                inp[3, k] = 1.0 if fix else 0.0
                inp[4, k] = fix_t
                inp[5, k] = fix_e
                inp[6, k] = fix_n
                inp[7, k] = fix_ve
                inp[8, k] = fix_vn
                inp[9, k] = fix_hd
            estimate(st, trl, trr, es, ek, eP, eh, t, dt, theta_l, theta_r, has_gyro, gyro,
                     fix, t, fx, T_l, T_r)
        chained_update(kc, u, ll, lr, o, ref, t, dt, st)
        T_l, T_r = kc[K_TL], kc[K_TR]
        # ControlStack.control's NaN guard (its clamp is the lower loops' own)
        bad = not (T_l == T_l and T_r == T_r and st[C_X] == st[C_X]
                   and st[C_PHI] == st[C_PHI])
        if bad:
            T_l = T_r = 0.0
        out[0, k] = t
        out[1, k] = ps[P_X]
        out[2, k] = ps[P_Y]
        out[3, k] = ps[P_PHI]
        out[4, k] = st[C_X]
        out[5, k] = st[C_Y]
        out[6, k] = st[C_PHI]
        out[7, k] = ref[0]
        out[8, k] = ref[1]
        out[9, k] = ref[2]
        out[10, k] = ref[3]
        out[11, k] = ref[4]
        out[12, k] = u[U_EX]
        out[13, k] = u[U_EY]
        out[14, k] = u[U_EPHI]
        out[15, k] = ps[P_WL]
        out[16, k] = ps[P_WR]
        out[17, k] = st[C_WL]
        out[18, k] = st[C_WR]
        out[19, k] = kc[K_WLREF]
        out[20, k] = kc[K_WRREF]
        out[21, k] = T_l
        out[22, k] = T_r
        out[23, k] = ps[P_SL]
        out[24, k] = ps[P_SR]
        out[25, k] = o[O_SL] if has_obs else math.nan
        out[26, k] = o[O_SR] if has_obs else math.nan
        out[27, k] = ps[P_VX]
        out[28, k] = ps[P_VY]
        out[29, k] = ps[P_W]
        out[30, k] = 1.0 if (ll[L_SAT] != 0.0 or lr[L_SAT] != 0.0) else 0.0
        out[31, k] = 1.0 if u[U_LIMITED] != 0.0 else 0.0
        for _ in range(nsub):
            plant_step(ps, q, dtp, T_l, T_r)
        if bad:
            return -(k + 1)
        ex, ey = ps[P_X] - ref[0], ps[P_Y] - ref[1]
        pd = ref[2]
        lat = math.cos(pd) * ey - math.sin(pd) * ex
        if not (abs(lat) < diverge_m and ex * ex + ey * ey < runaway_m * runaway_m):
            return k + 1
    return n


# --- Python side: what the engine runs, its state from the firmware's objects ---

def unsupported(cfg: Config) -> str | None:
    """Why the batch engine cannot run this config (the caller uses the object path), or
    None. The engine implements the terrain plant, ideal and RTK sensing (gyro or not,
    dual-antenna heading or not, any latency) and both controllers, on any trajectory."""
    if cfg.sim.plant != "terrain":
        return f"the {cfg.sim.plant} plant (a slip expression)"
    return None


def _check_objects(sc: sim.Scenario) -> str | None:
    """The objects must be the ones the twin ports (a new class is refused, not guessed)."""
    ctrl = sc.stack.ctrl
    if type(sc.plant) is not TerrainPlant:
        return f"plant {type(sc.plant).__name__}"
    if sc.plant.brake:
        return "a braked plant"
    names = {"est": type(sc.stack.est).__name__, "upper": type(ctrl.upper).__name__,
             "lower": type(ctrl.lower_l).__name__}
    known = {"est": ("PoseEstimator",), "upper": ("IntegralSlidingModeKinematics",
                                                  "PidKinematics"),
             "lower": ("SuperTwistingSpeedLoop", "PiSpeedLoop")}
    for part, name in names.items():
        if name not in known[part]:
            return f"{part} {name}"
    return None


class Unsupported(ValueError):
    """A config the batch engine does not run; the message says why (the caller falls back
    to the object path)."""


_TABLES: OrderedDict[tuple[Any, ...], np.ndarray] = OrderedDict()


def reference_table(sc: sim.Scenario, n: int, dt: float) -> np.ndarray:
    """The trajectory sampled at every inner tick, (n, 7); shared by runs of one shape."""
    cfg = sc.cfg
    key = (cfg.sim.trajectory, cfg.trajectory, cfg.sim.soft_start, n, dt)
    tab = _TABLES.get(key)
    if tab is None:
        sample = sc.trajectory.sample
        tab = np.array([sample(k * dt) for k in range(n)], dtype=float).reshape(n, 7)
        _TABLES[key] = tab
        while len(_TABLES) > 8:
            _TABLES.popitem(last=False)
    else:
        _TABLES.move_to_end(key)
    return tab


def _plant_arrays(pl: TerrainPlant) -> tuple[np.ndarray, np.ndarray]:
    p, ter = pl.p, pl.terrain
    q = np.zeros(Q_N)
    q[[Q_M, Q_B, Q_L, Q_R, Q_IZ, Q_J, Q_MUW, Q_TMAX, Q_LAG]] = (
        p.m, p.b, p.L, p.r, p.Iz, p.J, p.mu_w, p.torque_max, p.torque_lag)
    q[[Q_MU, Q_K, Q_MUROLL, Q_MUT, Q_SLOPE, Q_SIGMA]] = (
        ter.mu, ter.K, ter.mu_roll, ter.mu_t, ter.slope, pl.sigma)
    # module constants travel as parameters: a compiled function cached on disk would
    # keep an old value of another module's global
    q[[Q_G, Q_VROLL, Q_VTURN]] = (plant_mod.G, plant_mod.V_ROLL, plant_mod.V_TURN)
    s = np.zeros(P_N)
    for i, name in ((P_X, "x"), (P_Y, "y"), (P_PHI, "phi"), (P_VX, "v_x"), (P_VY, "v_y"),
                    (P_W, "w"), (P_WL, "w_l"), (P_WR, "w_r"), (P_THL, "theta_l"),
                    (P_THR, "theta_r"), (P_TL, "T_l"), (P_TR, "T_r"), (P_SL, "s_l"),
                    (P_SR, "s_r"), (P_FL, "F_l"), (P_FR, "F_r"), (P_T, "t"), (P_ZL, "z_l"),
                    (P_ZR, "z_r")):
        s[i] = getattr(pl, name)
    return s, q


def _sensor_arrays(sens: Any) -> tuple[np.ndarray, np.ndarray]:
    se = np.zeros(S_N)
    if sens is None:
        return se, np.zeros((1, 7))
    se[S_KENC], se[S_PERIOD], se[S_NOISE] = sens.k_enc, sens.gnss_period, sens.gnss_noise
    se[S_LAT], se[S_VNOISE] = sens.gnss_latency, sens.gnss_vel_noise
    se[S_HASGYRO], se[S_GNOISE], se[S_GBIAS] = sens.has_gyro, sens.gyro_noise, sens.gyro_bias
    se[S_HASHD], se[S_HNOISE], se[S_NEXT] = sens.has_heading, sens.heading_noise, sens.next_fix
    size = max(RING, int(math.ceil(sens.gnss_latency / sens.gnss_period)) + 2)
    return se, np.zeros((size, 7))


def _tracker_array(trk: Any) -> np.ndarray:
    tr = np.zeros(T_N)
    tr[[T_THETA, T_W, T_DT, T_L1, T_L2, T_STARTED, T_BW, T_RATE]] = (
        trk.theta, trk.w, trk._dt, trk._l1, trk._l2, trk._started, trk.bandwidth, trk.rate)
    return tr


def _estimator_arrays(est: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    es = np.zeros(E_N)
    fields = ((E_R, "r"), (E_B, "b"), (E_L, "L"), (E_MUT, "mu_t"), (E_HASGYRO, "has_gyro"),
              (E_LAT, "latency"), (E_MINCOURSE, "min_course_speed"), (E_BLEND, "blend_time"),
              (E_REINIT, "reinit_after"), (E_HN, "_hn"), (E_X, "x"), (E_Y, "y"),
              (E_PHI, "phi"), (E_VX, "v_x"), (E_VY, "v_y"), (E_W, "w"),
              (E_SSCALE, "speed_scale"), (E_YSCALE, "yaw_scale"), (E_GBIAS, "gyro_bias"),
              (E_STURN, "speed_turn"), (E_GVX, "gnss_v_x"),
              (E_GOK, "gnss_ok"), (E_PX, "_pend_x"), (E_PY, "_pend_y"), (E_PP, "_pend_p"),
              (E_CX, "_tot_x"), (E_CY, "_tot_y"), (E_CP, "_tot_p"), (E_HI, "_hi"),
              (E_NH, "_n"), (E_FIXES, "fixes"), (E_REJ, "rejected"),
              (E_REJROW, "rejected_in_row"), (E_HKNOWN, "heading_known"), (E_TF, "_t_f"),
              (E_PSIG, "pos_sigma"), (E_VSIG, "vel_sigma"), (E_HSIG, "heading_sigma"),
              (E_ARW, "gyro_arw"), (E_BIASRW, "bias_rw"), (E_SPEEDRW, "speed_rw"),
              (E_TURNRW, "turn_rw"), (E_ODOA, "odo_along"), (E_ODOC, "odo_across"),
              (E_YAWREL, "yaw_rel"), (E_ODOT, "odo_turn"), (E_SIDE, "side_rel"),
              (E_ODOACC, "odo_acc"), (E_VEF, "_ve_f"), (E_ACCERR, "_acc_err"),
              (E_SFORCE, "speed_force"), (E_FRW, "force_rw"), (E_FLP, "force_lp"),
              (E_FLIN, "force_lin"), (E_SOUT, "slip_out"), (E_J, "J"), (E_MUW, "mu_w"),
              (E_FL, "_f_l"), (E_FR, "_f_r"), (E_WLP, "_w_l"), (E_WRP, "_w_r"),
              (E_DTC, "_dt_c"), (E_GLP, "_g_lp"), (E_JDT, "_jdt"), (E_FM, "_fm"),
              (E_STILL2, "STANDSTILL2"))
    for i, name in fields:
        es[i] = float(getattr(est, name))
    es[E_LFT], es[E_LFE], es[E_LFN] = est._last_fix
    es[E_G] = robot_mod.G  # the estimator's eq 2 is robot.icr_offset
    es[E_TWO] = 2.0
    ek = np.array([est._acc, est._a_f], dtype=float).reshape(2, E_NACC)
    eP = np.array(est.P, dtype=float).reshape(X_N, X_N)
    eh = np.array(est._ring, dtype=float).reshape(est._hn, E_HW)
    return es, ek, eP, eh


def _observer_array(obs: Any) -> np.ndarray:
    o = np.zeros(O_N)
    if obs is None:
        return o
    o[[O_KAPPA, O_R, O_B, O_HOLD, O_SMIN, O_SMAX, O_FREEZE]] = (
        obs.kappa, obs.r, obs.b, obs.hold_speed, obs.s_min, obs.s_max,
        obs.freeze_on_saturation)
    o[[O_VF, O_WF, O_VBF, O_WBF, O_SL, O_SR, O_ZV, O_ZW, O_DT, O_ALPHA, O_STARTED]] = (
        obs.v_f, obs.w_f, obs.vb_f, obs.wb_f, obs.s_l, obs.s_r, obs.zeta_v, obs.zeta_w,
        obs._dt, obs._alpha, obs._started)
    return o


def _upper_array(up: Any) -> np.ndarray:
    u = np.zeros(U_N)
    common = ((U_R, "r"), (U_B, "b"), (U_KY, "k_y"), (U_WMAX, "w_max"),
              (U_INTLIM, "int_limit"), (U_SCMIN, "s_comp_min"), (U_SCMAX, "s_comp_max"),
              (U_CRABC, "crab_c"), (U_EPSMAX, "eps_max"), (U_DWMAX, "dw_max"),
              (U_YAWTOL, "yaw_tol"), (U_EX, "e_x"), (U_EY, "e_y"), (U_EPHI, "e_phi"),
              (U_SIGMA, "sigma"), (U_VCMD, "v_cmd"), (U_WCMD, "w_cmd"),
              (U_WLREF, "w_l_ref"), (U_WRREF, "w_r_ref"), (U_DWLREF, "dw_l_ref"),
              (U_DWRREF, "dw_r_ref"), (U_INTEX, "int_ex"), (U_INTSIG, "int_sigma"),
              (U_LIMITED, "limited"), (U_CRAB, "crab"), (U_DCRAB, "dcrab"), (U_VYD, "v_yd"),
              (U_LAGGING, "yaw_lagging"), (U_SPEEDTOL, "speed_tol"),
              (U_SPEEDLAG, "speed_lagging"))
    smc = ((U_LAM, "lam"), (U_A1, "alpha1"), (U_A2, "alpha2"), (U_KA0, "k_a0"),
           (U_KB0, "k_b0"), (U_KAMAX, "k_a_max"), (U_KBMAX, "k_b_max"), (U_DEAD, "dead"),
           (U_LEAK, "leak"), (U_SLIPCOMP, "slip_comp"), (U_LAGDECAY, "lag_decay"),
           (U_KR, "k_r"), (U_K1, "k1"), (U_K2, "k2"), (U_K5, "k5"), (U_K6, "k6"),
           (U_S1, "s1"), (U_S3, "s3"))
    pid = ((U_KP, "kp"), (U_KI, "ki"))
    for i, name in common + (smc if isinstance(up, IntegralSlidingModeKinematics) else pid):
        u[i] = float(getattr(up, name))
    u[[U_CRABMAX, U_YAWDB]] = (upper_mod.CRAB_MAX, upper_mod.YAW_RATE_DEADBAND)
    return u


def _lower_array(lo: Any) -> np.ndarray:
    a = np.zeros(L_N)
    fields = [(L_J, "J"), (L_MUW, "mu_w"), (L_TMAX, "t_max"), (L_LAG, "lag"),
              (L_TORQUE, "torque"), (L_SAT, "saturated"), (L_E, "e")]
    if isinstance(lo, SuperTwistingSpeedLoop):
        fields += [(L_MU1, "mu1"), (L_MU2, "mu2"), (L_MU3, "mu3"), (L_MU4, "mu4"),
                   (L_DELTAS, "delta_s"), (L_X2MAX, "_x2_max"), (L_INVDI, "_inv_delta_i"),
                   (L_X2, "x2"), (L_DT, "_dt"), (L_INVD, "_inv_delta")]
    else:
        fields += [(L_KP, "kp"), (L_KI, "ki"), (L_INTEG, "integ")]
    for i, name in fields:
        a[i] = float(getattr(lo, name))
    return a


def _stack_arrays(sc: sim.Scenario) -> dict[str, np.ndarray]:
    stk = sc.stack
    ctrl = stk.ctrl
    st = np.zeros(C_N)
    st[[C_X, C_Y, C_PHI, C_WL, C_WR, C_VMEAS, C_WMEAS, C_VOBS]] = (
        stk.x, stk.y, stk.phi, stk.w_l, stk.w_r, stk.v_meas, stk.w_meas, stk.v_obs)
    kc = np.zeros(K_N)
    kc[[K_SMC, K_HASOBS, K_OUTER, K_TICK, K_TOUTER, K_WLREF, K_WRREF, K_TL, K_TR,
        K_STARTED]] = (isinstance(ctrl.upper, IntegralSlidingModeKinematics),
                       ctrl.observer is not None, ctrl.outer_every, ctrl.tick, ctrl.t_outer,
                       ctrl.w_l_ref, ctrl.w_r_ref, ctrl.T_l, ctrl.T_r, ctrl._started)
    if sc.sensors is None:  # ideal sensing: the estimator is never stepped
        es, ek, eP = np.zeros(E_N), np.zeros((2, 11)), np.zeros((6, 6))
        eh = np.zeros((1, 21))
    else:
        es, ek, eP, eh = _estimator_arrays(stk.est)
    return {"st": st, "kc": kc, "es": es, "ek": ek, "eP": eP, "eh": eh,
            "trl": _tracker_array(stk.trk_l), "trr": _tracker_array(stk.trk_r),
            "u": _upper_array(ctrl.upper), "ll": _lower_array(ctrl.lower_l),
            "lr": _lower_array(ctrl.lower_r),
            "o": _observer_array(ctrl.observer)}


INPUT_ROWS = ("theta_l", "theta_r", "gyro", "fix", "fix_t", "fix_e", "fix_n", "fix_ve",
              "fix_vn", "fix_heading")
"""The rows of closed_loop's ``inp``: the sensed StepInput fields with sensors (NaN for
None); the other fields of StepInput.FIELDS follow from the run (see _input_columns)."""


class NotCompiled(Unsupported):
    """The engine's loop is neither compiled in this process nor in numba's cache, and the
    caller asked not to compile it now (a first run compiles for tens of seconds)."""


def _signature(args: tuple[Any, ...]) -> tuple[Any, ...]:
    return tuple(closed_loop.typeof_pyval(a) for a in args)


def _cached(sig: tuple[Any, ...]) -> bool:
    """Whether numba's cache on disk holds closed_loop for these argument types (read from
    the cache's index, without loading it). False if it cannot tell."""
    try:  # numba's cache internals (as of 0.68): any change reads as "not cached"
        cache = closed_loop._cache
        key = cache._index_key(sig, closed_loop.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 - then compile, or take the object path
        return False


def compiled() -> bool:
    """Whether a run starts without compiling: the loop is loaded in this process or cached
    on disk (every run has the same argument types)."""
    sig = _signature(_example_args())
    return sig in closed_loop.overloads or _cached(sig)


def _example_args() -> tuple[Any, ...]:
    f, f2, i = np.zeros(1), np.zeros((1, 1)), np.zeros(1, dtype=np.int64)
    return (f2, 1, 1.0, 1, True, f, f, f, f2, i, f, f, f, f, f2, f2, f2, f, f, f, f, f, f,
            f2, f2, 1.0, 1.0)


def _lock_path() -> str:
    """One lock per user and install (this file's path)."""
    tag = zlib.crc32(os.path.abspath(__file__).encode())
    return os.path.join(tempfile.gettempdir(), f"tmrctl-batch-compile-{os.getuid()}-{tag:08x}.lock")


def compile_into_cache() -> bool:
    """Compile the loop into numba's cache unless it is there or another process is at it
    (a lock file); True if this call compiled it."""
    import fcntl

    fd = os.open(_lock_path(), os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False
        if compiled():
            return False
        closed_loop.compile(_signature(_example_args()))
        return True
    finally:
        os.close(fd)  # releases the lock


def compile_in_background() -> bool:
    """Start :func:`compile_into_cache` in a detached process at the lowest priority, so
    that the next run finds the engine compiled; False if numba cannot cache here (the
    compiled code would die with that process) or the process cannot start."""
    if not JIT["cache"]:
        return False
    code = ("import os; os.nice(19); from tmrctl.hil import batch; "
            "batch.compile_into_cache()")
    try:
        subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True, close_fds=True)
    except OSError:
        return False
    return True


def _nan_none(a: np.ndarray) -> list[Any]:
    return [None if v != v else v for v in a.tolist()]


def _input_columns(sig: dict[str, np.ndarray], inp: np.ndarray, dt: float, ideal: bool
                   ) -> dict[str, list[Any]]:
    """Every tick's StepInput as the object path records it (sim.input_columns): the
    sensed fields from ``inp`` (with sensors) or the true state (ideal sensing), the rest
    as sim.run leaves them (a StepInput reused every tick, its fields kept)."""
    n = len(sig["t"])
    zeros, nones = [0.0] * n, [None] * n
    cols: dict[str, list[Any]] = {"t": sig["t"].tolist(), "dt": [dt] * n}
    if ideal:
        cols.update(theta_l=zeros, theta_r=zeros, gyro=nones, fix=[False] * n, fix_t=zeros,
                    fix_e=zeros, fix_n=zeros, fix_ve=nones, fix_vn=nones, fix_heading=nones)
    else:
        for j, name in enumerate(INPUT_ROWS):
            row = inp[j, :n]
            if name in ("gyro", "fix_ve", "fix_vn", "fix_heading"):
                cols[name] = _nan_none(row)
            elif name == "fix":
                cols[name] = (row != 0.0).tolist()
            else:
                cols[name] = row.tolist()
    cols["ideal"] = [ideal] * n
    # ideal sensing: the step's input pose is the plant's true one (sim.run: inp.x = plant.x)
    for name, src in zip(("x", "y", "phi", "w_l", "w_r", "v_x", "w"),
                         (*signals.TRUTH, *signals.SPROCKET_TRUE, "v_x_true", "w_true"),
                         strict=True):
        cols[name] = sig[src].tolist() if ideal else zeros
    cols["theta_dt"] = cols["fix_std"] = nones
    return {f: cols[f] for f in sim.StepInput.FIELDS}


def scenario_unsupported(sc: sim.Scenario) -> str | None:
    """Why the engine cannot run this built scenario (see :func:`unsupported`), or None."""
    return unsupported(sc.cfg) or _check_objects(sc)


def run(cfg: Config, record_inputs: bool = False) -> sim.SimResult:
    """Run one config on the engine: the same SimResult as ``sim.run(sim.build(cfg))``
    (signals and the facts metrics need). Raises ScenarioError as ``sim.build`` does and
    Unsupported for a config the engine does not run (see :func:`unsupported`)."""
    why = unsupported(cfg)
    if why is not None:
        raise Unsupported(why)
    return run_scenario(sim.build(cfg), record_inputs)


def run_scenario(sc: sim.Scenario, record_inputs: bool = False, compile_now: bool = True
                 ) -> sim.SimResult:
    """Run a built scenario on the engine: the SimResult of ``sim.run(sc, record_inputs=
    record_inputs)``, the recorded inputs included, without changing ``sc``. Raises
    Unsupported for what the engine does not run, and NotCompiled if ``compile_now`` is
    False and the loop would have to be compiled first. ``wall_s`` is the run's (its
    tables, state and loop); loading the compiled loop into the process, once, is
    ``info["load_s"]``."""
    why = scenario_unsupported(sc)
    if why is not None:
        raise Unsupported(why)
    cfg = sc.cfg
    inner_rate = cfg.controller.inner_rate
    dt = 1.0 / inner_rate
    nsub = max(1, math.ceil(cfg.sim.plant_rate / inner_rate - 1e-9))
    n = int(round(sc.duration * inner_rate))
    wall0 = time.perf_counter()
    table = reference_table(sc, n, dt)
    ps, q = _plant_arrays(sc.plant)
    se, ring = _sensor_arrays(sc.sensors)
    if sc.sensors is not None:
        mt, rs = rng_state(sc.sensors.rng)
    else:
        mt, rs = np.zeros(MT_N, dtype=np.int64), np.zeros(R_N)
    try:
        a = _stack_arrays(sc)
    except AttributeError as e:
        # the firmware's estimator or controllers have changed under the twin (a state the
        # twin reads is gone): refuse rather than run the old equations
        raise Unsupported(f"a changed firmware class (not ported to the engine: {e})"
                          ) from None
    ideal = sc.sensors is None
    out = np.empty((len(sim.SIGNALS), n))
    inp = np.empty((len(INPUT_ROWS), n if record_inputs and not ideal else 0))
    args = (table, n, dt, nsub, ideal, ps, q, se, ring, mt, rs, a["trl"], a["trr"], a["es"],
            a["ek"], a["eP"], a["eh"], a["st"], a["kc"], a["u"], a["ll"], a["lr"], a["o"],
            out, inp, sim.DIVERGE_M, sim.RUNAWAY_M)
    sig_t = _signature(args)
    load_s = 0.0
    if sig_t not in closed_loop.overloads:
        if not compile_now and not _cached(sig_t):
            raise NotCompiled("the batch engine is not compiled yet (numba's cache is cold)")
        t0 = time.perf_counter()
        closed_loop.compile(sig_t)  # from numba's cache, or compiled (and cached)
        load_s = time.perf_counter() - t0
    cpu0 = time.process_time()
    cnt = closed_loop(*args)
    wall, cpu = time.perf_counter() - wall0 - load_s, time.process_time() - cpu0
    nan_stop = cnt < 0
    cnt = abs(cnt)
    sig = {name: np.ascontiguousarray(out[j, :cnt]) for j, name in enumerate(sim.SIGNALS)}
    path = sim.path_tracking(sig)
    why = sim.why_diverged(path, cnt < n, float(sig["t"][-1]) if nan_stop else None)
    info: dict[str, Any] = {**sc.start, "terrain": sc.plant.terrain.name,
                            "trajectory": sc.trajectory.name, "inner_rate": inner_rate,
                            "plant_rate": inner_rate * nsub,
                            "outer_rate": inner_rate / sc.stack.ctrl.outer_every,
                            "torque_max": sc.robot.torque_max, "diverged_by": why,
                            "engine": "batch", "broke_off": cnt < n, "loop_cpu_s": cpu,
                            "load_s": load_s}
    if not ideal:
        es = a["es"]
        info.update(gnss_fixes=int(es[E_FIXES]), gnss_rejected=int(es[E_REJ]),
                    gyro_bias_est=float(es[E_GBIAS]), speed_scale=float(es[E_SSCALE]))
    if record_inputs:
        info["inputs"] = _input_columns(sig, inp, dt, ideal)
    return sim.SimResult(sig, cfg, why is not None, cnt * dt, wall, info, path)


def evaluate(cfg: Config) -> dict[str, Any]:
    """Every metric of `tmrctl sim` for one config, from the engine: the same dict as
    ``tmrctl.host.analysis.evaluate.run_one(cfg, ...)[1]`` (sim.result_metrics)."""
    m = sim.result_metrics(run(cfg))
    m["engine"] = "batch"
    return m
