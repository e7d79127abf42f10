"""Figures of a replayed log: the simulator's figures (tmrctl.host.analysis.figures) on the log's
signals, plus the loop lateness histogram and the re-run command comparison."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tmrctl.firmware import signals  # noqa: E402
from tmrctl.host.analysis import figures  # noqa: E402

MAX_POINTS = 20_000  # per line: a 10-minute 500 Hz log is decimated 15x for plotting


def decimate(sig: Mapping[str, np.ndarray], max_points: int = MAX_POINTS
             ) -> dict[str, np.ndarray]:
    """Every k-th sample so that at most ``max_points`` remain (plots only; metrics use
    every tick)."""
    n = len(sig["t"])
    k = max(1, -(-n // max_points))
    return {name: np.asarray(v)[::k] for name, v in sig.items()}


def run_figures(label: str, sig: Mapping[str, np.ndarray], out: Path, true_pose: bool
                ) -> list[Path]:
    """The simulator's five figures for one log; the trajectory figure shows both the
    true pose and the estimate when the log has the true pose."""
    out.mkdir(parents=True, exist_ok=True)
    s = decimate(sig)
    runs = {label: s}
    if true_pose:
        traj_runs = {f"{label} true": s, f"{label} estimate": signals.without_truth(s)}
    else:
        traj_runs = {f"{label} estimate": s}
    return [figures.trajectory(traj_runs, out / "trajectory.png"),
            figures.tracking(runs, out / "tracking_xy.png"),
            figures.slip(runs, out / "slip.png"),
            figures.wheels(runs, out / "wheel_speeds.png"),
            figures.torques(runs, out / "torques.png")]


def lateness_histogram(timing: Mapping[str, np.ndarray], path: Path,
                       overruns: int | None = None, ticks: int | None = None) -> Path:
    """Histogram over the /timing snapshots of the loop's wake-up lateness (each snapshot
    gives the p50, p99 and max of its window), log-spaced bins, us."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    vals = [timing[k][np.isfinite(timing[k])] for k in ("late_p50_us", "late_p99_us",
                                                        "late_max_us")]
    pos = np.concatenate([v[v > 0] for v in vals]) if any(len(v) for v in vals) else np.array([])
    lo = max(0.1, float(pos.min()) if len(pos) else 1.0)
    hi = max(lo * 10, float(pos.max()) if len(pos) else 10.0)
    bins = np.geomspace(lo, hi * 1.01, 40)
    for v, name in zip(vals, ("p50 per window", "p99 per window", "max per window"),
                       strict=True):
        if len(v):
            ax.hist(np.clip(v, lo, None), bins=bins, alpha=0.55, label=f"{name} ({len(v)})")
    ax.set_xscale("log")
    ax.set_xlabel("wake-up lateness (us)")
    ax.set_ylabel("timing snapshots")
    title = "Loop lateness"
    if overruns is not None:
        title += f": {overruns} overruns" + (f" in {ticks} ticks" if ticks else "")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rerun_torques(t: np.ndarray, recorded: tuple[np.ndarray, np.ndarray],
                  recomputed: tuple[np.ndarray, np.ndarray], label: str, path: Path) -> Path:
    """Recorded against recomputed torque commands, and their difference."""
    s = decimate({"t": t, "rl": recorded[0], "rr": recorded[1], "nl": recomputed[0],
                  "nr": recomputed[1]})
    fig, axs = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    axs[0].plot(s["t"], s["rl"], lw=0.8, label="left recorded")
    axs[0].plot(s["t"], s["nl"], lw=0.8, ls="--", label=f"left {label}")
    axs[0].plot(s["t"], s["rr"], lw=0.8, label="right recorded")
    axs[0].plot(s["t"], s["nr"], lw=0.8, ls="--", label=f"right {label}")
    axs[1].plot(s["t"], s["nl"] - s["rl"], lw=0.8, label="left")
    axs[1].plot(s["t"], s["nr"] - s["rr"], lw=0.8, label="right")
    axs[0].set_ylabel("torque (N m)")
    axs[1].set_ylabel("recomputed - recorded (N m)")
    axs[1].set_xlabel("t (s)")
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
