"""Soak benchmark (issue 11): bench + service in real time for an hour, not in CI.

The HIL bench (`tmrctl hil`, real time) and the loop service (`tmrctl run`, with its
companion recorder and ``record.keep_mb`` retention) run for ``--minutes`` (default 60):
the first ``--idle-share`` of it disarmed, then driving figure-8 laps one after the other
(arm, start, wait for the lap to end, start again). Every ``--sample-s`` it samples:

- RSS (VmRSS) of the service, the recorder and the bench;
- the service's tick and overrun counters (`status`);
- the size of the log directory, against ``record.keep_mb``;
- the size of the bench's streamed truth on disk.

It prints the samples once a minute and, at the end:

- RSS of each process: first sample after the warm-up (``--warmup-s``), last, largest,
  and the spread (max - min) / min after the warm-up; target: flat within 10 %;
- overruns per 5-minute window (and per minute);
- the log size: largest seen against ``keep_mb``, the logging rate disarmed and driving
  (MB/min written, from the recorder's file sizes and the retention's deletions);
- the bench's own timing (its lateness meters and its verdict).

Usage: python benchmarks/bench_soak.py [--minutes 60] [--keep-mb 20] [--set KEY=VALUE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tmrctl.firmware.cli import ctl as ctl_client
from tmrctl.firmware.runtime.realtime import die_with_parent
from tmrctl.hil.bench import service_overrides

MIB = 1024 * 1024


def _tmrctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "tmrctl.host.cli", *args]


def rss_mb(pid: int | None) -> float:
    """VmRSS of ``pid`` in MiB (nan when it is gone)."""
    if pid is None:
        return float("nan")
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def dir_bytes(d: Path, seen: dict[str, int] | None = None) -> int:
    """Bytes of the logs in ``d`` now; ``seen`` keeps each file's largest size, so that
    sum(seen.values()) is what was written, retention's deletions included."""
    total = 0
    for p in d.glob("*.mcap"):
        try:
            size = p.stat().st_size
        except OSError:
            continue
        total += size
        if seen is not None:
            seen[p.name] = max(size, seen.get(p.name, 0))
    return total


def request(ctl: Path, cmd: str, **args: Any) -> dict[str, Any]:
    try:
        return ctl_client.request(str(ctl), cmd, timeout=2.0, **args)
    except (ctl_client.ControlConnectionError, ctl_client.ControlProtocolError) as e:
        return {"ok": False, "error": str(e)}


class Driver:
    """Arms and starts laps one after the other once driving begins. A latched FAULT or
    SAFE_STOP is reset as an operator would (once its cause is gone, the service decides)
    and counted with its reason, so one lost link does not end the soak's driving."""

    def __init__(self, ctl: Path, trajectory: str) -> None:
        self.ctl = ctl
        self.trajectory = trajectory
        self.laps = 0
        self.refusals: list[str] = []
        self.resets: list[str] = []
        self._next = 0.0
        self._approach = False  # the first lap: the bench placed the robot at the start

    def step(self, st: dict[str, Any]) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        state = st["supervisor"]["state"]
        if state in ("FAULT", "SAFE_STOP"):
            r = request(self.ctl, "reset")
            self._next = now + 1.0
            if r.get("ok"):
                self.resets.append(f"{state}: {st['supervisor'].get('reason')}")
        elif state == "DISARMED":
            r = request(self.ctl, "arm")
            self._next = now + 0.5
            if not r.get("ok"):
                self.refusals.append(f"arm: {r.get('error')}")
        elif state == "ARMED" and st["trajectory"] is None:
            # the lap ends slowly at its own start (soak_lap), so the next one starts where
            # the last stopped; a robot stopped elsewhere (a safety stop mid-lap) drives
            # back to the start first, as an operator would (start --approach)
            r = self._start(approach=self._approach)
            if not r.get("ok") and "still loading" in str(r.get("error")):
                self._next = now + 0.5
                return
            self._next = now + 1.0
            if r.get("ok"):
                self.laps += 1
                self._approach = False
            else:
                self.refusals.append(f"start{' --approach' if self._approach else ''}: "
                                     f"{r.get('error')}")
                self._approach = not self._approach  # the other way next time

    def _start(self, approach: bool) -> dict[str, Any]:
        """``start``, and for a file its outcome once loaded (the reply says only that
        the load began)."""
        r = request(self.ctl, "start", trajectory=self.trajectory, approach=approach)
        try:
            return ctl_client.wait_for_start(str(self.ctl), r, wait_s=30.0)
        except (ctl_client.ControlConnectionError, ctl_client.ControlProtocolError) as e:
            return {"ok": False, "error": str(e)}


def soak_lap(folder: Path, ramp_s: float = 3.0, slow: float = 0.1) -> Path:
    """The figure-8 lap (eq 65) as a CSV whose speed eases in from and out to ``slow`` of
    its own over ``ramp_s``: a lap that ends at the start, slowly, so that the next lap
    can start where this one stopped (the plain figure-8 ends at 1.6 m/s and its
    controlled stop coasts past the start, where no smooth approach turns it round)."""

    from tmrctl.firmware.control.reference import Figure8

    f8 = Figure8()
    dt = 0.05

    def rate(t: float, total: float) -> float:  # d tau / d t
        u = min(t, total - t, ramp_s) / ramp_s
        return slow + (1.0 - slow) * u * u * (3.0 - 2.0 * u)

    # the lap's own time grows until tau covers one figure-8
    total = f8.duration + ramp_s * (1.0 - slow)
    rows, t, tau = [], 0.0, 0.0
    while tau < f8.duration:
        x, y = f8.sample(tau)[:2]
        rows.append(f"{t:.3f},{x:.6f},{y:.6f}")
        tau += dt * rate(t, total)
        t += dt
    x, y = f8.sample(f8.duration)[:2]
    rows.append(f"{t:.3f},{x:.6f},{y:.6f}")
    path = folder / "soak_lap.csv"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text("t,x,y\n" + "\n".join(rows) + "\n")
    return path


def summarise(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    after = [s for s in samples if s["t"] >= warmup_s] or samples
    for who in ("service", "recorder", "bench"):
        vals = [s[who] for s in after if s[who] == s[who]]
        if not vals:
            continue
        lo, hi = min(vals), max(vals)
        out[who] = {"first": vals[0], "last": vals[-1], "max": hi, "min": lo,
                    "spread": (hi - lo) / lo if lo > 0 else float("nan"),
                    "growth_mb_per_min": (vals[-1] - vals[0]) / max(
                        1e-9, (after[-1]["t"] - after[0]["t"]) / 60.0)}
    return out


def windows(samples: list[dict[str, Any]], width_s: float) -> list[dict[str, Any]]:
    """Ticks and overruns in each window of ``width_s`` (from the service's counters)."""
    rows, start = [], samples[0]
    for s in samples[1:]:
        if s["t"] - start["t"] >= width_s - 1e-6 or s is samples[-1]:
            ticks = s["ticks"] - start["ticks"]
            over = s["overruns"] - start["overruns"]
            phase = start["phase"] if start["phase"] == s["phase"] else "idle -> laps"
            rows.append({"from_s": start["t"], "to_s": s["t"], "ticks": ticks,
                         "overruns": over, "share": over / ticks if ticks else 0.0,
                         "phase": phase})
            start = s
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--idle-share", type=float, default=0.5,
                    help="share of the run spent disarmed before the laps (default 0.5)")
    ap.add_argument("--keep-mb", type=float, default=20.0, help="record.keep_mb")
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--warmup-s", type=float, default=60.0,
                    help="RSS flatness is judged after this (imports, buffers, first laps)")
    ap.add_argument("--trajectory", default="soak_lap",
                    help="soak_lap (the figure-8 easing in and out at its start, default), "
                    "or a trajectory name or a CSV for `start`")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", metavar="DIR", help="keep the run here (default: a temp dir)")
    ap.add_argument("--json", metavar="FILE", help="write the samples and results here")
    a = ap.parse_args()
    if not (a.minutes > 0 and 0 <= a.idle_share <= 1 and a.sample_s > 0):
        print("bench_soak: --minutes and --sample-s must be > 0, --idle-share in [0, 1]",
              file=sys.stderr)
        return 2
    run_s = 60.0 * a.minutes
    idle_s = a.idle_share * run_s
    tmp = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-soak-"))
    work, logs = tmp / "hil", tmp / "logs"
    for d in (work, logs):
        d.mkdir(parents=True, exist_ok=True)
    sets = [*a.set]
    bench = subprocess.Popen(
        _tmrctl("hil", "--workdir", str(work), "--truth", str(work / "truth.npz"),
                "--duration", str(run_s + 120.0), *sum((["--set", s] for s in sets), [])),
        stdout=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=die_with_parent())
    svc = None
    samples: list[dict[str, Any]] = []
    trajectory = a.trajectory
    if trajectory == "soak_lap":
        trajectory = str(soak_lap(tmp / "trajectories"))
        sets.append(f'service.trajectory_dir="{tmp / "trajectories"}"')
    driver = Driver(work / "ctl.sock", trajectory)
    seen: dict[str, int] = {}
    bench_end: dict[str, Any] = {}
    try:
        ep = json.loads(bench.stdout.readline())["endpoints"]
        svc_sets = [*sets, *service_overrides(ep),
                    f'service.control_socket="{work / "ctl.sock"}"',
                    f'service.telemetry_socket="{work / "tel.sock"}"',
                    f'service.log_dir="{logs}"', f'service.summary_file="{tmp / "summary.json"}"',
                    "service.status_period=1.0", f"record.keep_mb={a.keep_mb}",
                    "safety.encoder_stale_ticks=10", "service.log_level=warning"]
        svc = subprocess.Popen(_tmrctl("run", "--config", os.devnull,
                                       *sum((["--set", s] for s in svc_sets), [])),
                               stderr=open(tmp / "service_stderr.log", "w"),  # noqa: SIM115
                               start_new_session=True, preexec_fn=die_with_parent())
        t0 = time.monotonic()
        next_sample = 0.0
        next_print = 60.0
        rec_pid = None
        print(f"soak: {a.minutes:g} min ({idle_s / 60:.1f} disarmed, then laps), "
              f"record.keep_mb {a.keep_mb:g}, in {tmp}", flush=True)
        print(f"{'t min':>6} {'phase':>8} {'svc MB':>7} {'rec MB':>7} {'bench MB':>8} "
              f"{'ticks':>9} {'overruns':>8} {'log MB':>7} {'truth MB':>8} {'laps':>5}",
              flush=True)
        while True:
            t = time.monotonic() - t0
            if t >= run_s or svc.poll() is not None or bench.poll() is not None:
                break
            st = request(work / "ctl.sock", "status").get("status")
            phase = "idle" if t < idle_s else "laps"
            if st is not None and phase == "laps":
                driver.step(st)
            if t >= next_sample and st is not None:
                next_sample += a.sample_s
                if rec_pid is None or rss_mb(rec_pid) != rss_mb(rec_pid):
                    kids = children(svc.pid)
                    rec_pid = kids[0] if kids else None
                part = work / "truth.npz.part"
                s = {"t": t, "phase": phase, "service": rss_mb(svc.pid),
                     "recorder": rss_mb(rec_pid), "bench": rss_mb(bench.pid),
                     "ticks": st["timing"]["ticks"], "overruns": st["timing"]["overruns"],
                     "log_bytes": dir_bytes(logs, seen),
                     "written_bytes": sum(seen.values()),
                     "truth_bytes": part.stat().st_size if part.exists() else 0,
                     "laps": driver.laps, "state": st["supervisor"]["state"],
                     "recording": st.get("recorder", {}).get("recording")}
                samples.append(s)
                if t >= next_print or len(samples) == 1:
                    if t >= next_print:
                        next_print += 60.0
                    print(f"{t / 60:6.1f} {phase:>8} {s['service']:7.1f} {s['recorder']:7.1f} "
                          f"{s['bench']:8.1f} {s['ticks']:9d} {s['overruns']:8d} "
                          f"{s['log_bytes'] / MIB:7.1f} {s['truth_bytes'] / MIB:8.1f} "
                          f"{driver.laps:5d}", flush=True)
            time.sleep(0.2)
    finally:
        if svc is not None and svc.poll() is None:
            svc.send_signal(signal.SIGTERM)
            try:
                svc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(svc.pid, signal.SIGKILL)
        if bench.poll() is None:
            bench.send_signal(signal.SIGTERM)
        try:
            rest, _ = bench.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(bench.pid, signal.SIGKILL)
            rest, _ = bench.communicate()
        for line in reversed((rest or "").splitlines()):
            try:
                bench_end = json.loads(line)
                break
            except ValueError:
                continue
    if len(samples) < 2:
        print("bench_soak: too few samples (the service or the bench stopped early); see "
              f"{tmp / 'service_stderr.log'}", file=sys.stderr)
        return 1
    report(a, samples, bench_end, driver, tmp, idle_s)
    if not a.out:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _rate_mb_per_min(samples: list[dict[str, Any]], phase: str) -> float:
    """Logging rate in a phase (MiB a minute written, retention's deletions included)."""
    ph = [s for s in samples if s["phase"] == phase]
    if len(ph) < 2 or ph[-1]["t"] <= ph[0]["t"]:
        return float("nan")
    return (ph[-1]["written_bytes"] - ph[0]["written_bytes"]) / MIB / (
        (ph[-1]["t"] - ph[0]["t"]) / 60.0)


def report(a: argparse.Namespace, samples: list[dict[str, Any]], bench_end: dict[str, Any],
           driver: Driver, tmp: Path, idle_s: float) -> None:
    rss = summarise(samples, min(a.warmup_s, samples[-1]["t"] / 2))
    print("\nRSS after the warm-up (MiB): first, last, max; spread (max-min)/min "
          "[target <= 10 %]; growth")
    for who, r in rss.items():
        print(f"  {who:9s} {r['first']:7.1f} {r['last']:7.1f} {r['max']:7.1f}  "
              f"spread {100 * r['spread']:5.1f} % {'ok' if r['spread'] <= 0.10 else 'OVER'}; "
              f"{r['growth_mb_per_min']:+.2f} MB/min")
    width = 300.0 if samples[-1]["t"] >= 300.0 else samples[-1]["t"] / 2
    print(f"\noverruns per {width / 60:.1f}-minute window:")
    for w in windows(samples, width):
        print(f"  {w['from_s'] / 60:5.1f}-{w['to_s'] / 60:5.1f} min ({w['phase']}): "
              f"{w['overruns']} of {w['ticks']} ticks = {100 * w['share']:.2f} %")
    print("overruns per minute: " + ", ".join(
        f"{100 * w['share']:.2f} %" for w in windows(samples, 60.0)))
    keep = a.keep_mb * MIB
    largest = max(s["log_bytes"] for s in samples)
    print(f"\nlog: largest {largest / MIB:.1f} MiB against record.keep_mb {a.keep_mb:g} "
          f"({100 * largest / keep:.0f} %); last {samples[-1]['log_bytes'] / MIB:.1f} MiB; "
          f"written {samples[-1]['written_bytes'] / MIB:.1f} MiB in all; rate disarmed "
          f"{_rate_mb_per_min(samples, 'idle'):.2f} MiB/min, driving "
          f"{_rate_mb_per_min(samples, 'laps'):.2f} MiB/min")
    try:
        summ = json.loads((tmp / "summary.json").read_text())
        print(f"recorder: {summ.get('recorder')}")
    except (OSError, ValueError):
        pass
    print(f"truth on disk: {samples[-1]['truth_bytes'] / MIB:.1f} MiB at the end "
          f"(streamed; the bench's RSS above)")
    print(f"laps started: {driver.laps}; refusals: {len(driver.refusals)}"
          + (f" (first: {driver.refusals[0]})" if driver.refusals else ""))
    print(f"faults reset by the operator: {len(driver.resets)}"
          + (f" (first: {driver.resets[0]})" if driver.resets else ""))
    bt = bench_end.get("bench_timing")
    if bt:
        print(f"bench timing: valid {bt['valid']} {bt['reason']}; plant {bt['plant']}; "
              f"can {bt['can']}; nmea {bt['nmea']}")
    if a.json:
        Path(a.json).write_text(json.dumps({"samples": samples, "rss": rss,
                                            "bench_end": bench_end}, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
