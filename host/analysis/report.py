"""``tmrctl report RUN ...``: several runs side by side, like the paper's Table 3.

    tmrctl report runs/smc.mcap runs/pid.mcap [--names SMC,PID] [--md FILE] [--html FILE]
    tmrctl report runs/sim-compare/                 # a `tmrctl sim --compare` directory
    tmrctl report a/metrics.json b/run.mcap --from 5 --to 30 --json FILE

A RUN is an MCAP log (its metrics are computed from its ticks by the simulator's own
code), a ``metrics.json`` written by ``tmrctl sim`` (one run, or several by name from
``--compare``), or a directory holding either (its logs are preferred: they also give
figures). Prints the Markdown table; ``--html`` writes one self-contained page with the
table, the config keys that differ between the runs, and the figures overlaid.

Exit codes: 0 done; 2 bad usage or a RUN that cannot be read (the message names it).
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.args import finite
from tmrctl.host.toolrun import ToolError, run_tool

PROG = "tmrctl report"


@dataclass
class Run:
    """One column of the report."""

    name: str
    source: Path
    metrics: dict[str, Any]
    signals: dict[str, np.ndarray] | None = None
    true_pose: bool = False
    config: dict[str, dict[str, Any]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def build_parser() -> argparse.ArgumentParser:
    """The ``tmrctl report`` argument parser."""
    p = cliargs.ArgumentParser(prog=PROG, description="Compare runs (MCAP logs or "
                                "metrics.json files) side by side, as in the paper's Table 3.")
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="an MCAP log, a metrics.json, or a directory holding them")
    p.add_argument("--names", metavar="A,B,...", help="column names, one per run")
    p.add_argument("--from", dest="start", type=finite, metavar="S",
                   help="window start for logs, s from each log's first message")
    p.add_argument("--to", dest="end", type=finite, metavar="S", help="window end for logs")
    p.add_argument("--md", metavar="FILE", help="also write the Markdown table here")
    p.add_argument("--html", metavar="FILE", help="write one HTML page with table and figures")
    p.add_argument("--json", metavar="FILE", help="write the metrics by run as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tmrctl report``; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    return run_tool(PROG, _report, args)


def _report(args: argparse.Namespace) -> int:
    from tmrctl.host.analysis.table import format_markdown

    runs: list[Run] = []
    for spec in args.runs:
        runs += collect(Path(spec), args.start, args.end)
    if args.names:
        names = [n.strip() for n in args.names.split(",")]
        if len(names) != len(runs):
            raise ToolError(f"--names gives {len(names)} names for {len(runs)} runs "
                        f"({', '.join(r.name for r in runs)})")
        for r, n in zip(runs, names, strict=True):
            r.name = n
    _unique_names(runs)
    table = {r.name: r.metrics for r in runs}
    md = format_markdown(table)
    print(md)
    for r in runs:
        for note in r.notes:
            print(f"note: {r.name}: {note}")
    diffs = config_differences(runs)
    if diffs:
        print("\nconfig differences:")
        for key, vals in diffs.items():
            print(f"  {key}: " + ", ".join(f"{n}={_short(v)}" for n, v in vals.items()))
    if args.md:
        _write(args.md, md + "\n")
    if args.json:
        _write(args.json, json.dumps({r.name: {"source": str(r.source), **_clean(r.metrics)}
                                      for r in runs}, indent=2) + "\n")
    if args.html:
        _write(args.html, html_page(runs, md, diffs))
        print(f"wrote {args.html}")
    return 0


def _write(path: str, text: str) -> None:
    try:
        Path(path).write_text(text)
    except OSError as e:
        raise ToolError(f"cannot write {path}: {e.strerror or e}") from None


def collect(path: Path, start: float | None = None, end: float | None = None) -> list[Run]:
    """The runs one RUN argument names. Raises LogError / ToolError naming the problem."""
    if not path.exists():
        raise ToolError(f"{path}: no such file or directory")
    if path.is_dir():
        logs = sorted(p for p in path.glob("*.mcap") if not re.search(r"_\d{3,}\.mcap$", p.name))
        if logs:
            return [from_log(p, start, end) for p in logs]
        if (path / "metrics.json").exists():
            return from_metrics(path / "metrics.json")
        raise ToolError(f"{path}: holds neither *.mcap logs nor a metrics.json")
    if path.suffix == ".json":
        return from_metrics(path)
    return [from_log(path, start, end)]


def from_log(path: Path, start: float | None, end: float | None) -> Run:
    """A run from an MCAP log: metrics from its ticks (the simulator's code)."""
    from tmrctl.host.log import load as logload

    log = logload.load(path, start, end)
    notes = list(log.notes) + list(log.truncated)
    if log.n_ticks == 0:
        raise ToolError(f"{path}: no ticks in the window: nothing to compare")
    return Run(name=log.label(), source=path, metrics=log.metrics(), signals=log.signals(),
               true_pose=log.has_true_pose, config=log.config_base(), notes=notes)


def from_metrics(path: Path) -> list[Run]:
    """Runs from a metrics.json of tmrctl sim (one run, or {name: metrics} of --compare)."""
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise ToolError(f"{path}: cannot read: {e.strerror or e}") from None
    except ValueError as e:
        raise ToolError(f"{path}: not valid JSON: {e}") from None
    except RecursionError:
        raise ToolError(f"{path}: not valid JSON: nested too deeply") from None
    if not isinstance(data, dict):
        raise ToolError(f"{path}: expected a JSON object of metrics")
    if "e_max" in data:
        name = str(data.get("controller", path.parent.name or path.stem)).upper()
        notes = []
        if data.get("valid") is False:  # a demo run that measured the bench, not the robot
            name += " (INVALID)"
            notes.append(f"RUN INVALID, not the controller's result: {data.get('invalid_reason')}")
        runs = [Run(name=name, source=path, metrics=data, notes=notes)]
    else:
        runs = [Run(name=str(k), source=path, metrics=v) for k, v in data.items()
                if isinstance(v, dict) and "e_max" in v]
    if not runs:
        raise ToolError(f"{path}: no metrics in it (expected the metrics.json of tmrctl sim)")
    for r in runs:
        _check_metrics(path, r.metrics)
    return runs


def _check_metrics(path: Path, m: dict[str, Any]) -> None:
    """Every metric the table shows is a number, true/false or null (JSON from a file)."""
    from tmrctl.host.analysis.table import ROWS

    for key, *_ in ROWS:
        v = m.get(key)
        if v is not None and not isinstance(v, int | float):
            raise ToolError(f"{path}: metric {key} is {type(v).__name__} {str(v)[:40]!r}; "
                            "expected a number")


def _unique_names(runs: list[Run]) -> None:
    seen: dict[str, int] = {}
    for r in runs:
        seen[r.name] = seen.get(r.name, 0) + 1
    for r in runs:
        if seen[r.name] > 1:
            r.name = f"{r.name} ({r.source.parent.name}/{r.source.stem})"


def config_differences(runs: list[Run]) -> dict[str, dict[str, Any]]:
    """Config keys (section.key) whose recorded value differs between the runs."""
    with_cfg = [r for r in runs if r.config]
    if len(with_cfg) < 2:
        return {}
    keys = sorted({f"{s}.{k}" for r in with_cfg for s, body in r.config.items() for k in body})
    out: dict[str, dict[str, Any]] = {}
    for key in keys:
        s, k = key.split(".", 1)
        vals = {r.name: r.config.get(s, {}).get(k) for r in with_cfg}
        if len({json.dumps(v, sort_keys=True) for v in vals.values()}) > 1:
            out[key] = vals
    return out


def _short(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, float) and v != v:
        return None
    return v


# ------------------------------------------------------------------------ HTML


def _md_table_to_html(md: str) -> str:
    rows = [ln.strip().strip("|").split("|") for ln in md.splitlines() if ln.strip()]
    head, body = rows[0], rows[2:]
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(c.strip())}</th>" for c in head)
           + "</tr>"]
    for r in body:
        cells = [f"<td>{html.escape(r[0].strip())}</td>"]
        cells += [f"<td class='n'>{html.escape(c.strip())}</td>" for c in r[1:]]
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def html_page(runs: list[Run], md: str, diffs: dict[str, dict[str, Any]]) -> str:
    """One self-contained HTML page: the table, config differences, sources, figures."""
    from tmrctl.host.analysis import log_figures as logfigures

    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>tmrctl report</title>",
             "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;"
             "padding:3px 8px}td.n{text-align:right;font-family:monospace}"
             "img{max-width:100%;display:block;margin:1em 0}</style></head><body>",
             "<h1>tmrctl report: " + html.escape(", ".join(r.name for r in runs)) + "</h1>",
             _md_table_to_html(md)]
    parts.append("<h2>Runs</h2><ul>")
    for r in runs:
        pose = ("" if r.signals is None else " (tracking error from the "
                + ("true pose" if r.true_pose else "pose estimate: no true pose in the log")
                + ")")
        parts.append(f"<li><b>{html.escape(r.name)}</b>: {html.escape(str(r.source))}"
                     f"{html.escape(pose)}"
                     + "".join(f"<br><i>{html.escape(n)}</i>" for n in r.notes) + "</li>")
    parts.append("</ul>")
    if diffs:
        parts.append("<h2>Config differences</h2><table><tr><th>key</th>"
                     + "".join(f"<th>{html.escape(n)}</th>" for n in next(iter(diffs.values())))
                     + "</tr>")
        for key, vals in diffs.items():
            parts.append(f"<tr><td>{html.escape(key)}</td>" + "".join(
                f"<td class='n'>{html.escape(_short(v))}</td>" for v in vals.values()) + "</tr>")
        parts.append("</table>")
    with_sig = {r.name: logfigures.decimate(r.signals) for r in runs if r.signals is not None}
    if with_sig:
        from tmrctl.host.analysis import figures

        parts.append("<h2>Figures</h2>")
        with tempfile.TemporaryDirectory() as tmp:
            for png in figures.all_figures(with_sig, Path(tmp)):
                data = base64.b64encode(png.read_bytes()).decode()
                parts.append(f"<img alt='{png.stem}' src='data:image/png;base64,{data}'>")
    else:
        parts.append("<p>No figures: the runs are metrics files without signals.</p>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
