"""The bench and the unchanged service in real time, driven as an operator drives them.

:class:`BenchAndService` starts ``tmrctl hil`` (real time) and ``tmrctl run`` pointed at
the bench's endpoints, each in its own session, and talks to the service through its
control socket (``arm``, ``start``, ``stop``, ``disarm``, ``status``). On :meth:`close` the
service gets SIGTERM first (it brings the robot to rest and exits), then the bench, which
writes its true plant state. Used by the mission benchmark (benchmarks/bench_missions.py)
and the tests of what an operator sees.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware.cli import ctl as ctl_client
from tmrctl.firmware.runtime.realtime import die_with_parent
from tmrctl.hil.bench import BenchError, service_overrides


def _tmrctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "tmrctl.host.cli", *args]


class BenchAndService:
    """A real-time bench and a service driven through the control socket."""

    def __init__(self, out: Path, sets: list[str], bench_s: float,
                 env: dict[str, str] | None = None) -> None:
        self.out = out.resolve()
        self.work = self.out / "hil"
        self.logs = self.out / "logs"
        for d in (self.work, self.logs):
            d.mkdir(parents=True, exist_ok=True)
        self.truth_path = self.work / "truth.npz"
        self.summary_path = self.work / "service_summary.json"
        self.ctl = str(self.work / "ctl.sock")
        self.sets = list(sets)
        self.bench_s = bench_s
        self.env = env
        self.bench: subprocess.Popen[str] | None = None
        self.svc: subprocess.Popen[str] | None = None
        self.service_rc: int | None = None
        self.service_stderr = ""
        self._stderr: Any = None

    def start(self) -> None:
        """Bench first (its endpoints), then the service; BenchError if either fails."""
        cmd = _tmrctl("hil", "--workdir", str(self.work), "--truth", str(self.truth_path),
                      "--duration", str(self.bench_s),
                      *sum((["--set", s] for s in self.sets), []))
        self.bench = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                                      start_new_session=True, preexec_fn=die_with_parent())
        line = self.bench.stdout.readline() if self.bench.stdout else ""
        if not line:
            raise BenchError(f"the bench did not start (exit {self.bench.wait()})")
        ep = json.loads(line)["endpoints"]
        svc_sets = [*self.sets, *service_overrides(ep),
                    f'service.control_socket="{self.ctl}"',
                    f'service.telemetry_socket="{self.work / "tel.sock"}"',
                    f'service.log_dir="{self.logs}"',
                    f'service.summary_file="{self.summary_path}"',
                    # a Python bench and service on a shared VM: a frame can be 10 ms late
                    # and the loop stall 30-70 ms (as in tmrctl demo, real time)
                    "safety.encoder_stale_ticks=10", "safety.loop_stall_limit=0.045",
                    "service.status_period=0.5"]
        # the journal goes to a file: a pipe nobody reads would block the loop once full
        self._stderr = open(self.work / "service_stderr.log", "w")  # noqa: SIM115
        self.svc = subprocess.Popen(
            _tmrctl("run", "--config", os.devnull, *sum((["--set", s] for s in svc_sets), [])),
            stderr=self._stderr, text=True, start_new_session=True,
            env={**os.environ, **(self.env or {})}, preexec_fn=die_with_parent())

    # ------------------------------------------------------------------ operator
    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        return ctl_client.request(self.ctl, cmd, timeout=2.0, **args)

    def status(self) -> dict[str, Any]:
        return self.request("status")["status"]

    def wait(self, pred: Any, timeout: float, what: str) -> dict[str, Any]:
        """Poll the status until ``pred(status)``; AssertionError naming ``what``."""
        deadline = time.monotonic() + timeout
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            if self.svc is not None and self.svc.poll() is not None:
                raise AssertionError(f"the service exited ({self.svc.returncode}) "
                                     f"waiting for {what}")
            try:
                last = self.status()
                if pred(last):
                    return last
            except (ctl_client.ControlConnectionError, ctl_client.ControlProtocolError):
                pass
            time.sleep(0.05)
        raise AssertionError(f"{what} not reached in {timeout} s; last status {last}")

    def wait_state(self, state: str, timeout: float = 15.0) -> dict[str, Any]:
        return self.wait(lambda st: st["supervisor"]["state"] == state, timeout,
                         f"state {state}")

    # ------------------------------------------------------------------ end
    def stop_service(self, timeout: float = 30.0) -> tuple[int, float]:
        """SIGTERM to the service; (exit code, seconds until it exited)."""
        assert self.svc is not None
        t0 = time.monotonic()
        self.svc.send_signal(signal.SIGTERM)
        self.svc.wait(timeout=timeout)
        took = time.monotonic() - t0
        self._stderr.close()
        self.service_rc = self.svc.returncode
        self.service_stderr = (self.work / "service_stderr.log").read_text()
        return self.svc.returncode, took

    def close(self) -> None:
        """Service (if still up), then bench; kills what does not stop."""
        if self.svc is not None and self.svc.poll() is None:
            try:
                self.stop_service()
            except subprocess.TimeoutExpired:
                pass
        if self.bench is not None and self.bench.poll() is None:
            self.bench.send_signal(signal.SIGTERM)
            try:
                self.bench.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        for p in (self.svc, self.bench):
            if p is not None and p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    pass

    def summary(self) -> dict[str, Any]:
        return json.loads(self.summary_path.read_text())

    def truth(self) -> dict[str, np.ndarray]:
        return dict(np.load(self.truth_path))

    def bench_time(self, t_svc: float, truth: dict[str, np.ndarray],
                   summary: dict[str, Any]) -> float:
        """A service loop time on the bench's clock (both monotonic)."""
        return t_svc + float(summary["t0_clock"]) - float(truth["t0_monotonic"])


def hull_speed(truth: dict[str, np.ndarray]) -> np.ndarray:
    """True hull speed (m/s) per truth sample, from the positions."""
    t, x, y = truth["t"], truth["x_true"], truth["y_true"]
    v = np.hypot(np.diff(x), np.diff(y)) / np.maximum(np.diff(t), 1e-9)
    return np.concatenate([v, v[-1:]])
