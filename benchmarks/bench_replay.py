"""`tmrctl replay` on a long log: summary + metrics time, memory against the window,
re-run time, each against a baseline measured in the same invocation.

Generates (with `tmrctl sim`, RTK sensing, SMC, on a circle path given as a CSV so that
the reference does not stop after one lap) a LONG log (default 10 min at 500 Hz: 300k
ticks, 720k messages) and a SHORT one (default 2 min), then measures, each in a fresh
process (wall time and peak RSS from wait4):

- baseline: iterating every message of the long log with the mcap library's own reader
  (NonSeekingReader, no JSON decoding), and the project's mcaplog.iter_messages over
  /tick (JSON decoded);
- replay: `tmrctl replay LOG --quiet --json` (summary + Table-3 metrics), on the long
  log, the short log, and a window of the short log's length cut from the long log;
- re-run: `tmrctl replay LOG --rerun --quiet --json` on the long log (must MATCH).

Targets (issue 5): replay summary + metrics <= 10 s; memory bounded by the window (the
long log's window costs what the short log costs); re-run <= 60 s.

    python benchmarks/bench_replay.py                 # 10 min vs 2 min
    python benchmarks/bench_replay.py --minutes 3 --short-minutes 1 --keep /tmp/bench
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable


def timed(args: list[str]) -> tuple[float, float, str]:
    """Run a process; returns (wall s, peak RSS MiB, stdout)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = b"", b""
    # read before waiting so that a chatty child cannot block on a full pipe
    out = p.stdout.read()
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(args)} failed ({p.returncode}):\n{err.decode()}")
    return wall, ru.ru_maxrss / 1024.0, out.decode()


def circle_csv(path: Path, seconds: float, radius: float = 2.0, speed: float = 1.0) -> None:
    with open(path, "w") as f:
        f.write("t,x,y\n")
        for i in range(int(seconds / 0.05) + 1):
            t = 0.05 * i
            th = speed / radius * t
            f.write(f"{t:.3f},{radius * math.sin(th):.6f},{radius * (1 - math.cos(th)):.6f}\n")


def make_log(out: Path, csv: Path, seconds: float) -> tuple[Path, float]:
    t0 = time.perf_counter()
    subprocess.run([PY, "-m", "tmrctl.host.cli", "sim", "--trajectory", str(csv),
                    "--duration", str(seconds), "--sensing", "rtk", "--no-figures",
                    "--out", str(out)], check=True, stdout=subprocess.DEVNULL)
    return out / "run.mcap", time.perf_counter() - t0


RAW_ITER = """
import sys, time
from mcap.reader import NonSeekingReader
t0 = time.perf_counter()
with open(sys.argv[1], "rb") as f:
    n = sum(1 for _ in NonSeekingReader(f).iter_messages(log_time_order=False))
print(n, time.perf_counter() - t0)
"""

PROJECT_ITER = """
import sys, time
from tmrctl.host.log.mcap_log import iter_messages
t0 = time.perf_counter()
n = sum(1 for _ in iter_messages(sys.argv[1], topics=["/tick"]))
print(n, time.perf_counter() - t0)
"""

IMPORTS = ("import tmrctl.host.analysis.replay, tmrctl.host.log.load, "
           "tmrctl.host.analysis.rerun, numpy, matplotlib")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="long log (default 10)")
    ap.add_argument("--short-minutes", type=float, default=2.0, help="short log (default 2)")
    ap.add_argument("--keep", metavar="DIR", help="keep the logs here (default: a temp dir)")
    a = ap.parse_args()
    long_s, short_s = 60.0 * a.minutes, 60.0 * a.short_minutes
    tmp = tempfile.TemporaryDirectory() if a.keep is None else None
    root = Path(a.keep or tmp.name)
    root.mkdir(parents=True, exist_ok=True)
    csv = root / "circle.csv"
    circle_csv(csv, long_s + 10.0)
    long_log, gen_long = make_log(root / "long", csv, long_s)
    short_log, gen_short = make_log(root / "short", csv, short_s)
    size = long_log.stat().st_size / 1e6
    print(f"logs: {long_log} ({a.minutes:g} min, {size:.0f} MB, written in {gen_long:.0f} s), "
          f"{short_log} ({a.short_minutes:g} min, {gen_short:.0f} s)")

    from tmrctl.host.log.scan import JSON_DECODER

    w_raw, rss_raw, out = timed([PY, "-c", RAW_ITER, str(long_log)])
    n_raw, t_raw = out.split()
    w_proj, _, out = timed([PY, "-c", PROJECT_ITER, str(long_log)])
    n_tick, t_proj = out.split()
    w_imp, rss_imp, _ = timed([PY, "-c", IMPORTS])

    def replay(log: Path, *extra: str) -> tuple[float, float, dict]:
        js = root / "r.json"
        wall, rss, _ = timed([PY, "-m", "tmrctl.host.cli", "replay", str(log), "--quiet",
                              "--json", str(js), *extra])
        return wall, rss, json.loads(js.read_text())

    w_long, rss_long, js_long = replay(long_log)
    w_short, rss_short, js_short = replay(short_log)
    mid = 0.5 * (long_s - short_s)
    w_win, rss_win, js_win = replay(long_log, "--from", f"{mid:g}", "--to", f"{mid + short_s:g}")
    w_rerun, rss_rerun, js_rerun = replay(long_log, "--rerun")
    rr = js_rerun["rerun"]

    t_raw, t_proj = float(t_raw), float(t_proj)
    print(f"\nJSON decoder: {JSON_DECODER}; every time is a whole process (start-up, imports "
          f"{w_imp:.2f} s, included)\n")
    rows = [
        ("baseline: mcap library reader, all messages, no JSON", f"{int(n_raw)} msgs",
         w_raw, t_raw, rss_raw, None),
        ("baseline: mcaplog.iter_messages /tick (JSON)", f"{int(n_tick)} ticks", w_proj, t_proj,
         None, None),
        ("python + imports only", "", w_imp, None, rss_imp, None),
        (f"replay summary+metrics, {a.minutes:g}-min log", f"{js_long['metrics']['ticks']} ticks",
         w_long, None, rss_long, 10.0),
        (f"replay summary+metrics, {a.short_minutes:g}-min log",
         f"{js_short['metrics']['ticks']} ticks", w_short, None, rss_short, None),
        (f"replay {a.minutes:g}-min log, --from {mid:g} --to {mid + short_s:g}",
         f"{js_win['metrics']['ticks']} ticks", w_win, None, rss_win, None),
        (f"replay --rerun, {a.minutes:g}-min log (summary + re-run)", f"{rr['steps']} steps",
         w_rerun, rr["wall_s"], rss_rerun, 60.0),
    ]
    print(f"{'case':<58} {'size':>14} {'wall s':>7} {'inner s':>8} {'RSS MiB':>8} "
          f"{'x raw':>6} {'target':>7}")
    for name, what, wall, inner, rss, target in rows:
        print(f"{name:<58} {what:>14} {wall:7.2f} "
              f"{'' if inner is None else f'{inner:8.2f}':>8} "
              f"{'' if rss is None else f'{rss:8.0f}':>8} {wall / t_raw:6.2f} "
              f"{'' if target is None else f'<= {target:g}':>7}")
    print()
    ok_time = w_long <= 10.0
    ok_rerun = w_rerun <= 60.0 and rr["matches"]
    grow_log = rss_long - rss_short
    grow_win = rss_win - rss_short
    print(f"summary+metrics: {w_long:.2f} s for {a.minutes:g} min (target 10 s): "
          f"{'OK' if ok_time else 'MISSED'}; {w_long / t_raw:.2f} x the raw mcap iteration")
    print(f"memory: window of {a.short_minutes:g} min on the {a.minutes:g}-min log "
          f"{rss_win:.0f} MiB vs the {a.short_minutes:g}-min log {rss_short:.0f} MiB "
          f"({grow_win:+.0f} MiB); the whole {a.minutes:g}-min log (window = log) "
          f"{rss_long:.0f} MiB ({grow_log:+.0f} MiB); imports alone {rss_imp:.0f} MiB")
    print(f"re-run: {w_rerun:.2f} s in all, {rr['wall_s']:.2f} s stepping {rr['steps']} inputs "
          f"(target 60 s), max |dT| {max(rr['max_abs_T_l'], rr['max_abs_T_r']):.3g} N m, "
          f"{'MATCH' if rr['matches'] else 'MISMATCH'}: {'OK' if ok_rerun else 'MISSED'}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if ok_time and ok_rerun else 1


if __name__ == "__main__":
    raise SystemExit(main())
