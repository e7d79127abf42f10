"""The SMC / tuned PID / paper's PID table of docs/model.md (issue 13).

Paths: the figure-8, the 0.5 m circle (15 s, about 5 laps), a 4 m square driven at
0.8 m/s whose waypoint corners the reference fit rounds to about 0.3 m radius
(benchmarks/paths/square_corners.csv), and a 1.5 m lane change over 4 m at 1 m/s
(benchmarks/paths/lane_change.csv); terrains lawn and mud; ideal and RTK sensing. Each
cell is mean [min-max] over seeds 1-5 (the seed draws the sensor noise, so an ideal-sensing
cell is one run) of the cross-track ss RMS and max (cm, t >= 5 s), torque_hp_rms (N m)
and sat_frac (%). Prints a Markdown table.

Usage: python benchmarks/table_control.py [--workers N] [--seeds N]
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from tmrctl.firmware import config, metrics
from tmrctl.hil import sim

HERE = Path(__file__).resolve().parent
PATHS = {
    "figure-8": ["sim.trajectory=figure8"],
    "circle 0.5 m": ["sim.trajectory=circle", "trajectory.circle_radius=0.5",
                     "sim.duration=15"],
    "square corners": [f"sim.trajectory={HERE / 'paths' / 'square_corners.csv'}"],
    "lane change": [f"sim.trajectory={HERE / 'paths' / 'lane_change.csv'}"],
}
CONTROLLERS = ("SMC", "PID tuned", "PID paper")


def controller_sets(name: str, cfg: config.Config) -> list[str]:
    ct = cfg.controller
    if name == "SMC":
        return ["controller.type=smc"]
    if name == "PID tuned":
        return ["controller.type=pid"]
    return ["controller.type=pid", f"controller.kp={ct.paper_kp}",
            f"controller.ki={ct.paper_ki}"]


def one(sets: list[str]) -> dict[str, float]:
    cfg = config.load(overrides=sets)
    sc = sim.build(cfg)
    res = sim.run(sc)
    m = metrics.compute(res.signals, sc.robot.torque_max)
    return {"xt_rms": 100 * m["xt_ss_rms"], "xt_max": 100 * m["xt_ss_max"],
            "hp": m["torque_hp_rms"], "sat": 100 * m["sat_frac"],
            "div": float(res.diverged)}


def cell(rs: list[dict[str, float]], key: str, fmt: str) -> str:
    v = np.array([r[key] for r in rs])
    if len(v) == 1:
        return format(v[0], fmt)
    return f"{format(v.mean(), fmt)} [{format(v.min(), fmt)}-{format(v.max(), fmt)}]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=5)
    a = ap.parse_args(argv)
    base = config.load()
    jobs: list[tuple[tuple[str, str, str, str], list[str]]] = []
    for path, psets in PATHS.items():
        for terrain in ("lawn", "mud"):
            for sensing in ("ideal", "rtk"):
                for c in CONTROLLERS:
                    seeds = range(1, a.seeds + 1) if sensing == "rtk" else [1]
                    for seed in seeds:
                        jobs.append(((path, terrain, sensing, c),
                                     [*psets, f"sim.terrain={terrain}",
                                      f"sim.sensing={sensing}", f"sim.seed={seed}",
                                      *controller_sets(c, base)]))
    with ProcessPoolExecutor(a.workers) as ex:
        results = list(ex.map(one, [j[1] for j in jobs]))
    cells: dict[tuple[str, str, str, str], list[dict[str, float]]] = {}
    for (key, _), r in zip(jobs, results, strict=True):
        cells.setdefault(key, []).append(r)
    ct = base.controller
    print(f"SMC / PID tuned (kp {ct.kp:g}, ki {ct.ki:g}) / PID paper (kp "
          f"{ct.paper_kp:g}, ki {ct.paper_ki:g}); RTK cells: mean [min-max] over "
          f"seeds 1-{a.seeds}; ideal: one run\n")
    print("| path | terrain | sensing | controller | xt_ss RMS (cm) | xt_ss max (cm) | "
          "torque_hp_rms (N m) | sat_frac (%) | diverged |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (path, terrain, sensing, c), rs in cells.items():
        ndiv = int(sum(r["div"] for r in rs))
        print(f"| {path} | {terrain} | {sensing} | {c} | {cell(rs, 'xt_rms', '.2f')} | "
              f"{cell(rs, 'xt_max', '.2f')} | {cell(rs, 'hp', '.4f')} | "
              f"{cell(rs, 'sat', '.2f')} | {ndiv}/{len(rs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
