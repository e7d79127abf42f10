"""The Table-3-style comparison printed by the simulator and the report tools."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

ROWS: tuple[tuple[str, str, float, str], ...] = (
    # (metric key, label, scale, unit)
    ("wall_s", "Computation time", 1.0, "s"),
    ("e_max", "Maximum error", 100.0, "cm"),
    ("e_mean", "Average error", 100.0, "cm"),
    ("e_mse", "Mean squared error", 1e4, "cm^2"),
    ("ss_rms", "Steady-state RMS (t >= 5 s)", 100.0, "cm"),
    ("ss_max", "Steady-state max (t >= 5 s)", 100.0, "cm"),
    ("xt_ss_rms", "Cross-track RMS (t >= 5 s)", 100.0, "cm"),
    ("xt_ss_max", "Cross-track max (t >= 5 s)", 100.0, "cm"),
    ("at_ss_rms", "Along-track RMS (t >= 5 s)", 100.0, "cm"),
    ("obs_max", "Slip estimate max error", 1.0, ""),
    ("obs_rms", "Slip estimate RMS error", 1.0, ""),
    ("torque_tv", "Torque variation", 1.0, "N m/s"),
    ("torque_hp_rms", "Torque RMS above 10 Hz", 1.0, "N m"),
    ("sat_frac", "Ticks at torque limit", 100.0, "%"),
    ("speed_limited_frac", "Ticks at wheel-speed limit", 100.0, "%"),
    ("diverged", "Diverged", 1.0, ""),
)


def _cell(v: Any, scale: float) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v * scale:.4g}"


def format_table(runs: Mapping[str, Mapping[str, Any]]) -> str:
    """A plain-text table: one row per metric, one column per run."""
    names = list(runs)
    head = ["Metric", *names]
    rows = []
    for key, label, scale, unit in ROWS:
        lab = f"{label} ({unit})" if unit else label
        rows.append([lab, *(_cell(runs[n].get(key), scale) for n in names)])
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    line = "  ".join("-" * w for w in widths)
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)), line]
    out += ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                      for i, (c, w) in enumerate(zip(r, widths, strict=True))) for r in rows]
    return "\n".join(out)


def format_markdown(runs: Mapping[str, Mapping[str, Any]]) -> str:
    """The same table in Markdown."""
    names = list(runs)
    out = ["| Metric | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for key, label, scale, unit in ROWS:
        lab = f"{label} ({unit})" if unit else label
        out.append(f"| {lab} | " + " | ".join(_cell(runs[n].get(key), scale)
                                              for n in names) + " |")
    return "\n".join(out)
