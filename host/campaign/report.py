"""A campaign's summary (percentiles with bootstrap intervals, failure rate, worst runs)
and its self-contained ``report.html`` (distributions per variant, metric against each
varied key, the worst runs with their figures)."""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.host.campaign import runner as campaign

PERCENTILES = (50, 90, 99)
LEAD_METRICS = ("xt_ss_rms", "xt_ss_max", "ss_rms", "ss_max", "e_max",
                "torque_hp_rms", "sat_frac", "obs_rms")
"""Shown first, where a run has them; every other numeric metric follows."""
NOT_METRICS = {"run", "seed", "inner_rate", "sim_s"}


def metric_names(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Numeric metric columns, lead metrics first."""
    names: list[str] = []
    for row in rows:
        for k, v in row.items():
            if (k not in names and k not in NOT_METRICS and not k.startswith("draw.")
                    and isinstance(v, int | float) and not isinstance(v, bool)):
                names.append(k)
    lead = [m for m in LEAD_METRICS if m in names]
    return lead + sorted(m for m in names if m not in lead)


def bootstrap_ci(x: np.ndarray, q: float, n_boot: int = 1000, seed: int = 0
                 ) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the q-th percentile of ``x``."""
    if x.size < 2:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_boot, x.size))
    est = np.percentile(x[idx], q, axis=1)
    lo, hi = np.percentile(est, [2.5, 97.5])
    return float(lo), float(hi)


def summarize(rows: Sequence[dict[str, Any]], worst_n: int = 5) -> dict[str, Any]:
    """Per variant: runs, failures, failure rate, and per metric the mean, percentiles (with
    95 % bootstrap intervals) and max; and the worst runs by each metric."""
    out: dict[str, Any] = {}
    names = metric_names(rows)
    for variant in sorted({r["variant"] for r in rows}):
        vr = [r for r in rows if r["variant"] == variant]
        fails = [r for r in vr if campaign._failed(r)]
        entry: dict[str, Any] = {"runs": len(vr), "failures": len(fails),
                                 "failure_rate": len(fails) / len(vr) if vr else math.nan,
                                 "failed_runs": sorted(r["run"] for r in fails)[:50],
                                 "engines": engines(vr), "metrics": {}, "worst": {}}
        for m in names:
            x = np.array([r.get(m, math.nan) for r in vr], dtype=float)
            x = x[np.isfinite(x)]
            if x.size == 0:
                continue
            st: dict[str, Any] = {"n": int(x.size), "mean": float(x.mean()),
                                  "max": float(x.max())}
            for q in PERCENTILES:
                st[f"p{q}"] = float(np.percentile(x, q))
                st[f"p{q}_ci95"] = bootstrap_ci(x, q)
            entry["metrics"][m] = st
            ranked = sorted((r for r in vr if math.isfinite(r.get(m, math.nan))),
                            key=lambda r: -r[m])
            entry["worst"][m] = [(r["run"], r[m]) for r in ranked[:worst_n]]
        out[variant] = entry
    return out


def engines(rows: Sequence[dict[str, Any]]) -> dict[str, int]:
    """How many rows each engine computed: "batch", or "object: WHY" (the batch engine
    does not run what the config uses, so that run took the object path)."""
    out: dict[str, int] = {}
    for r in rows:
        e = r.get("engine") or "none (not built)"
        out[e] = out.get(e, 0) + 1
    return dict(sorted(out.items()))


def format_summary(summary: dict[str, Any], metrics: Sequence[str] | None = None) -> str:
    """The summary as a text table: one line per variant and metric."""
    lines = []
    for variant, e in summary.items():
        lines.append(f"{variant}: {e['runs']} runs, {e['failures']} failed "
                     f"({100 * e['failure_rate']:.1f} %)")
        for engine, n in e.get("engines", {}).items():
            if engine.startswith("object: "):
                lines.append(f"  {n} runs on the object path: the batch engine does not "
                             f"run {engine.removeprefix('object: ')}")
            elif engine != "batch":
                lines.append(f"  {n} runs: {engine}")
        names = metrics or list(e["metrics"])[:6]
        for m in names:
            st = e["metrics"].get(m)
            if st is None:
                continue
            lo, hi = st["p90_ci95"]
            lines.append(f"  {m:>14}: p50 {st['p50']:.4g}  p90 {st['p90']:.4g} "
                         f"[{lo:.4g}-{hi:.4g}]  p99 {st['p99']:.4g}  max {st['max']:.4g}")
    return "\n".join(lines)


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _ecdf_figure(rows: Sequence[dict[str, Any]], metric: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for variant in sorted({r["variant"] for r in rows}):
        x = np.sort([r[metric] for r in rows if r["variant"] == variant
                     and math.isfinite(r.get(metric, math.nan))])
        if x.size:
            ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", label=variant)
    ax.set_xlabel(metric)
    ax.set_ylabel("share of runs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _scatter_figure(rows: Sequence[dict[str, Any]], metric: str, key: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 3))
    for variant in sorted({r["variant"] for r in rows}):
        pts = [(r[key], r[metric]) for r in rows if r["variant"] == variant
               and math.isfinite(r.get(metric, math.nan))]
        if not pts:
            continue
        xs = [p[0] for p in pts]
        if all(isinstance(x, int | float) for x in xs):
            ax.scatter(xs, [p[1] for p in pts], s=8, alpha=0.6, label=variant)
        else:
            cats = sorted({str(x) for x in xs})
            pos = {c: i for i, c in enumerate(cats)}
            jit = np.random.default_rng(0).uniform(-0.15, 0.15, len(xs))
            ax.scatter([pos[str(x)] + j for x, j in zip(xs, jit, strict=True)],
                       [p[1] for p in pts], s=8, alpha=0.6, label=variant)
            ax.set_xticks(range(len(cats)), cats, rotation=30, fontsize=7)
    ax.set_xlabel(key.removeprefix("draw."))
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _png(fig)


def _run_figure(out: Path, run: int, variant: str) -> str | None:
    """Re-run one run and draw its path against the reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tmrctl.hil import sim
    from tmrctl.host.analysis import evaluate

    try:
        cfg, _ = campaign.run_config(out, run, variant)
        res, _ = evaluate.run_one(cfg, variant, progress=False)
    except (campaign.CampaignError, sim.ScenarioError):
        return None
    s = res.signals
    fig, ax = plt.subplots(figsize=(4, 3.2))
    ax.plot(s["x_d"], s["y_d"], "k--", lw=0.8, label="reference")
    ax.plot(s["x_true"], s["y_true"], lw=1.0, label="robot")  # a simulation: the truth
    ax.set_aspect("equal", "datalim")
    ax.set_title(f"run {run} ({variant})", fontsize=9)
    ax.legend(fontsize=7)
    return _png(fig)


def write_html(out: Path, rows: Sequence[dict[str, Any]], summary: dict[str, Any],
               worst_figures: int = 3) -> Path:
    """Write ``out/report.html`` with every figure inlined."""
    names = metric_names(rows)
    shown = names[:4]
    varied = sorted({k for r in rows for k in r if k.startswith("draw.")})
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>tmrctl campaign"
             "</title><style>body{font-family:sans-serif;margin:2em}table{border-collapse:"
             "collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
             "img{margin:4px}</style></head><body><h1>tmrctl campaign</h1>"]
    parts.append("<h2>Summary</h2><table><tr><th>variant</th><th>runs</th><th>failed</th>"
                 + "".join(f"<th>{html.escape(m)} p50</th><th>p90 [95 % CI]</th>"
                           f"<th>max</th>" for m in shown) + "</tr>")
    for variant, e in summary.items():
        cells = [f"<td>{html.escape(variant)}</td><td>{e['runs']}</td>"
                 f"<td>{e['failures']} ({100 * e['failure_rate']:.1f} %)</td>"]
        for m in shown:
            st = e["metrics"].get(m)
            if st is None:
                cells.append("<td></td><td></td><td></td>")
                continue
            lo, hi = st["p90_ci95"]
            cells.append(f"<td>{st['p50']:.4g}</td><td>{st['p90']:.4g} [{lo:.4g}-{hi:.4g}]"
                         f"</td><td>{st['max']:.4g}</td>")
        parts.append("<tr>" + "".join(cells) + "</tr>")
    parts.append("</table><h2>Distributions</h2>")
    for m in shown:
        parts.append(f"<img alt='ECDF of {html.escape(m)}' src='{_ecdf_figure(rows, m)}'>")
    if varied and shown:
        parts.append(f"<h2>{html.escape(shown[0])} against each varied key</h2>")
        for k in varied:
            parts.append(f"<img alt='{html.escape(k)}' src='{_scatter_figure(rows, shown[0], k)}'>")
    if shown:
        parts.append(f"<h2>Worst runs by {html.escape(shown[0])}</h2><table><tr><th>variant"
                     "</th><th>run</th><th>value</th><th>draw</th></tr>")
        figs = []
        for variant, e in summary.items():
            for run, val in e["worst"].get(shown[0], []):
                row = next(r for r in rows if r["run"] == run and r["variant"] == variant)
                draw = ", ".join(f"{k.removeprefix('draw.')}={row[k]:.4g}"
                                 if isinstance(row[k], float) else
                                 f"{k.removeprefix('draw.')}={row[k]}" for k in varied)
                parts.append(f"<tr><td>{html.escape(variant)}</td><td>{run}</td>"
                             f"<td>{val:.4g}</td><td style='text-align:left'>"
                             f"{html.escape(draw)}</td></tr>")
            for run, _ in e["worst"].get(shown[0], [])[:worst_figures]:
                img = _run_figure(out, run, variant)
                if img:
                    figs.append(f"<img alt='run {run}' src='{img}'>")
        parts.append("</table>" + "".join(figs))
        parts.append("<p>Re-run any run with <code>tmrctl sim --from-campaign DIR --run K "
                     "--variant NAME</code>.</p>")
    parts.append("</body></html>")
    path = out / "report.html"
    path.write_text("".join(parts))
    return path
