"""``tmrctl replay LOG.mcap``: what a log says, the Table-3 metrics, figures, re-run.

    tmrctl replay LOG.mcap [--from S] [--to S] [--json FILE] [--out DIR] [--csv TOPICS]
    tmrctl replay LOG.mcap --rerun [--set section.key=value ...]
    tmrctl replay LOG.mcap --resim [--set section.key=value ...]

Exit codes: 0 done (also for a log cut off by a crash: it is read up to its last complete
chunk and a warning is printed); 1 the re-run (or the re-simulation) without --set did not
reproduce the recorded commands (the recorded run); 2 bad usage, or a file that is not a
tmrctl log, or of an unsupported schema version, or that cannot be re-run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.args import finite, output_dir_problem, output_file_problem
from tmrctl.firmware.io.telemetry import STATE_NAME
from tmrctl.host.log.load import LogRun
from tmrctl.host.toolrun import ToolError, run_tool

PROG = "tmrctl replay"


def build_parser() -> argparse.ArgumentParser:
    """The ``tmrctl replay`` argument parser."""
    p = cliargs.ArgumentParser(
        prog=PROG, description="Summary, Table-3 metrics, figures and re-run of a tmrctl MCAP "
        "log (from tmrctl sim, tmrctl record or the robot service).")
    p.add_argument("log", metavar="LOG.mcap", help="the log (rotated segments are followed)")
    p.add_argument("--from", dest="start", type=finite, metavar="S",
                   help="window start, s from the log's first message")
    p.add_argument("--to", dest="end", type=finite, metavar="S",
                   help="window end, s from the log's first message")
    p.add_argument("--json", metavar="FILE", help="write summary, metrics and re-run as JSON")
    p.add_argument("--out", metavar="DIR", help="write the figures (and CSV files) here")
    p.add_argument("--csv", metavar="TOPICS",
                   help="export these topics as CSV (comma-separated, or 'all') into --out "
                   "(default ./<log name>_csv)")
    p.add_argument("--rerun", action="store_true",
                   help="recompute the torque commands from the recorded inputs and compare")
    p.add_argument("--resim", action="store_true",
                   help="re-simulate the recorded conditions (closed loop) and compare metrics")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config change for --rerun / --resim, e.g. controller.lambda1=2")
    p.add_argument("--quiet", action="store_true", help="print only the metrics table")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tmrctl replay``; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    if args.set and not (args.rerun or args.resim):
        print(f"{PROG}: error: --set needs --rerun or --resim", file=sys.stderr)
        return 2
    # the truncation warnings are reported by _load already
    return run_tool(PROG, _replay, args, already_said="cut off")


def _replay(args: argparse.Namespace) -> int:
    from tmrctl.host.analysis import rerun
    from tmrctl.host.analysis.table import format_table
    from tmrctl.host.log.csv_export import CsvExport

    # output paths are checked before the log is read, not found wrong at the end
    bad = [f"--json {output_file_problem(args.json)}"] if args.json and \
        output_file_problem(args.json) else []
    if args.out and output_dir_problem(args.out):
        bad.append(f"--out {output_dir_problem(args.out)}")
    if bad:
        raise ToolError("\n".join(bad))
    export = None
    if args.csv:
        topics = [t.strip() for t in args.csv.split(",") if t.strip()]
        if not topics:
            raise ToolError("--csv needs a topic list, e.g. /tick,/events, or 'all'")
        csv_dir = Path(args.out) if args.out else Path(f"{Path(args.log).stem}_csv")
        export = CsvExport(csv_dir, topics)
    run = _load(args, export)
    for line in run.truncated:
        print(f"{PROG}: warning: {line}", file=sys.stderr)
    summary = run.summary()
    m = run.metrics()
    payload: dict[str, Any] = {"summary": summary, "metrics": m}
    if not args.quiet:
        print(format_summary(summary))
    label = run.label()
    runs = run.runs() if m else []
    if m:
        print(format_table({label: m}))
        pose = ("the TRUE pose (simulator)" if run.pose_source == "true"
                else "the pose ESTIMATE (no true pose in this log)")
        print(f"(metrics over {m['ticks']} ticks, tracking error from {pose})")
    if len(runs) > 1:  # a day of missions in one log: each run, then the whole
        print(f"{len(runs)} runs (each from its own start; the table above is the whole):")
        for k, r in enumerate(runs, 1):
            r["metrics"] = rm = run.run_metrics(r)
            print(format_run_line(k, r, rm))
        payload["runs"] = [{k: v for k, v in r.items() if k not in ("i0", "i1")}
                           for r in runs]
    for note in run.notes:
        print(f"note: {note}")
    code = 0
    res = None
    if args.rerun:
        try:
            res = rerun.rerun(run, args.set)
        except rerun.RerunError as e:
            raise ToolError(f"--rerun: {e}") from None
        payload["rerun"] = res.as_dict()
        print(format_rerun(res))
        if args.set:
            torque_max = run.metric_params()[0]
            rec_m, new_m = res.actuation(torque_max)
            print(format_table({"recorded": rec_m, "re-run (open loop)": new_m}))
            payload["rerun"]["actuation"] = {"recorded": rec_m, "rerun": new_m}
        elif not res.matches:
            code = 1
    if args.resim:
        try:
            sim_m, res_sim, notes = rerun.resim(run, args.set)
        except rerun.RerunError as e:
            raise ToolError(f"--resim: {e}") from None
        name = "resim " + (" ".join(args.set) if args.set else "(unchanged)")
        ref_m = run.run_metrics(runs[0]) if len(runs) > 1 else m
        print(format_table({f"recorded {label}": ref_m, name: sim_m}))
        for note in notes:
            print(f"note: {note}")
        if not args.set:
            bad = resim_mismatch(ref_m, sim_m)
            d_ref = reference_difference(run, runs[0] if runs else None, res_sim.signals)
            rec_s = runs[0]["t_end"] - runs[0]["t_start"] if runs else None
            sim_s = float(res_sim.signals["t"][-1]) if len(res_sim.signals["t"]) else 0.0
            if rec_s is not None and rec_s < sim_s - 0.5:
                bad.insert(0, f"the recorded run ended after {rec_s:.2f} s, the "
                           f"re-simulation ran {sim_s:.2f} s: the run was stopped (see its "
                           f"events), which a re-simulation does not reproduce")
            if not d_ref <= RESIM_REFERENCE_TOLERANCE_M:
                bad.insert(0, f"the re-simulated reference path differs from the recorded "
                           f"one by up to {d_ref:.3f} m (another trajectory or timing)")
            if bad:
                print("resim without --set does NOT reproduce the recorded run: "
                      + "; ".join(bad))
                code = max(code, 1)
            else:
                name = (runs[0]["trajectory"] if runs and runs[0]["trajectory"]
                        else run.section("sim").get("trajectory", ""))
                vs = ", ".join(f"{k} {100 * ref_m[k]:.2f} / {100 * sim_m[k]:.2f} cm"
                               for k in RESIM_TOLERANCE
                               if isinstance(ref_m.get(k), float | int)
                               and isinstance(sim_m.get(k), float | int))
                print(f"resim without --set reproduces the recorded {name} run: reference "
                      f"path within {d_ref:.3f} m; recorded / re-simulated {vs}")
        payload["resim"] = {"overrides": args.set, "metrics": sim_m, "notes": notes}
    if export is not None:
        files = export.close()
        payload["csv"] = {t: str(p) for t, p in files.items()}
        for topic, p in files.items():
            print(f"csv: {topic} -> {p} ({export.rows[topic]} rows)")
        missing = [t for t in export.topics if t not in files]
        if missing:
            print(f"csv: no messages on {', '.join(sorted(missing))} in the window")
        for topic, extra_f in export.extra_fields.items():
            print(f"csv: {topic}: fields not in its schema ignored: {', '.join(sorted(extra_f))}")
    if args.out:
        payload["figures"] = [str(p) for p in _figures(run, res, Path(args.out))]
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(_jsonable(payload), indent=2) + "\n")
        except OSError as e:
            raise ToolError(f"cannot write {args.json}: {e.strerror or e}") from None
    return code


def _load(args: argparse.Namespace, export: Any) -> LogRun:
    from tmrctl.host.log import load as logload

    if export is None:
        return logload.load(args.log, args.start, args.end)

    def on_start(t0_ns: int) -> None:  # CSV times count from the log's first message
        export.t0_ns = t0_ns

    return logload.load(args.log, args.start, args.end,
                        None if export.all else export.topics, export.write, on_start)


def _figures(run: LogRun, res: Any, out: Path) -> list[Path]:
    from tmrctl.host.analysis import log_figures as logfigures

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ToolError(f"cannot create {out}: {e.strerror or e}") from None
    paths: list[Path] = []
    if run.n_ticks:
        paths += logfigures.run_figures(run.label(), run.signals(), out, run.has_true_pose)
    else:
        print("figures: no ticks in the window, no tracking figures")
    tm = run.timing_summary()
    if tm is not None:
        paths.append(logfigures.lateness_histogram(run.timing, out / "lateness.png",
                                                   tm.get("overruns"), tm.get("ticks")))
    else:
        print("figures: no /timing in this log: loop lateness histogram skipped")
    if res is not None and len(res.t):
        label = "re-run " + " ".join(res.overrides) if res.overrides else "re-run"
        paths.append(logfigures.rerun_torques(res.t, res.recorded, res.recomputed, label,
                                              out / "rerun_torques.png"))
    for p in paths:
        print(f"figure: {p}")
    return paths


# re-simulation vs the recorded run: the plant and the sensor noise are models (a robot log
# ran on the real ground, a bench log with its own noise draw), so the tracking metrics
# must agree within this, not exactly
RESIM_TOLERANCE = {"e_max": (0.05, 1.0), "e_mean": (0.01, 0.5), "ss_rms": (0.01, 0.5)}
# the same path at the same run times; the recorded reference is held between outer ticks
# (20 ms at 50 Hz: 3 cm at the figure-8's 1.56 m/s), another trajectory differs by metres
RESIM_REFERENCE_TOLERANCE_M = 0.05


def reference_difference(run: LogRun, r: dict[str, Any] | None, sim_sig: dict[str, Any]
                         ) -> float:
    """Largest distance (m) between the recorded run's reference path and the
    re-simulation's, at the recorded run's times (from its start); inf without overlap."""
    import numpy as np

    sig = run.signals()
    sl = slice(r["i0"], r["i1"]) if r is not None else slice(None)
    t, xd, yd = sig["t"][sl], sig["x_d"][sl], sig["y_d"][sl]
    ok = np.isfinite(xd) & np.isfinite(yd)
    if not ok.any():
        return math.inf
    t, xd, yd = t[ok] - t[ok][0], xd[ok], yd[ok]
    ts = np.asarray(sim_sig["t"], dtype=float)
    keep = t <= ts[-1]
    if not keep.any():
        return math.inf
    xs = np.interp(t[keep], ts, np.asarray(sim_sig["x_d"], dtype=float))
    ys = np.interp(t[keep], ts, np.asarray(sim_sig["y_d"], dtype=float))
    return float(np.max(np.hypot(xs - xd[keep], ys - yd[keep])))


def resim_mismatch(recorded: dict[str, Any], sim: dict[str, Any]) -> list[str]:
    """Tracking metrics of a re-simulation that differ from the recorded run's by more
    than max(absolute, relative * recorded) of :data:`RESIM_TOLERANCE`; one line each."""
    bad = []
    for key, (absolute, relative) in RESIM_TOLERANCE.items():
        a, b = recorded.get(key), sim.get(key)
        if not isinstance(a, int | float) or not isinstance(b, int | float):
            continue
        tol = max(absolute, relative * abs(a))
        if not abs(a - b) <= tol:
            bad.append(f"{key} recorded {100 * a:.2f} cm, re-simulated {100 * b:.2f} cm "
                       f"(tolerance {100 * tol:.2f} cm)")
    if recorded.get("diverged") is False and sim.get("diverged") is True:
        bad.append("the re-simulation diverged")
    return bad


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items() if not str(k).startswith("_")}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item") and callable(v.item):  # numpy scalars
        return _jsonable(v.item())
    return v


# ------------------------------------------------------------------- formatting


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _kv(d: dict[str, Any], width: int = 88, indent: int = 12) -> list[str]:
    lines, cur = [], ""
    for k, v in d.items():
        item = f"{k}={_fmt(v)}"
        if cur and len(cur) + 1 + len(item) > width - indent:
            lines.append(cur)
            cur = item
        else:
            cur = f"{cur} {item}" if cur else item
    if cur:
        lines.append(cur)
    return lines


def format_run_line(k: int, r: dict[str, Any], m: dict[str, Any]) -> str:
    """One run of a log with several, on one line."""
    def cm(key: str) -> str:
        v = m.get(key)
        return "-" if v is None or v != v else f"{100 * v:.2f}"

    sat = m.get("sat_frac")
    return (f"  run {k:>3} {r['trajectory'] or '?':<10} t={r['t_start']:9.3f} .. "
            f"{r['t_end']:9.3f} s  ticks {r['ticks']:>6}  e_max {cm('e_max')} cm  e_mean "
            f"{cm('e_mean')} cm  ss_rms {cm('ss_rms')} cm  sat "
            f"{'-' if sat is None else f'{100 * sat:.2f}'} %"
            + ("  (began before the log)" if r["started_before"] else ""))


def format_summary(s: dict[str, Any]) -> str:
    """The replay summary as text."""
    out: list[str] = []

    def row(head: str, lines: list[str] | str) -> None:
        lines = [lines] if isinstance(lines, str) else lines or ["-"]
        out.append(f"{head:<11} {lines[0]}")
        out.extend(f"{'':<11} {ln}" for ln in lines[1:])

    size = s["bytes"] / 1e6
    nseg = len(s["segments"])
    row("log", f"{s['file']} ({size:.1f} MB, {nseg} file{'s' if nseg > 1 else ''}, schema "
        f"version {s['schema_version'] if s['schema_version'] is not None else 'not recorded'})")
    if s["truncated"]:
        row("damage", s["truncated"])
    w = s["window"]
    span = (f"{s['first_s']:.3f} .. {s['last_s']:.3f} s" if s["first_s"] is not None
            else "no messages")
    where = "" if w["from"] is None and w["to"] is None else \
        f" (window --from {w['from']} --to {w['to']})"
    row("time", f"{span}, {s['duration_s']:.3f} s{where}; log starts at log time "
        f"{s['log_start_s']:.6f} s")
    row("topics", [f"{t:<18} {v['schema']:<24} {v['count']:>8}"
                   + (f"  {v['rate_hz']:8.1f} Hz" if v["rate_hz"] else "")
                   for t, v in s["topics"].items()])
    for sec in ("robot", "controller"):
        if sec in s["config"]:
            row(sec, _kv(s["config"][sec]))
    others = [sec for sec in s["config"] if sec not in ("robot", "controller")]
    if others:
        row("config", f"also recorded: {', '.join(others)} (see --json)")
    if s["run"]:
        row("run", _kv({k: v for k, v in s["run"].items()}))
    tk = s["ticks"]
    if tk.get("count"):
        text = f"{tk['count']} ticks"
        if tk.get("rate_hz"):
            text += (f" at {tk['rate_hz']:.1f} Hz; {tk.get('time_gaps', 0)} time gaps "
                     f"({tk.get('missing_ticks', 0)} ticks missing, longest "
                     f"{tk.get('max_gap_s', 0) * 1e3:.1f} ms)")
        row("ticks", text)
    ch = s["supervisor_changes"]
    if ch:
        names = STATE_NAME
        first = ch[0]
        lines = [f"t={first['t']:9.3f} s  {names.get(first['to'], first['to'])} (first tick)"]
        lines += [f"t={c['t']:9.3f} s  {names.get(c['from'], c['from'])} -> "
                  f"{names.get(c['to'], c['to'])}" for c in ch[1:]]
        if len(ch) == 1:
            lines[0] = f"{names.get(first['to'], first['to'])} throughout"
            if s.get("simulated"):
                lines[0] = f"code {first['to']} throughout (the simulator runs no supervisor)"
        row("supervisor", lines)
    if s["events_total"]:
        level = {1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "FATAL"}
        lines = [f"t={e['t']:9.3f} s  {level.get(e['level'], e['level']):<5} {e['kind']}"
                 + (f" {e['from']} -> {e['to']}" if e.get("from") or e.get("to") else "")
                 + (f": {e['reason']}" if e.get("reason") else "") for e in s["events"][:40]]
        if s["events_total"] > 40:
            lines.append(f"... {s['events_total'] - 40} more (see --json or --csv /events)")
        row("events", lines)
        row("faults", f"{len(s['faults'])} at level ERROR or above" if s["faults"] else "none")
    else:
        row("events", "none recorded")
    corr = s.get("corrections") or {}
    if corr.get("changes") or corr.get("samples"):
        lines = [f"t={e['t']:9.3f} s  {e['kind']}: {e.get('reason', '')}"
                 for e in corr["changes"][:40]]
        if corr.get("samples"):
            amax = corr["age_max_s"]
            lines.append(f"{corr['samples']} status samples, correction age max "
                         + (f"{amax:.1f} s" if amax is not None else "- (none arrived)")
                         + f"; last: {corr['last']}")
        row("gnss", lines)
    tm = s["timing"]
    if tm is None:
        row("timing", "no /timing in this log")
    else:
        parts = [f"{tm['snapshots']} snapshots"]
        for key, name in (("late_p50_us", "lateness p50"), ("late_p99_us", "p99"),
                          ("late_max_us", "max")):
            if key in tm:
                parts.append(f"{name} median {tm[key]['median']:.0f} us / worst "
                             f"{tm[key]['max']:.0f} us")
        if "overruns" in tm:
            parts.append(f"{tm['overruns']} overruns" + (f" in {tm['ticks']} ticks"
                                                        if tm.get("ticks") else ""))
        for key, name in (("cost_own_p50_us", "tick own work p50"),
                          ("cost_wire_us", "PLC wire p50")):
            if key in tm:
                parts.append(f"{name} {tm[key]['median']:.0f} us (worst snapshot "
                             f"{tm[key]['max']:.0f} us)")
        row("timing", parts)
    if s["recorder"]:
        r = s["recorder"]
        row("recorder", f"received {r.get('received')}, dropped by sender "
            f"{r.get('sender_dropped')}, lost in transit {r.get('gaps')}, bad {r.get('bad')}")
    return "\n".join(out)


def format_rerun(res: Any) -> str:
    """The re-run comparison as text."""
    from tmrctl.host.analysis.rerun import TOLERANCE

    head = "re-run" + (f" with {' '.join(res.overrides)}" if res.overrides else "")
    lines = [f"{head}: {res.steps} control steps in {res.wall_s:.2f} s, {res.compared} "
             f"ticks compared"]
    lines.append(f"  |T_l recomputed - recorded| max {res.max_abs[0]:.3g} N m, "
                 f"RMS {res.rms[0]:.3g} N m")
    lines.append(f"  |T_r recomputed - recorded| max {res.max_abs[1]:.3g} N m, "
                 f"RMS {res.rms[1]:.3g} N m")
    if not res.overrides:
        if res.matches:
            lines.append(f"  MATCH: every recomputed command equals the recorded one to "
                         f"{TOLERANCE:g} N m")
        else:
            fm = res.first_mismatch
            lines.append(f"  MISMATCH (tolerance {TOLERANCE:g} N m)" + (
                f": first at t={fm['t']:.3f} s, recorded {fm['recorded']}, recomputed "
                f"{fm['recomputed']}" if fm else ""))
    else:
        lines.append("  open loop: the robot's response to the changed commands is not "
                     "re-simulated (use --resim)")
    lines += [f"  note: {n}" for n in res.notes]
    return "\n".join(lines)
