"""The GNSS receiver in the field, service side: start-up configuration, the check of
the first fixes, and RTK corrections over NTRIP watched from the loop.

- :func:`configure_at_start` configures the receiver (``gnss.configure``) through
  :mod:`tmrctl.firmware.devices.gnss.ubx_config` before the receiver's reader opens the port.
- :class:`GnssField` is what the loop holds: ``on_fix`` feeds the first fixes to a
  :class:`~tmrctl.firmware.devices.gnss.ubx_config.FixCheck`; ``poll`` (every few ticks)
  reads the NTRIP companion's JSON lines without blocking and keeps the correction age
  (loop time since the last good frame reached the receiver), the message types, the
  base station ID and the client's state line; ``status()`` is for ``status``; events
  (``kind, text``) queue for telemetry and the log.

The companion process (``python -m tmrctl.firmware.devices.gnss.ntrip``) does all network I/O, RTCM
framing and CRC checks, and writes the frames into the receiver's port; the control
process only reads a pipe.
"""

from __future__ import annotations

import json
import logging
import math
import os
import select
import signal
import subprocess
import sys
import time
from collections import deque
from dataclasses import asdict
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.devices.base import DeviceError
from tmrctl.firmware.devices.gnss.ntrip import NtripError, settings_from_config
from tmrctl.firmware.devices.gnss.ubx_config import (
    ConfigReport,
    FixCheck,
    ReceiverConfigError,
    configure_receiver,
    desired_items,
    layer_mask,
)
from tmrctl.firmware.runtime.realtime import die_with_parent

log = logging.getLogger("tmrctl.gnss")


def configure_at_start(cfg: Config) -> ConfigReport | None:
    """Configure the receiver if ``gnss.configure``; DeviceError naming the key if not."""
    g = cfg.gnss
    if not g.enabled or not g.configure:
        return None
    try:
        report = configure_receiver(g.port, desired_items(cfg), g.baudrate,
                                    layer_mask(g.config_layers), g.config_timeout)
    except ReceiverConfigError as e:
        raise DeviceError(f"gnss configuration: {e}") from None
    log.info("gnss: receiver configured (%d keys, %s): %.0f Hz, high-precision NMEA, "
             "GGA/RMC/VTG/GST%s", len(report.results), g.config_layers,
             cfg.sensors.gnss_rate,
             " and UBX-NAV-RELPOSNED (heading)" if cfg.sensors.heading else "")
    return report


def check_ntrip_config(cfg: Config) -> None:
    """Refuse a bad [gnss.ntrip] at start (DeviceError, one line; exit 2)."""
    if not cfg.gnss_ntrip.enabled:
        return
    try:
        settings_from_config(cfg.gnss_ntrip)
    except NtripError as e:
        text = str(e)
        raise DeviceError(text if text.startswith("gnss.ntrip") else f"gnss.ntrip: {text}"
                          ) from None
    if not cfg.gnss_ntrip.mountpoint:
        raise DeviceError("gnss.ntrip.mountpoint is empty")


class GnssField:
    """Fix check and correction watch of one service (see the module)."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        g = cfg.gnss
        self.configured = bool(g.configure)
        self.check = FixCheck(cfg.sensors.gnss_rate) if g.enabled else None
        self.ntrip = bool(cfg.gnss_ntrip.enabled) and g.enabled
        self.proc: subprocess.Popen[bytes] | None = None
        self.events: deque[tuple[str, str, int]] = deque(maxlen=64)  # kind, text, level
        self.state = "off" if not self.ntrip else "starting"
        self.message = ""
        self.last_t = 0.0  # loop time of the last good frames (start: a grace period)
        self.types: dict[str, int] = {}
        self.station: int | None = None
        self.frames = self.corrupt = self.bytes = self.dropped = 0
        self.diff_age: float | None = None
        self._buf = b""
        self._fd = -1
        self.timeline: list[tuple[float, str, str]] = []  # (t, state, message)

    # ---------------------------------------------------------------- start-up
    def start(self) -> None:
        """Start the NTRIP companion (after the receiver is configured)."""
        if not self.ntrip:
            return
        n, g = self.cfg.gnss_ntrip, self.cfg.gnss
        s = settings_from_config(self.cfg.gnss_ntrip)
        public = {k: v for k, v in asdict(s).items() if k != "password"}
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.firmware.devices.gnss.ntrip", "--settings", "-",
             "--password-file", n.password_file, "--port", g.port,
             "--gga", f"{g.origin_lat},{g.origin_lon},{g.origin_h}"],
            stdout=subprocess.PIPE, stdin=subprocess.PIPE, env=env,
            preexec_fn=die_with_parent(signal.SIGTERM))
        # the settings (the user name among them) go by pipe, not on the command line
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps(public).encode())
            self.proc.stdin.close()
        except OSError:
            pass  # the companion died at once: its exit is reported like any other
        self._fd = self.proc.stdout.fileno()
        os.set_blocking(self._fd, False)
        log.info("gnss: NTRIP client started (pid %d) for %s:%d/%s", self.proc.pid,
                 n.host, n.port, n.mountpoint)

    def await_first_state(self, timeout: float) -> None:
        """Wait, at most ``timeout`` s of wall time, until the companion says where it
        stands (streaming, an error) or exits. For lockstep only: there the loop's time
        runs several times faster than the wall clock the companion connects on, so
        without this the first seconds of a lap pass before corrections can flow."""
        deadline = time.monotonic() + timeout
        while self.state == "starting" and self._fd >= 0:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return
            if select.select([self._fd], [], [], left)[0]:
                self.poll(0.0)

    def stop(self) -> None:
        p, self.proc = self.proc, None
        if p is None:
            return
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(3)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(3)
        if p.stdout is not None:
            p.stdout.close()

    # ---------------------------------------------------------------- per fix
    def on_fix(self, t_utc: float, lat: float, lon: float,
               diff_age: float | None = None) -> None:
        """A new fix (loop thread): the start-up check, and GGA's differential age."""
        self.diff_age = diff_age if diff_age is not None and 0.0 <= diff_age < 1e6 else None
        c = self.check
        if c is None or c.verdict is not None:
            return
        c.observe(t_utc, lat, lon)
        if c.verdict is not None:
            how = "as configured" if self.configured else "(gnss.configure = false)"
            if c.verdict:
                self._event("gnss_config", f"receiver misconfigured {how}: {c.verdict}",
                            level=logging.ERROR)
            else:
                self._event("gnss_config", f"receiver sends {c.rate_hz:g} Hz "
                            f"high-precision fixes {how}")

    # ------------------------------------------------------------- corrections
    def poll(self, t: float) -> None:
        """Read the companion's lines (non-blocking; loop thread, every few ticks)."""
        if self._fd < 0:
            return
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:  # companion gone
            self._fd = -1
            code = self.proc.poll() if self.proc is not None else None
            self._set("stopped", f"NTRIP client exited ({code})", t)
            return
        buf = self._buf + data
        *lines, self._buf = buf.split(b"\n")
        if len(self._buf) > 65536:
            self._buf = b""
        for line in lines:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if not isinstance(ev, dict):
                continue
            if ev.get("ev") == "rtcm":
                self.last_t = t
                for k, v in (ev.get("types") or {}).items():
                    self.types[str(k)] = self.types.get(str(k), 0) + int(v)
                if ev.get("station") is not None:
                    self.station = int(ev["station"])
                self.frames = int(ev.get("good", self.frames))
                self.corrupt = int(ev.get("corrupt", self.corrupt))
                self.dropped = int(ev.get("dropped", self.dropped))
                self.bytes += int(ev.get("bytes", 0))
                if self.state != "streaming":
                    self._set("streaming", self.message or "corrections flowing", t)
            elif ev.get("ev") == "state":
                self._set(str(ev.get("state", "")), str(ev.get("msg", ""))[:300], t)

    def age(self, t: float) -> float:
        """Loop seconds since the last corrections reached the receiver (inf: never)."""
        return t - self.last_t

    def _set(self, state: str, message: str, t: float) -> None:
        changed = state != self.state or message != self.message
        self.state, self.message = state, message
        if changed:
            self.timeline.append((t, state, message))
            if len(self.timeline) > 1000:
                del self.timeline[:500]
            self._event("corrections", f"{state}: {message}",
                        level=logging.WARNING if state == "error" else logging.INFO)

    def _event(self, kind: str, text: str, level: int = logging.INFO) -> None:
        self.events.append((kind, text, {logging.ERROR: 4, logging.WARNING: 3}.get(level, 2)))
        log.log(level, "gnss: %s", text)

    def status(self, t: float) -> dict[str, Any]:
        age = self.age(t)
        out: dict[str, Any] = {
            "configured": self.configured,
            "fix_check": (None if self.check is None else self.check.verdict),
            "diff_age_s": self.diff_age,
        }
        if self.ntrip:
            out["corrections"] = {
                "state": self.state, "message": self.message,
                "age_s": age if math.isfinite(age) else None,
                "types": dict(sorted(self.types.items())), "station": self.station,
                "frames": self.frames, "corrupt": self.corrupt, "bytes": self.bytes,
                "dropped": self.dropped}
        return out

    def status_line(self, t: float) -> str:
        """"age A s; state S; types 1005x3,...; station N; frames F; corrupt C"."""
        age = self.age(t)
        types = ",".join(f"{k}x{v}" for k, v in sorted(self.types.items())) or "-"
        return (f"age {age:.3f} s; state {self.state}; types {types}; station "
                f"{self.station if self.station is not None else '-'}; frames "
                f"{self.frames}; corrupt {self.corrupt}; diff_age "
                f"{self.diff_age if self.diff_age is not None else '-'}")

    def summary(self) -> dict[str, Any]:
        return {"timeline": [{"t": t, "state": s, "message": m} for t, s, m in self.timeline],
                "frames": self.frames, "corrupt": self.corrupt, "types": self.types,
                "station": self.station, "fix_check": None if self.check is None
                else self.check.verdict}

