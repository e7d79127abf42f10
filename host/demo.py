"""`tmrctl demo`: the main job on the built-in simulated robot.

Starts the HIL bench (`tmrctl hil`) and the unchanged loop service (`tmrctl run`) as two
processes speaking the real protocols on loopback, runs one lap (figure-8 on lawn by
default), stops both cleanly and reports: the Table-3-style metrics (against the bench's
true plant state), the loop's timing, the supervisor's faults and stops, and where the
MCAP log and the figures are.

A run is only reported as the controller's result when it is valid: the bench kept real
time (its own lateness within ``sim.bench_max_late`` / ``sim.bench_late_share``) and the
recorder logged the whole run. Otherwise metrics.json says ``"valid": false`` with the
reason ("bench lost real time: ...", "recorder stopped: ...") and the findings, and the
demo prints them in place of the table. A run that left nothing to evaluate (no service
summary, no truth: a full disk) gives its findings and exit code 1, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tmrctl.firmware import config
from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.config import Config
from tmrctl.firmware.runtime.realtime import die_with_parent
from tmrctl.hil.bench_api import (
    FAULTS,
    NTRIP_FAULTS,
    BenchError,
    Fault,
    check_faults,
    service_overrides,
)

if TYPE_CHECKING:
    import numpy as np

# numpy (the trajectory, the scenario), the log reader and the metrics are imported where
# they are used: the bench and the service start importing as soon as the config is
# read, and those imports follow while they do (or during the lap, with the figures':
# _Prewarm)

FAULT_STATES = ("DEGRADED", "SAFE_STOP", "CONTROLLED_STOP", "FAULT")
NORMAL_ENDS = ("shutdown", "trajectory done", "stop requested by operator")


class DemoFindings(RuntimeError):
    """The run cannot be evaluated; ``findings`` says why, one line each."""

    def __init__(self, findings: list[str]) -> None:
        self.findings = findings
        super().__init__("; ".join(findings))


def _read_json(path: Path, what: str) -> tuple[dict[str, Any] | None, str]:
    """A JSON object file, or (None, why not in one line)."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None, f"{what} {path} was not written"
    except OSError as e:
        return None, f"{what} {path}: {e.strerror or e}"
    except ValueError:
        return None, f"{what} {path} is empty or cut short (a full disk?)"
    if not isinstance(data, dict):
        return None, f"{what} {path} is not a JSON object"
    return data, ""


def _tmrctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "tmrctl.host.cli", *args]


def _autostart_sets(trajectory: str) -> list[str]:
    """The service starts ``trajectory`` by itself; a file is loaded only from under
    ``service.trajectory_dir``, so that is set to the file's directory."""
    if trajectory in ("figure8", "circle", "line", "arm"):  # "arm": arm only
        return [f'service.autostart="{trajectory}"']
    path = os.path.abspath(trajectory)
    return [f'service.autostart="{path}"',
            f'service.trajectory_dir="{os.path.dirname(path)}"']


def run_demo(cfg: Config, out: Path, lockstep: bool, faults: list[str],
             sets: list[str], quiet: bool = False) -> dict[str, Any]:
    """Run bench + service; returns the metrics (raises BenchError on a failed start)."""
    out = out.resolve()
    work = out / "hil"
    logs = out / "logs"
    for d in (work, logs):
        d.mkdir(parents=True, exist_ok=True)
    for old in logs.glob("*.mcap"):
        old.unlink()
    from tmrctl.firmware.control import reference

    tr = cfg.trajectory
    try:
        # the service's run: its soft start (trajectory.ramp_s) included
        path = reference.soft_start(reference.make(cfg.sim.trajectory, tr.speed,
                                                   tr.circle_radius, tr.line_length),
                                    tr.ramp_s)
        lap = reference.run_length(path, cfg.sim.duration)
    except reference.TrajectoryError as e:
        raise BenchError(str(e)) from None
    bench_s = lap + 3.0 if lockstep else lap + 60.0  # real time: stopped by us before
    ntrip = cfg.sim.gnss_corrections == "ntrip" or any(
        f.split("@")[0] in NTRIP_FAULTS for f in faults)
    if ntrip:  # the service's autostart waits for RTK fixed (the receiver converging)
        bench_s += cfg.sim.rtk_converge + 2.0
    truth = work / "truth.npz"
    summary = work / "service_summary.json"
    truth.unlink(missing_ok=True)
    truth.with_name(truth.name + ".part").unlink(missing_ok=True)
    summary.unlink(missing_ok=True)
    (work / "cfg.json").write_text(json.dumps(config.as_dict(cfg)))
    base_sets = [*sets]
    if ntrip and cfg.sim.gnss_corrections != "ntrip":
        base_sets.append('sim.gnss_corrections="ntrip"')  # the caster the fault acts on
    bench_cmd = _tmrctl("hil", "--workdir", str(work), "--truth", str(truth), "--duration",
                        str(bench_s), *sum((["--set", s] for s in base_sets), []),
                        *sum((["--fault", f] for f in faults), []))
    lockstep_sets: list[str] = []
    if lockstep:
        bench_cmd.append("--lockstep")
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) >= 2:
            # bench and service take turns (one waits while the other works): on one CPU
            # each hand-over is a plain context switch, across two it is a wake-up of
            # an idle vCPU (about 50 us a hop on this VM); the recorder gets the other
            bench_cmd += ["--cpu", str(cpus[0])]
            lockstep_sets = [f"service.cpu={cpus[0]}", f"service.recorder_cpu={cpus[1]}"]
        # the bench's PLC takes the COMMAND write and the STATUS read in one go
        lockstep_sets.append("plc.one_exchange=true")
    bench_err = work / "bench_stderr.log"
    bench = _READY.pop(("hil", str(work)), None) or _preload("hil", work)
    svc: subprocess.Popen[str] | None = _READY.pop(("run", str(work)), None) or _preload(
        "run", work)
    _drop_ready()  # started for another run
    bench_out = ""
    bench_ending = False  # lockstep: the bench has reported; it closes its devices
    ok = False
    try:
        _hand_over(bench, bench_cmd[len(_tmrctl("hil")):], check=False)  # it says so below
        line = bench.stdout.readline() if bench.stdout else ""
        if not line:
            raise _failed("the bench did not start", bench.wait(), bench_err)
        ep = json.loads(line)["endpoints"]
        auto = cfg.service.autostart or cfg.sim.trajectory  # "arm": arm only
        svc_sets = [*base_sets, *service_overrides(ep),
                    f'service.control_socket="{work / "ctl.sock"}"',
                    f'service.telemetry_socket="{work / "tel.sock"}"',
                    f'service.log_dir="{logs}"', f'service.summary_file="{summary}"',
                    *_autostart_sets(auto),
                    "service.status_period=0.5", *lockstep_sets]
        if not lockstep:
            # the bench is a Python process on a shared VM: a frame can be 10 ms late
            # without the robot's encoders being at fault; 20 ms is still 10 ticks. The
            # service itself stalls 30-70 ms now and then on this VM: a loop stall cuts
            # the torque only just below the PLC's 50 ms watchdog, which would anyway
            svc_sets += ["safety.encoder_stale_ticks=10", "safety.loop_stall_limit=0.045"]
        _hand_over(svc, ["--config", os.devnull, *sum((["--set", s] for s in svc_sets), [])])
        if lockstep:
            bench_out = _end_report(bench, bench_s * 20 + 120)
            bench_ending = True
            _, err = svc.communicate(timeout=60)
        else:
            _wait_for_lap(work / "ctl.sock", lap, svc)
            svc.send_signal(signal.SIGTERM)  # the service first: it ramps down, logs, exits
            _, err = svc.communicate(timeout=30)
            bench.send_signal(signal.SIGTERM)
            bench_out, _ = bench.communicate(timeout=30)
        try:
            (work / "service_stderr.log").write_text(err or "")
        except OSError as e:  # a full disk: the findings below say what it cost
            print(f"tmrctl demo: cannot keep the service's stderr: {e.strerror or e}",
                  file=sys.stderr)
        if svc.returncode != 0:
            raise _failed("the service failed", svc.returncode, text=err or "")
        ok = True
    finally:
        for p in (svc, bench):
            if p is not None and p.poll() is None and not (p is bench and bench_ending and ok):
                _kill(p)
    _Prewarm.hurry()  # what the evaluation imports is needed now
    if _Prewarm.thread is not None:
        _Prewarm.evaluation.wait()
    try:
        end = _last_json(bench_out)
        m = evaluate(cfg, out, truth, summary, end, work / "service_stderr.log")
    finally:
        if bench_ending:  # it has closed its devices while the log was read
            try:
                bench.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                _kill(bench)
    m["bench_gnss"] = end.get("gnss", {})
    if lockstep:
        wall, ticks = end.get("loop_wall_s", math.nan), end.get("ticks", 0)
        # simulated seconds per wall second of the lockstep loop (start-up excluded)
        m["lockstep_speed"] = ticks / cfg.controller.inner_rate / wall if wall > 0 else 0.0
    return m


def _kill(p: subprocess.Popen[str]) -> None:
    """Stop a child's session: SIGTERM, then SIGKILL after 10 s."""
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


_READY: dict[tuple[str, str], subprocess.Popen[str]] = {}  # main(): preloaded, by workdir


def _preload(command: str, work: Path) -> subprocess.Popen[str]:
    """``tmrctl COMMAND`` (hil: the bench, run: the service) importing, its arguments
    to follow on stdin (_hand_over). The bench's stderr goes to bench_stderr.log. Own
    sessions (a Ctrl-C reaches the demo, which stops them in order), but they end with
    the demo if it is killed."""
    cmd = _tmrctl("--preload", command, str(work))
    if command == "hil":
        with open(work / "bench_stderr.log", "w") as err_file:  # passed on if it fails
            return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=err_file, text=True, start_new_session=True,
                                    preexec_fn=die_with_parent())
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=die_with_parent())


def _drop_ready() -> None:
    """Preloaded processes that will not be used end (EOF on their stdin)."""
    while _READY:
        _, p = _READY.popitem()
        try:
            if p.stdin is not None:
                p.stdin.close()
        except OSError:
            pass


def _hand_over(p: subprocess.Popen[str], args: list[str], check: bool = True) -> None:
    """Give a preloaded process its arguments; ``check``: BenchError if it is already
    gone (the service: with what it said)."""
    assert p.stdin is not None
    try:
        p.stdin.write(json.dumps(args) + "\n")
        p.stdin.close()
    except OSError:  # it died importing
        pass
    p.stdin = None  # closed: communicate() must not flush it
    if check and p.poll() is not None:
        _, err = p.communicate()
        raise _failed("the service failed", p.returncode, text=err or "")


def _end_report(bench: subprocess.Popen[str], timeout: float) -> str:
    """Lockstep: the bench's stdout up to its end report (the lap is over then; the
    bench still closes its devices). subprocess.TimeoutExpired after ``timeout`` s."""
    late = threading.Event()

    def overdue() -> None:
        late.set()
        _kill(bench)

    timer = threading.Timer(timeout, overdue)
    timer.daemon = True
    timer.start()
    lines = []
    try:
        for line in bench.stdout or ():
            lines.append(line)
            if '"stopped"' in line and _last_json(line):
                break
    finally:
        timer.cancel()
    if late.is_set():
        raise subprocess.TimeoutExpired(bench.args, timeout)
    return "".join(lines)


def _failed(what: str, code: int, err_path: Path | None = None, text: str = ""
            ) -> BenchError:
    """A BenchError carrying a child's exit code and its last error lines."""
    if err_path is not None:
        try:
            text = err_path.read_text(errors="replace")
        except OSError:
            text = ""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    said = [ln for ln in lines if "error" in ln.lower()] or lines
    e = BenchError(f"{what} (exit {code})" + "".join(f"\n{ln}" for ln in said[-5:]))
    e.code = code if code and code > 0 else 1  # type: ignore[attr-defined]
    return e


def _last_json(text: str) -> dict[str, Any]:
    """The last JSON object line the bench printed (its end report), {} if none."""
    for line in reversed(text.splitlines()):
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if isinstance(obj, dict):
            return obj
    return {}


def _wait_for_lap(ctl: Path, lap: float, svc: subprocess.Popen[str]) -> None:
    """Real time: wait until the service has driven the lap (or it is overdue)."""
    from tmrctl.firmware.cli import ctl as ctl_client

    deadline = time.monotonic() + lap + 30.0
    started = None
    while time.monotonic() < deadline and svc.poll() is None:
        time.sleep(0.1)
        try:
            st = ctl_client.request(str(ctl), "status", timeout=1.0)["status"]
        except (ctl_client.ControlConnectionError, ctl_client.ControlProtocolError, KeyError):
            continue
        if st["trajectory"] is not None and started is None:
            started = time.monotonic()
        if started is None:
            continue
        elapsed = time.monotonic() - started
        # a run stopped early (a fault) still lasts the lap's time, as in lockstep, so
        # that what follows the stop (reconnects, latches, zero torque) is seen and logged
        if elapsed > lap + 0.5 or (st["trajectory"] is None and elapsed >= lap):
            return
    return


def _findings(summ: dict[str, Any] | None, bench_end: dict[str, Any],
              stderr_path: Path | None) -> list[str]:
    """What makes a run not the controller's result: a stopped recorder, a bench that
    lost real time or could not write its truth."""
    found = []
    rec = (summ or {}).get("recorder") or {}
    if rec and not rec.get("recording", True) and "service.record" not in rec.get("reason", ""):
        t = rec.get("stopped_t")
        found.append(str(rec.get("reason", "recorder stopped"))
                     + (f" at t={t:.1f} s" if isinstance(t, int | float) else "")
                     + ("" if rec.get("summary_written") is not False
                        else " (its log has no summary)"))
    elif summ is None and stderr_path is not None:
        try:
            text = stderr_path.read_text(errors="replace")
        except OSError:
            text = ""
        found += sorted({ln.split(": ", 1)[-1] for ln in text.splitlines()
                         if "recorder stopped:" in ln})
    bt = bench_end.get("bench_timing") or {}
    if bt and not bt.get("valid", True):
        found.append(str(bt.get("reason", "bench lost real time")))
    if bench_end.get("truth_error") and "stream stopped" in bench_end["truth_error"]:
        found.append(f"bench: {bench_end['truth_error']}")
    return found


def _load_truth(path: Path, bench_end: dict[str, Any]) -> tuple[Any, str]:
    """The bench's truth: its .npz, else the stream it left (the .npz could not be
    written: a full disk), with t0 from the bench's end line; (None, why) if neither."""
    import numpy as np

    from tmrctl.hil.truthlog import load_part

    try:
        return np.load(path, allow_pickle=False), ""  # data only, never objects
    except (OSError, ValueError) as e:
        why = f"the bench's truth {path}: {getattr(e, 'strerror', '') or e}"
    part = path.with_name(path.name + ".part")
    try:
        cols = load_part(part)
    except (OSError, ValueError):
        return None, why
    return {**cols, "t0_monotonic": float(bench_end.get("t0_monotonic", math.nan))}, ""


def evaluate(cfg: Config, out: Path, truth_path: Path,
             summary_path: Path, bench_end: dict[str, Any] | None = None,
             stderr_path: Path | None = None) -> dict[str, Any]:
    """Metrics of a bench run: the service's log against the bench's true plant state.
    DemoFindings if the run left nothing to evaluate."""
    import numpy as np

    from tmrctl.firmware import metrics, signals
    from tmrctl.firmware.io.telemetry import FLAG_RUNNING, FLAG_SATURATED
    from tmrctl.host.log.mcap_log import iter_messages

    bench_end = bench_end or {}
    summ, why_summ = _read_json(summary_path, "the service's summary")
    findings = _findings(summ, bench_end, stderr_path)
    tr, why_truth = _load_truth(truth_path, bench_end)
    if summ is None or tr is None:
        raise DemoFindings([w for w in (why_summ, why_truth) if w] + findings)
    mcaps = sorted((out / "logs").glob("*.mcap"))
    rows: dict[str, list[float]] = {k: [] for k in (
        "t", "x_d", "y_d", "phi_d", "T_l", "T_r", "s_l_hat", "s_r_hat", "w_l_ref", "w_r_ref",
        "flags", "x", "y")}
    events, recorder = [], {}
    cols = [(rows[k].append, k) for k in rows]
    nan = float("nan")
    for topic, _schema, _t, msg in iter_messages(mcaps, topics=["/tick", "/events",
                                                                   "/recorder"]):
        if topic == "/tick":
            if not msg["flags"] & FLAG_RUNNING:
                continue
            get = msg.get
            for append, src in cols:
                v = get(src)
                append(nan if v is None else float(v))
        elif topic == "/events":
            events.append(msg)
        else:
            recorder = msg
    sig = {k: np.asarray(v) for k, v in rows.items()}
    t_svc = sig["t"]
    # the bench's truth on the service's clock
    if summ["lockstep"]:
        t_truth = tr["t"]
    else:
        t_truth = tr["t"] + float(tr["t0_monotonic"]) - float(summ["t0_clock"])
    for name in ("x_true", "y_true", "s_l", "s_r", *signals.SPROCKET_TRUE):
        sig[name] = np.interp(t_svc, t_truth, tr[name]) if len(t_svc) else np.array([])
    sig["sat"] = ((sig["flags"].astype(int) & FLAG_SATURATED) > 0).astype(float)
    sig["speed_limited"] = ((sig["flags"].astype(int) & 8) > 0).astype(float)
    sig["t"] = t_svc - (t_svc[0] if len(t_svc) else 0.0)
    m: dict[str, Any] = metrics.compute(sig, cfg.robot.torque_max, cfg.robot.r,
                                        cfg.observer.hold_speed)
    timing = summ["timing"]
    stops = summ["stops"]
    m.update(
        diverged=bool(len(t_svc) and m["e_max"] is not None and m["e_max"] > 5.0),
        sim_s=float(sig["t"][-1]) if len(t_svc) else 0.0,
        lap_ticks=len(t_svc),
        overrun_frac=timing["overrun_share"],
        lateness_p50_us=timing["lateness"]["p50_us"],
        lateness_p99_us=timing["lateness"]["p99_us"],
        events=[{"t": e["t"], "from": e["from"], "to": e["to"], "reason": e["reason"]}
                for e in summ["events"]],
        faults=[{"t": e["t"], "state": e["to"], "reason": e["reason"]} for e in summ["events"]
                if e["to"] in FAULT_STATES and e["from"] != e["to"]  # not a stop's phase
                and not any(w in e["reason"] for w in NORMAL_ENDS)],
        safe_stop_latency_ms=[1000.0 * s["latency_s"] for s in stops],
        corrections=summ.get("gnss", {}),
        log_dropped=int(summ["telemetry"]["dropped"]) + int(recorder.get("gaps", 0) or 0),
        log_files=[str(p) for p in mcaps], lockstep=summ["lockstep"],
        realtime=summ["realtime"])
    m["valid"] = not findings
    m["invalid_reason"] = "; ".join(findings)
    m["findings"] = findings
    if bench_end.get("bench_timing"):
        m["bench_timing"] = bench_end["bench_timing"]
    m["outage_tracking"] = outage_tracking(sig, t_svc, summ["events"])
    m["_signals"] = sig
    return m


def outage_tracking(sig: dict[str, np.ndarray], t_svc: np.ndarray,
                    events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Tracking error (true position against the reference) while corrections were
    lost: one entry per "corrections lost" DEGRADED spell (service time, s; error, m)."""
    import numpy as np

    out = []
    for k, ev in enumerate(events):
        if not ev["reason"].startswith("corrections lost"):
            continue
        t1 = next((e["t"] for e in events[k + 1:] if e["from"] == "DEGRADED"), math.inf)
        sel = (t_svc >= ev["t"]) & (t_svc <= t1)
        err = np.hypot(sig["x_true"][sel] - sig["x_d"][sel],
                       sig["y_true"][sel] - sig["y_d"][sel])
        out.append({"t0": ev["t"], "t1": t1 if math.isfinite(t1) else None,
                    "e_max": float(err.max()) if err.size else None,
                    "e_rms": float(np.sqrt(np.mean(err ** 2))) if err.size else None})
    return out


def correction_lines(corr: dict[str, Any], bench: dict[str, Any] | None = None) -> list[str]:
    """The report's GNSS lines: receiver check, correction timeline, frame counts, and
    (bench runs) the emulated receiver's quality changes."""
    out = []
    if corr.get("fix_check"):
        out.append(f"gnss: receiver misconfigured: {corr['fix_check']}")
    for ev in corr.get("timeline", []):
        out.append(f"  t={ev['t']:7.3f} s  corrections {ev['state']}: {ev['message']}")
    if corr.get("timeline"):
        types = ", ".join(f"{k}x{v}" for k, v in sorted((corr.get("types") or {}).items()))
        out.append(f"corrections: {corr.get('frames', 0)} frames ({types}), "
                   f"{corr.get('corrupt', 0)} corrupt dropped, base station "
                   f"{corr.get('station')}")
    if bench and bench.get("quality_log") and len(bench["quality_log"]) > 1:
        out.append("bench receiver fix: " + ", ".join(
            f"{q} at {t:.1f} s" for t, q in bench["quality_log"]))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=("smc", "pid"))
    p.add_argument("--terrain", metavar="NAME|FILE")
    p.add_argument("--trajectory", metavar="NAME|FILE.csv")
    p.add_argument("--duration", type=float, metavar="S")
    p.add_argument("--inner-rate", type=float, metavar="HZ")
    p.add_argument("--seed", type=int)
    p.add_argument("--lockstep", action="store_true",
                   help="bench and service advance tick by tick (fast, reproducible)")
    p.add_argument("--fault", action="append", default=[], metavar="NAME@T[:DURATION]",
                   help="inject a fault at T s for DURATION s: " + ", ".join(FAULTS))
    p.add_argument("--config", metavar="FILE.toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", metavar="DIR", help="default runs/demo-<time>")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--no-figures", action="store_true")


class _Prewarm:
    """Imports what the evaluation and the figures need (numba's search of the metrics,
    scipy, matplotlib: seconds of imports) in a thread while the lap runs and the demo
    only waits. In lockstep the thread keeps to the last CPU (the recorder's, on two)
    until the lap is over (hurry): bench and service take turns on the first, where a
    thread of the demo would delay their ticks while it runs; the recorder has about a
    second of slack (its socket's queue)."""

    thread: threading.Thread | None = None
    tid = 0
    cpus: set[int] = set()  # the demo's CPUs, given back by hurry()
    evaluation = threading.Event()  # what the evaluation needs is in

    @classmethod
    def start(cls, cpu: int | None = None) -> None:
        cls.evaluation.clear()
        cls.cpus = os.sched_getaffinity(0)
        cls.thread = threading.Thread(target=cls._run, args=(cpu,), name="demo-prewarm",
                                      daemon=True)
        cls.thread.start()

    @classmethod
    def _run(cls, cpu: int | None) -> None:
        cls.tid = threading.get_native_id()
        if cpu is not None:
            try:  # per thread (pid 0: the calling thread)
                os.sched_setaffinity(0, {cpu})
            except OSError:
                pass
        try:
            import numpy as np

            from tmrctl.firmware import metrics, nearest  # noqa: F401 - numba
            from tmrctl.host.log import mcap_log  # noqa: F401

            if nearest.ready():  # loaded from numba's cache now, not compiled
                nearest.nearest_vertex(np.zeros(2), np.zeros(2), np.zeros(1), np.zeros(1))
        except ImportError:  # reported where it is used
            pass
        finally:
            cls.evaluation.set()
        try:
            import scipy.spatial  # noqa: F401 - metrics.path_errors

            from tmrctl.host.analysis import figures  # noqa: F401 - matplotlib
        except ImportError:
            pass

    @classmethod
    def hurry(cls) -> None:
        """Every CPU from now on (what it imports is needed now)."""
        if cls.thread is not None and cls.thread.is_alive() and cls.tid:
            try:
                os.sched_setaffinity(cls.tid, cls.cpus)
            except OSError:
                pass

    @classmethod
    def join(cls) -> None:
        cls.hurry()
        if cls.thread is not None:
            cls.thread.join()


def _start_early(out: Path) -> list[Path]:
    """Start the bench's and the service's imports before the scenario is checked (the
    check imports numpy, as do they); returns what it created (the workdir, its
    bench_stderr.log), removed again if the run is refused. Nothing if ``out`` cannot
    be made: run_demo then says why."""
    work = out.resolve() / "hil"
    made = [d for d in (out.resolve(), work) if not d.exists()]
    try:
        work.mkdir(parents=True, exist_ok=True)
        if not (work / "bench_stderr.log").exists():
            made.append(work / "bench_stderr.log")
        for command in ("hil", "run"):
            _READY[(command, str(work))] = _preload(command, work)
    except OSError:
        _drop_ready()
    return made


def main(argv: list[str] | None = None) -> int:
    from tmrctl.host.analysis.table import format_table

    ap = cliargs.ArgumentParser(prog="tmrctl demo", description=__doc__.splitlines()[0])
    add_arguments(ap)
    a = ap.parse_args(argv)
    sets = []
    for opt, key in (("controller", "controller.type"), ("terrain", "sim.terrain"),
                     ("trajectory", "sim.trajectory"), ("duration", "sim.duration"),
                     ("inner_rate", "controller.inner_rate"), ("seed", "sim.seed")):
        v = getattr(a, opt)
        if v is not None:
            sets.append(f"{key}={json.dumps(v)}")
    sets += a.set
    try:
        cfg = config.load(a.config, overrides=sets)
        check_faults([Fault.parse(f) for f in a.fault], a.lockstep)
    except (config.ConfigError, BenchError) as e:
        for line in str(e).splitlines():
            print(f"tmrctl demo: error: {line}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    t0 = time.perf_counter()
    made = _start_early(out)
    from tmrctl.hil import sim

    try:
        sim.build(cfg)  # trajectory, terrain, slip: refused here, not by the bench
    except (config.ConfigError, BenchError, sim.ScenarioError) as e:
        _drop_ready()
        for path in reversed(made):  # nothing left behind by a refused run
            try:
                path.unlink() if path.is_file() else path.rmdir()
            except OSError:
                pass
        for line in str(e).splitlines():
            print(f"tmrctl demo: error: {line}", file=sys.stderr)
        return 2
    if a.config:
        sets = [f"{sec}.{k}={json.dumps(v)}" for sec, body in config.as_dict(cfg).items()
                for k, v in body.items() if sec not in ("service",)]
    mode = "lockstep" if a.lockstep else "real time"
    print(f"tmrctl demo: bench + service, {cfg.sim.trajectory} on "
          f"{cfg.sim.terrain}, {cfg.controller.type.upper()}, {mode}"
          + (f", faults {', '.join(a.fault)}" if a.fault else ""), flush=True)
    cpus = sorted(os.sched_getaffinity(0))
    _Prewarm.start(cpus[-1] if a.lockstep and len(cpus) >= 2 else None)  # run_demo's pins
    try:
        m = run_demo(cfg, out, a.lockstep, a.fault, sets)
    except DemoFindings as e:
        print("tmrctl demo: the run cannot be evaluated:", file=sys.stderr)
        for line in e.findings:
            print(f"  finding: {line}", file=sys.stderr)
        return 1
    except (BenchError, subprocess.TimeoutExpired, FileNotFoundError, OSError) as e:
        for line in str(e).splitlines():
            print(f"tmrctl demo: error: {line}", file=sys.stderr)
        return getattr(e, "code", 1)  # the bench's or the service's own exit code
    except KeyboardInterrupt:
        print("tmrctl demo: interrupted; bench and service stopped", file=sys.stderr)
        return 130
    wall = time.perf_counter() - t0
    sig = m.pop("_signals")
    m["wall_s"] = wall
    if m["valid"]:
        print(format_table({cfg.controller.type.upper(): m}))
    else:  # not the controller's result: no table that could be quoted as one
        print(f"RUN INVALID: {m['invalid_reason']}")
        for line in m["findings"]:
            print(f"  finding: {line}")
    bt = m.get("bench_timing")
    if bt:
        print(f"bench: plant steps late > {bt['plant']['limit_ms']:g} ms "
              f"{bt['plant']['late']}/{bt['plant']['n']}, worst {bt['plant']['max_ms']:.1f} ms;"
              f" encoder cycles worst {bt['can']['max_ms']:.1f} ms late, GNSS epochs worst "
              f"{bt['nmea']['max_ms']:.1f} ms ({bt.get('rt', '')})")
    print(f"loop: overruns {100 * m['overrun_frac']:.2f} % of ticks, lateness p50 "
          f"{m['lateness_p50_us']:.0f} us, p99 {m['lateness_p99_us']:.0f} us ({m['realtime']})")
    if "lockstep_speed" in m:
        print(f"lockstep: the loop ran {m['lockstep_speed']:.1f} x real time; "
              f"{wall:.1f} s wall in all, start-up and evaluation included")
    for f in m["events"]:
        print(f"  t={f['t']:7.3f} s  {f['from']} -> {f['to']}: {f['reason']}")
    for line in correction_lines(m.get("corrections") or {}, m.get("bench_gnss") or {}):
        print(line)
    for o in m.get("outage_tracking", []):
        print(f"tracking while corrections were lost (t={o['t0']:.1f}-"
              f"{o['t1'] if o['t1'] is not None else 'end'} s): max "
              f"{100 * (o['e_max'] or 0):.1f} cm, RMS {100 * (o['e_rms'] or 0):.1f} cm")
    if m["safe_stop_latency_ms"]:
        print("stops, latency to zero torque (ms): "
              + ", ".join(f"{x:.1f}" for x in m["safe_stop_latency_ms"]))
    print(f"lap: {m['sim_s']:.1f} s in {wall:.1f} s wall; log dropped {m['log_dropped']} "
          f"records")
    _Prewarm.join()  # no import half done in another thread when the figures fork
    from tmrctl.host.analysis import figures

    try:
        (out / "metrics.json").write_text(json.dumps(m, indent=2, default=str) + "\n")
        if a.json:
            Path(a.json).write_text(json.dumps(m, indent=2, default=str) + "\n")
        if not a.no_figures and len(sig["t"]):
            figures.all_figures({"HIL " + cfg.controller.type.upper(): sig}, out,
                                jobs=len(os.sched_getaffinity(0)))
    except OSError as e:
        print(f"tmrctl demo: error: cannot write the results: {e}", file=sys.stderr)
        return 1
    print(f"wrote {out}/: metrics.json, MCAP log in logs/"
          + ("" if a.no_figures else ", figures"))
    return 0
