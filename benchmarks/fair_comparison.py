"""The fair comparison of issue 15: `tmrctl tune` for the SMC and for the PID with the same
trial budget on the same training draws, then one validation campaign on held-out draws
(another campaign seed) with the tuned SMC, the tuned PID and the PID with the paper's
gains side by side; percentiles with 95 % bootstrap intervals per controller and metric.

    python benchmarks/fair_comparison.py                       # 60 trials x 12 draws each
    python benchmarks/fair_comparison.py --trials 100 --draws 16 --runs 300

Prints a Markdown table (the one in docs/campaigns.md) and writes everything under --out.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import tomllib
from pathlib import Path

from tmrctl.firmware import config
from tmrctl.host.campaign import command as campaigncmd
from tmrctl.host.campaign import report as campaign_report
from tmrctl.host.campaign import runner as campaign
from tmrctl.host.campaign import tune

# the field: every terrain preset on the level, mass +/- 20 %, RTK quality and gyro bias
BODY = """\
[base]
sim = {{ trajectory = "figure8", sensing = "rtk" }}
[vary]
"sim.terrain" = {{ dist = "choice", values = ["asphalt", "lawn", "dry_sand", "wet_clay", "mud"] }}
"robot.m" = {{ dist = "uniform", lo = 13.04, hi = 19.56 }}
"sensors.gnss_noise" = {{ dist = "loguniform", lo = 0.005, hi = 0.02 }}
"sensors.gyro_bias" = {{ dist = "normal", mean = 0.0, std = 0.01, lo = -0.03, hi = 0.03 }}
"""
TUNE = """\
[campaign]
seed = 2026
{body}
[tune]
draws = {draws}
validation_draws = {draws}
"""
VALIDATE = """\
[campaign]
runs = {runs}
seed = 4711
{body}
{variants}
"""
METRICS = ("xt_ss_rms", "xt_ss_max", "at_ss_rms", "torque_hp_rms", "sat_frac")


def _sets(best: Path) -> dict[str, object]:
    """best.toml as "section.key" = value pairs."""
    data = tomllib.loads(best.read_text())
    return {f"{s}.{k}": v for s, body in data.items() for k, v in body.items()}


def _variant(name: str, sets: dict[str, object]) -> str:
    body = ", ".join(f"{json.dumps(k)} = {json.dumps(v)}" for k, v in sets.items())
    return f"[[variant]]\nname = {json.dumps(name)}\nset = {{ {body} }}\n"


def _cell(metric: str, st: dict | None, q: int) -> str:
    if st is None:
        return "-"
    lo, hi = st[f"p{q}_ci95"]
    cm = metric.startswith(("xt_", "at_"))
    f = (lambda x: f"{100 * x:.2f}") if cm else (lambda x: f"{x:.3g}")
    return f"{f(st[f'p{q}'])} [{f(lo)}, {f(hi)}]" if math.isfinite(lo) else f(st[f"p{q}"])


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--trials", type=int, default=60)
    p.add_argument("--draws", type=int, default=12)
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--workers", type=int)
    p.add_argument("--out", default="runs/fair-comparison")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    body = BODY.format()
    spec = out / "tune.toml"
    spec.write_text(TUNE.format(body=body, draws=a.draws))
    workers = ["--workers", str(a.workers)] if a.workers else []
    t0 = time.monotonic()
    best = {}
    for ctl in ("smc", "pid"):
        code = tune.main([str(spec), "--controller", ctl, "--trials", str(a.trials), "--out",
                          str(out / f"tune-{ctl}"), *workers])
        if code != 0:
            return code
        best[ctl] = _sets(out / f"tune-{ctl}" / "best.toml")
    c = config.load().controller
    variants = (_variant("SMC (tuned)", best["smc"]) + _variant("PID (tuned)", best["pid"])
                + _variant("PID (paper)", {"controller.type": "pid",
                                           "controller.kp": c.paper_kp,
                                           "controller.ki": c.paper_ki}))
    vspec = out / "validate.toml"
    vspec.write_text(VALIDATE.format(runs=a.runs, body=body, variants=variants))
    vout = out / "validation"
    code = campaigncmd.main([str(vspec), "--out", str(vout), "--no-report", *workers]
                            + (["--resume"] if (vout / campaign.META).exists() else []))
    if code != 0:
        return code
    rows = list(campaign.iter_rows(vout))
    summary = campaign_report.summarize(rows)
    lines = [f"Tuning: {a.trials} trials x {a.draws} training draws per controller (campaign "
             f"seed 2026); validation: {a.runs} held-out draws (seed 4711), every terrain "
             "preset on the level, mass +/- 20 %, RTK noise 0.5-2 cm, gyro bias; figure-8 "
             "lap, 500 Hz inner. Percentile [95 % bootstrap interval]; lengths in cm, "
             "torque in N m, sat_frac as a share.", "",
             "| controller | runs | failed | " + " | ".join(
                 f"{m} p50 | {m} p90" for m in METRICS) + " |",
             "|---|---|---|" + "---|---|" * len(METRICS)]
    for name, e in summary.items():
        cells = []
        for m in METRICS:
            st = e["metrics"].get(m)
            cells += [_cell(m, st, 50), _cell(m, st, 90)]
        lines.append(f"| {name} | {e['runs']} | {e['failures']} | " + " | ".join(cells) + " |")
    for ctl in ("smc", "pid"):
        res = json.loads((out / f"tune-{ctl}" / "tune.json").read_text())
        lines.append("")
        lines.append(f"{ctl.upper()} tuned gains ({res['chosen']}): " + ", ".join(
            f"{k.split('.', 1)[1]} {v:.4g}" for k, v in best[ctl].items()
            if isinstance(v, float)))
    lines.append(f"\n({time.monotonic() - t0:.0f} s in all)")
    text = "\n".join(lines)
    (out / "table.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
