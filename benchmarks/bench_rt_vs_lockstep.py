"""Real time against lockstep, and the lockstep demo end to end (issue 14, item 4).

Prints, in one run:
- the demo lap on lawn (figure-8, SMC) in lockstep, once (it is deterministic), and in
  real time ``--runs`` times: torque_hp_rms of each, the ratio real time / lockstep
  (target <= 1.5) and its median, with the real-time lap's encoder anatomy from its log:
  the share of ticks that found no new encoder sample, or two (the card and the loop
  run on two clocks; docs/realtime.md);
- ``tmrctl demo --lockstep`` as an operator runs it, ``--runs`` times: wall time from the
  command to its last line (start-up, lap, evaluation, figures) against the lap's
  simulated time (target >= 5 x real time), beside the lockstep loop's own speed.

A real-time lap is about a minute; keep ``--runs`` small on a shared machine and say
that the figures were measured under load.

Usage: python benchmarks/bench_rt_vs_lockstep.py [--runs N] [--skip-e2e] [--skip-rt]
                                                  [--set KEY=VALUE]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tmrctl.firmware import config
from tmrctl.host.demo import run_demo
from tmrctl.host.log.mcap_log import iter_messages


def anatomy(out: Path, period: float) -> tuple[float, float]:
    """Shares of a run's ticks whose encoder sample was none new / two cycles or more."""
    files = sorted((out / "logs").glob("*.mcap"))
    steps = [m.get("theta_dt") for _t, _s, _n, m in iter_messages(files, topics=["/input"])]
    steps = [s for s in steps if isinstance(s, float)]
    if not steps:
        return float("nan"), float("nan")
    held = sum(1 for s in steps if s == 0.0)
    multi = sum(1 for s in steps if s > 1.5 * period)
    return held / len(steps), multi / len(steps)


def rt_vs_lockstep(tmp: Path, runs: int, sets: list[str]) -> None:
    cfg = config.load(overrides=sets)
    period = 1.0 / cfg.controller.inner_rate
    ls = run_demo(cfg, tmp / "lockstep", True, [], sets)
    print(f"lockstep lap: torque_hp_rms {ls['torque_hp_rms']:.4f} N m, ss_rms "
          f"{100 * ls['ss_rms']:.2f} cm", flush=True)
    ratios, clean = [], []
    for k in range(runs):
        m = run_demo(config.load(overrides=sets), tmp / f"rt{k}", False, [], sets)
        held, multi = anatomy(tmp / f"rt{k}", period)
        hp = m["torque_hp_rms"]
        ratio = hp / ls["torque_hp_rms"] if hp is not None else float("nan")
        ratios.append(ratio)
        if m["valid"] and not m["log_dropped"]:
            clean.append(ratio)
        print(f"real-time lap {k + 1}: torque_hp_rms {hp:.4f} N m = {ratio:.2f} x lockstep "
              f"(target <= 1.5); ss_rms {100 * m['ss_rms']:.2f} cm; ticks without a new "
              f"encoder sample {100 * held:.2f} %, with two {100 * multi:.2f} %; overruns "
              f"{100 * m['overrun_frac']:.2f} %; log dropped {m['log_dropped']}"
              + ("" if m["valid"] else f"; INVALID: {m['invalid_reason']}"), flush=True)
    # a lap whose bench lost real time, or whose log has gaps (the high-pass filter then
    # sees steps), measures the machine: the median of the others is the figure
    print(f"real time / lockstep torque_hp_rms: median {statistics.median(ratios):.2f} x "
          f"over all {runs} laps, "
          + (f"{statistics.median(clean):.2f} x over the {len(clean)} valid laps with "
             "complete logs" if clean else "no valid lap with a complete log")
          + " (target <= 1.5)", flush=True)


def cfg_rate(sets: list[str]) -> float:
    return float(config.load(overrides=sets).controller.inner_rate)


def e2e(tmp: Path, runs: int, sets: list[str]) -> None:
    walls, speeds, laps = [], [], []
    for k in range(runs):
        out = tmp / f"e2e{k}"
        cmd = [sys.executable, "-m", "tmrctl.host.cli", "demo", "--lockstep", "--out", str(out),
               *sum((["--set", s] for s in sets), [])]
        t0 = time.perf_counter()
        # its lines as they come: the figures are drawn between "lap: ..." and "wrote ..."
        with tempfile.TemporaryFile("w+") as err_file:
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_file, text=True)
            lines: list[tuple[float, str]] = []
            for line in p.stdout or ():
                lines.append((time.perf_counter(), line))
            p.wait(timeout=900)
            err_file.seek(0)
            err = err_file.read()
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            print(f"tmrctl demo --lockstep failed ({p.returncode}): {err[-500:]}")
            return
        stdout = "".join(ln for _t, ln in lines)
        m = json.loads((out / "metrics.json").read_text())
        speed = float(re.search(r"the loop ran ([\d.]+) x", stdout).group(1))
        run_wall = float(re.search(r"; ([\d.]+) s wall in all", stdout).group(1))
        t_lap = next(t for t, ln in lines if ln.startswith("lap: "))
        t_wrote = next(t for t, ln in lines if ln.startswith("wrote "))
        figures, exiting = t_wrote - t_lap, t0 + wall - t_wrote
        lap = m["sim_s"]
        loop = m["lap_ticks"] / cfg_rate(sets) / speed  # the running ticks' share
        walls.append(wall)
        speeds.append(speed)
        laps.append(lap)
        print(f"lockstep demo {k + 1}: lap {lap:.1f} s in {wall:.1f} s wall end to end "
              f"(start-up, lap, evaluation, figures) = {lap / wall:.2f} x real time "
              f"(target >= 5); the loop alone {speed:.1f} x; of the wall: the lap's ticks "
              f"{loop:.1f} s, the rest of the bench run, start-ups, shutdowns and the "
              f"evaluation {run_wall - loop:.1f} s, the command's imports and the figures "
              f"{wall - run_wall:.1f} s (imports and config "
              f"{wall - run_wall - figures - exiting:.2f} s, metrics.json and figures "
              f"{figures:.2f} s, exit {exiting:.2f} s)", flush=True)
    med = statistics.median(lap / w for lap, w in zip(laps, walls, strict=True))
    print(f"lockstep demo end to end: median {med:.2f} x real time over {runs} runs, loop "
          f"alone median {statistics.median(speeds):.1f} x", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--skip-rt", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the bench and the service (repeatable)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-rt-ls-"))
    if not a.skip_rt:
        rt_vs_lockstep(tmp, a.runs, a.set)
    if not a.skip_e2e:
        e2e(tmp, a.runs, a.set)


if __name__ == "__main__":
    main()
