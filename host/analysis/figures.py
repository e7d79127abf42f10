"""Figures like the paper's Figs 4-7 and 9, from recorded signals (one or several runs)."""

from __future__ import annotations

import multiprocessing
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tmrctl.firmware import signals  # noqa: E402

Signals = Mapping[str, np.ndarray]


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectory(runs: Mapping[str, Signals], path: Path) -> Path:
    """Fig 4: the path driven (signals.actual_path: the truth where known, else the
    estimate) against the reference."""
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    first = next(iter(runs.values()))
    ax.plot(first["x_d"], first["y_d"], "k--", lw=1.2, label="reference")
    for name, s in runs.items():
        ax.plot(*signals.actual_path(s), lw=1.2, label=name)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Trajectory tracking")
    return _save(fig, path)


def tracking(runs: Mapping[str, Signals], path: Path) -> Path:
    """Figs 5-6: x and y (signals.actual_path) against the reference over time, and the
    position error."""
    fig, axs = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    first = next(iter(runs.values()))
    axs[0].plot(first["t"], first["x_d"], "k--", lw=1, label="x reference")
    axs[1].plot(first["t"], first["y_d"], "k--", lw=1, label="y reference")
    for name, s in runs.items():
        x, y = signals.actual_path(s)
        axs[0].plot(s["t"], x, lw=1, label=f"x {name}")
        axs[1].plot(s["t"], y, lw=1, label=f"y {name}")
        axs[2].plot(s["t"], 100 * np.hypot(x - s["x_d"], y - s["y_d"]), lw=1, label=name)
    axs[0].set_ylabel("x (m)")
    axs[1].set_ylabel("y (m)")
    axs[2].set_ylabel("position error (cm)")
    axs[2].set_xlabel("t (s)")
    axs[2].set_yscale("log")
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    return _save(fig, path)


def slip(runs: Mapping[str, Signals], path: Path) -> Path:
    """Fig 7: the slip estimate against the true slip, and the estimation error."""
    fig, axs = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for name, s in runs.items():
        if not np.isfinite(s["s_l_hat"]).any():
            continue
        axs[0].plot(s["t"], s["s_l"], lw=1, label=f"true left ({name})")
        axs[0].plot(s["t"], s["s_l_hat"], lw=1, ls="--", label=f"estimate left ({name})")
        axs[0].plot(s["t"], s["s_r"], lw=0.8, alpha=0.7, label=f"true right ({name})")
        axs[0].plot(s["t"], s["s_r_hat"], lw=0.8, ls="--", alpha=0.7,
                    label=f"estimate right ({name})")
        axs[1].plot(s["t"], s["s_l_hat"] - s["s_l"], lw=1, label=f"left ({name})")
        axs[1].plot(s["t"], s["s_r_hat"] - s["s_r"], lw=1, label=f"right ({name})")
    axs[0].set_ylabel("slip")
    axs[0].set_ylim(-0.5, 0.6)
    axs[1].set_ylabel("estimate - true")
    axs[1].set_ylim(-0.1, 0.1)
    axs[1].set_xlabel("t (s)")
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def wheels(runs: Mapping[str, Signals], path: Path) -> Path:
    """Fig 9f: sprocket speeds (the true ones where known) and their references."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for name, s in runs.items():
        w_l, w_r = signals.actual_sprocket_speeds(s)
        ax.plot(s["t"], w_l, lw=1, label=f"left ({name})")
        ax.plot(s["t"], w_r, lw=1, label=f"right ({name})")
        ax.plot(s["t"], s["w_l_ref"], lw=0.7, ls="--", label=f"left ref ({name})")
        ax.plot(s["t"], s["w_r_ref"], lw=0.7, ls="--", label=f"right ref ({name})")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("sprocket speed (rad/s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def torques(runs: Mapping[str, Signals], path: Path) -> Path:
    """Motor torque commands at the sprockets."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for name, s in runs.items():
        ax.plot(s["t"], s["T_l"], lw=0.8, label=f"left ({name})")
        ax.plot(s["t"], s["T_r"], lw=0.8, label=f"right ({name})")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("torque (N m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


FIGURES = (("trajectory.png", trajectory), ("tracking_xy.png", tracking),
           ("slip.png", slip), ("wheel_speeds.png", wheels), ("torques.png", torques))
_RUNS: Mapping[str, Signals] = {}  # the runs a forked worker draws (inherited, not sent)


def _draw(i: int, path: Path) -> Path:
    return FIGURES[i][1](_RUNS, path)


def all_figures(runs: Mapping[str, Signals], out: Path, jobs: int = 1) -> list[Path]:
    """Write every figure of a run (or of several runs overlaid) into ``out``; with
    ``jobs`` > 1 in as many forked processes (matplotlib spends a second or more on the
    text and ticks of each figure, the same in each process)."""
    global _RUNS
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name, _ in FIGURES]
    jobs = min(jobs, len(FIGURES))
    if jobs <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return [draw(runs, p) for (_, draw), p in zip(FIGURES, paths, strict=True)]
    _RUNS = runs
    try:
        # the slowest (three panels) first, so that it does not come last
        order = [1, 2, 0, 3, 4]
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            done = pool.starmap(_draw, [(i, paths[i]) for i in order], chunksize=1)
    finally:
        _RUNS = {}
    return [done[order.index(i)] for i in range(len(FIGURES))]
