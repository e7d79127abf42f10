"""Figures of docs/realtime.md from demo runs: where the real-time torque chatter was.

For each ``LABEL=DIR`` (a `tmrctl demo --out DIR`), from its MCAP log: the share of
ticks that found no new encoder sample (or two) per second, reconstructed from the raw
CAN frames the service logged in each tick, and the torque above 10 Hz (RMS per 0.5 s);
and a one-second window of the left torque command.

Usage: python benchmarks/plot_rt_anatomy.py OUT.png LABEL=DIR [LABEL=DIR ...]
           [--window T0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tmrctl.firmware.metrics import HP_CUTOFF, high_pass  # noqa: E402
from tmrctl.host.log.mcap_log import iter_messages  # noqa: E402

STATUS_ID = 0x182  # ENCODER_STATUS: one per card cycle


def load(out: Path) -> dict[str, np.ndarray]:
    files = sorted((out / "logs").glob("*.mcap"))
    frames: dict[float, int] = {}
    t, T_l = [], []
    for topic, _s, _t, m in iter_messages(files, topics=["/raw/can", "/tick"]):
        if topic == "/raw/can":
            if m["id"] == STATUS_ID:
                frames[m["t"]] = frames.get(m["t"], 0) + 1
        elif m["flags"] & 2:  # running
            t.append(m["t"])
            T_l.append(m["T_l"])
    ta = np.asarray(t)
    n = np.array([frames.get(x, 0) for x in t])
    return {"t": ta - ta[0], "T_l": np.asarray(T_l), "frames": n}


def per_window(t: np.ndarray, x: np.ndarray, w: float, fn) -> tuple[np.ndarray, np.ndarray]:
    edges = np.arange(0.0, t[-1] + w, w)
    idx = np.digitize(t, edges) - 1
    mids, vals = [], []
    for k in range(len(edges) - 1):
        sel = idx == k
        if sel.any():
            mids.append(edges[k] + w / 2)
            vals.append(fn(x[sel]))
    return np.asarray(mids), np.asarray(vals)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("runs", nargs="+", metavar="LABEL=DIR")
    ap.add_argument("--window", type=float, default=3.0, help="start of the zoom, s")
    a = ap.parse_args()
    runs = {lab: load(Path(d)) for lab, d in (r.split("=", 1) for r in a.runs)}
    fig, axs = plt.subplots(3, 1, figsize=(8, 8.5))
    for lab, s in runs.items():
        dt = float(np.median(np.diff(s["t"])))
        hp = high_pass(s["T_l"], dt, HP_CUTOFF)
        m0, none = per_window(s["t"], (s["frames"] == 0).astype(float), 1.0, np.mean)
        axs[0].plot(m0, 100 * none, lw=1, label=f"{lab}: no new sample")
        m2, two = per_window(s["t"], (s["frames"] >= 2).astype(float), 1.0, np.mean)
        axs[0].plot(m2, 100 * two, lw=0.8, ls="--", label=f"{lab}: two")
        mh, rms = per_window(s["t"], hp, 0.5, lambda x: float(np.sqrt(np.mean(x * x))))
        axs[1].plot(mh, rms, lw=1, label=lab)
        sel = (s["t"] >= a.window) & (s["t"] < a.window + 1.0)
        axs[2].plot(s["t"][sel], s["T_l"][sel], lw=0.8, label=lab)
    axs[0].set_ylabel("ticks (%) per second")
    axs[0].set_title("Encoder samples a tick found (from the CAN frames logged per tick)")
    axs[1].set_ylabel(f"torque above {HP_CUTOFF:g} Hz,\nRMS per 0.5 s (N m)")
    axs[1].set_yscale("log")
    axs[2].set_ylabel("left torque (N m)")
    axs[2].set_xlabel("t (s) from the start of the run")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(a.out, dpi=100)


if __name__ == "__main__":
    main()
