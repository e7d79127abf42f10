"""Prototype for the campaign batch engine (issue 15): the terrain plant stepped three ways,
on the same open-loop torque inputs, to choose how runs of one shape are batched.

- ``python``: today's ``TerrainPlant`` object, one run after another (the baseline);
- ``numpy``: the same equations on arrays over the batch (one array op per term);
- ``numba``: the same equations compiled per run and tick (plain floats, ``@njit``).

Prints plant ticks per second per core for each and the largest difference from the
Python plant over the run (they must agree to rounding). Usage:
``python benchmarks/proto_batch_plant.py [--runs 200] [--seconds 5]``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from tmrctl.firmware import config
from tmrctl.firmware.control.robot import G, RobotParams
from tmrctl.hil import terrain as terrain_mod
from tmrctl.hil.plant import V_ROLL, V_TURN, TerrainPlant

DT = 1e-3


def torques(k: int, run: int) -> tuple[float, float]:
    t = k * DT
    return 3.0 + 2.0 * math.sin(0.7 * t + run), 3.0 + 2.0 * math.cos(0.5 * t + 0.3 * run)


def python_plant(p: RobotParams, ter, runs: int, n: int) -> np.ndarray:
    out = np.empty((runs, 3))
    for j in range(runs):
        pl = TerrainPlant(p, ter, 0.1)
        for k in range(n):
            T_l, T_r = torques(k, j)
            pl.step(DT, T_l, T_r)
        out[j] = pl.x, pl.y, pl.phi
    return out


def _janosi_np(j: np.ndarray, K: float) -> np.ndarray:
    x = np.abs(j) / K
    small = x < 1e-4
    xs = np.where(small, 1.0, x)
    g = np.where(small, x * (0.5 - x / 6.0), 1.0 - (1.0 - np.exp(-xs)) / xs)
    return np.where(j >= 0.0, g, -g)


def numpy_plant(p: RobotParams, ter, runs: int, n: int) -> np.ndarray:
    z = np.zeros
    x, y, phi, vx, vy, w = z(runs), z(runs), z(runs), z(runs), z(runs), z(runs)
    wl, wr, Tl, Tr, zl, zr = z(runs), z(runs), z(runs), z(runs), z(runs), z(runs)
    jr = np.arange(runs)
    tm, tau = p.torque_max, p.torque_lag
    a = 1.0 - math.exp(-DT / tau) if tau > 0 else 1.0
    N = 0.5 * p.m * G
    muN, jf, hb, r, sg = ter.mu * N, p.L / 0.1, 0.5 * p.b, p.r, 0.1
    lim, ylim = 0.5 * p.L * 0.999, ter.mu_t * G
    for k in range(n):
        t = k * DT
        cl = np.clip(3.0 + 2.0 * np.sin(0.7 * t + jr), -tm, tm)
        cr = np.clip(3.0 + 2.0 * np.cos(0.5 * t + 0.3 * jr), -tm, tm)
        Tl += a * (cl - Tl)
        Tr += a * (cr - Tr)
        Fl = muN * _janosi_np(zl * jf, ter.K)
        Fr = muN * _janosi_np(zr * jf, ter.K)
        wl += DT * (Tl - r * Fl - p.mu_w * wl) / p.J
        wr += DT * (Tr - r * Fr - p.mu_w * wr) / p.J
        vl, vr = vx - hb * w, vx + hb * w
        rr = ter.mu_roll * N
        Rl, Rr = rr * np.tanh(vl / V_ROLL), rr * np.tanh(vr / V_ROLL)
        vx = vx + DT * ((Fl + Fr - Rl - Rr) / p.m + w * vy)
        eps = np.clip(p.L * vx * np.abs(w) / (2.0 * ter.mu_t * G), -lim, lim)
        c = (ter.mu_t * p.m * G * (p.L ** 2 - 4.0 * eps * eps) / (4.0 * p.L)
             / (0.925 * np.abs(w) + 0.15 * (np.abs(vx) + V_TURN) / p.b))
        w = (w + DT * hb * (Fr - Fl + Rl - Rr) / p.Iz) / (1.0 + DT * c / p.Iz)
        eps = np.clip(p.L * vx * np.abs(w) / (2.0 * ter.mu_t * G), -lim, lim)
        dem = w * vx  # lateral friction limited to mu_t m g (plant.lateral_velocity)
        vy = np.where(np.abs(dem) < ylim, -w * eps, vy + DT * (np.copysign(ylim, dem) - dem))
        vl, vr = vx - hb * w, vx + hb * w
        ul, ur = r * wl, r * wr
        zl = (zl + DT * (ul - vl)) / (1.0 + DT * np.maximum(np.abs(ul), np.abs(vl)) / sg)
        zr = (zr + DT * (ur - vr)) / (1.0 + DT * np.maximum(np.abs(ur), np.abs(vr)) / sg)
        cph, sph = np.cos(phi), np.sin(phi)
        x += (vx * cph - vy * sph) * DT
        y += (vx * sph + vy * cph) * DT
        ph = phi + w * DT
        phi = ph - 2.0 * math.pi * np.floor((ph + math.pi) / (2.0 * math.pi))
    return np.column_stack([x, y, phi])


def numba_plant_factory():
    from numba import njit

    @njit(cache=False, fastmath=False)
    def janosi(j, K):
        x = abs(j) / K
        g = x * (0.5 - x / 6.0) if x < 1e-4 else 1.0 - (1.0 - math.exp(-x)) / x
        return g if j >= 0.0 else -g

    @njit(cache=False, fastmath=False)
    def run(params, runs, n):
        m, b, L, r, Iz, J, mu_w, tm, tau, mu, K, mu_roll, mu_t = params
        a = 1.0 - math.exp(-DT / tau) if tau > 0 else 1.0
        N = 0.5 * m * G
        muN, jf, hb, sg = mu * N, L / 0.1, 0.5 * b, 0.1
        lim, ylim = 0.5 * L * 0.999, mu_t * G
        out = np.empty((runs, 3))
        for j in range(runs):
            x = y = phi = vx = vy = w = wl = wr = Tl = Tr = zl = zr = 0.0
            for k in range(n):
                t = k * DT
                cl = min(max(3.0 + 2.0 * math.sin(0.7 * t + j), -tm), tm)
                cr = min(max(3.0 + 2.0 * math.cos(0.5 * t + 0.3 * j), -tm), tm)
                Tl += a * (cl - Tl)
                Tr += a * (cr - Tr)
                Fl = muN * janosi(zl * jf, K)
                Fr = muN * janosi(zr * jf, K)
                wl += DT * (Tl - r * Fl - mu_w * wl) / J
                wr += DT * (Tr - r * Fr - mu_w * wr) / J
                vl, vr = vx - hb * w, vx + hb * w
                rr = mu_roll * N
                Rl, Rr = rr * math.tanh(vl / V_ROLL), rr * math.tanh(vr / V_ROLL)
                vx += DT * ((Fl + Fr - Rl - Rr) / m + w * vy)
                eps = min(max(L * vx * abs(w) / (2.0 * mu_t * G), -lim), lim)
                c = (mu_t * m * G * (L * L - 4.0 * eps * eps) / (4.0 * L)
                     / (0.925 * abs(w) + 0.15 * (abs(vx) + V_TURN) / b))
                w = (w + DT * hb * (Fr - Fl + Rl - Rr) / Iz) / (1.0 + DT * c / Iz)
                eps = min(max(L * vx * abs(w) / (2.0 * mu_t * G), -lim), lim)
                dem = w * vx
                if -ylim < dem < ylim:
                    vy = -w * eps
                else:
                    vy += DT * ((ylim if dem > 0.0 else -ylim) - dem)
                vl, vr = vx - hb * w, vx + hb * w
                ul, ur = r * wl, r * wr
                zl = (zl + DT * (ul - vl)) / (1.0 + DT * max(abs(ul), abs(vl)) / sg)
                zr = (zr + DT * (ur - vr)) / (1.0 + DT * max(abs(ur), abs(vr)) / sg)
                cph, sph = math.cos(phi), math.sin(phi)
                x += (vx * cph - vy * sph) * DT
                y += (vx * sph + vy * cph) * DT
                ph = phi + w * DT
                phi = ph - 2.0 * math.pi * math.floor((ph + math.pi) / (2.0 * math.pi))
            out[j, 0], out[j, 1], out[j, 2] = x, y, phi
        return out

    return run


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    cfg = config.load()
    p = RobotParams.from_config(cfg.robot)
    ter = terrain_mod.load("lawn")
    n = int(a.seconds / DT)
    py_runs = max(2, a.runs // 50)
    t0 = time.perf_counter()
    ref = python_plant(p, ter, py_runs, n)
    t_py = time.perf_counter() - t0
    rate_py = py_runs * n / t_py
    t0 = time.perf_counter()
    out_np = numpy_plant(p, ter, a.runs, n)
    t_np = time.perf_counter() - t0
    rate_np = a.runs * n / t_np
    run = numba_plant_factory()
    params = np.array([p.m, p.b, p.L, p.r, p.Iz, p.J, p.mu_w, p.torque_max, p.torque_lag,
                       ter.mu, ter.K, ter.mu_roll, ter.mu_t])
    t0 = time.perf_counter()
    run(params, 1, 10)
    t_jit = time.perf_counter() - t0
    t0 = time.perf_counter()
    out_nb = run(params, a.runs, n)
    t_nb = time.perf_counter() - t0
    rate_nb = a.runs * n / t_nb
    d_np = float(np.max(np.abs(out_np[:py_runs] - ref)))
    d_nb = float(np.max(np.abs(out_nb[:py_runs] - ref)))
    print(f"plant ticks/s, one core ({a.seconds:g} s runs at 1 kHz):")
    print(f"  python TerrainPlant : {rate_py / 1e6:7.3f} M  ({py_runs} runs)  baseline")
    print(f"  numpy over {a.runs:4d} runs: {rate_np / 1e6:7.3f} M  {rate_np / rate_py:6.1f} x  "
          f"max |d pose| {d_np:.1e}")
    print(f"  numba per run       : {rate_nb / 1e6:7.3f} M  {rate_nb / rate_py:6.1f} x  "
          f"max |d pose| {d_nb:.1e}  (compile {t_jit:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
