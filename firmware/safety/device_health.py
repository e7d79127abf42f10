"""Device health as the operator sees it: per device OK / DEGRADED / LOST, why, since when.

The adapters reconnect by themselves (the PLC's connector thread, the encoder card's bus
reopen, the GNSS reader's port reopen, each with exponential back-off), so the service
can start without its devices and pick them up when they appear. This monitor only
watches: every ``poll`` (a few times a second, not every tick) it takes each adapter's
``health`` and ``last_error``, logs one line per change (not one per retry: a missing PLC
gives one "connection refused" line, not a line per snap7 attempt), and keeps what
``status``, the sd_notify STATUS and the arm check show.

Arming needs every required device (the PLC, the encoder card, the GNSS receiver when
fitted) connected and delivering data, i.e. not LOST. How fresh that data must be is the
supervisor's business (``safety.encoder_stale_ticks``, the PLC link grace, the GNSS
quality and age checked at start): a DEGRADED device (one late frame, no RTK fix yet) is
reported here but judged there, so that a loaded machine does not refuse an arm the
supervisor would accept.
"""

from __future__ import annotations

import logging
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.devices.base import Health

log = logging.getLogger("tmrctl.run")

# the worst health a device may have for arming
_ARM_OK = Health.DEGRADED


def _error_of(dev: Any) -> str:
    err = getattr(dev, "last_error", "")
    return err if isinstance(err, str) else ""


class DeviceMonitor:
    """Each device's health, its last error and the time of its last change."""

    def __init__(self, devices: dict[str, Any]) -> None:
        self.devices = devices
        self.state: dict[str, tuple[Health, str]] = {}
        self.since: dict[str, float] = {}
        self.changes = 0

    def poll(self, t: float) -> None:
        """Take every device's health now; log each change once."""
        for name, dev in self.devices.items():
            health = Health(dev.health)
            err = _error_of(dev) if health is not Health.OK else ""
            prev = self.state.get(name)
            if prev is not None and prev[0] is health and (health is Health.OK
                                                           or prev[1] == err):
                continue
            self.state[name] = (health, err)
            self.since[name] = t
            self.changes += 1
            if health is Health.OK:
                log.info("device %s OK%s", name, "" if prev is None else
                         f" (was {prev[0].name})")
            else:
                log.warning("device %s %s: %s", name, health.name, err or "no data yet")

    def health(self, name: str) -> Health:
        st = self.state.get(name)
        return st[0] if st is not None else Health(self.devices[name].health)

    def unhealthy(self) -> list[str]:
        """One line per device that blocks arming (name, health, why)."""
        out = []
        for name in self.devices:
            h = self.health(name)
            if h > _ARM_OK:
                err = self.state.get(name, (h, ""))[1]
                out.append(f"{name} {h.name}" + (f" ({err})" if err else ""))
        return out

    def report(self, t: float) -> dict[str, dict[str, Any]]:
        """For ``status``: {name: {health, error, for_s}}."""
        out = {}
        for name in self.devices:
            h, err = self.state.get(name, (self.health(name), ""))
            out[name] = {"health": h.name, "error": err,
                         "for_s": round(t - self.since.get(name, t), 3)}
        return out

    def summary(self) -> str:
        """For the sd_notify STATUS line: 'plc OK, encoder LOST, gnss OK'."""
        return ", ".join(f"{n} {self.health(n).name}" for n in self.devices)


def plc_mismatch(status: Any, cfg: Config) -> list[str]:
    """The PLC's own settings (its STATUS block) that differ from this config: the
    watchdog time against ``plc.watchdog`` and the torque clamp against
    ``robot.torque_max``. Both are set in TIA by hand; a PLC that cuts the drives
    later, or clamps lower, than the PC expects must not be armed."""
    why = []
    want_ms = round(cfg.plc.watchdog * 1e3)
    got_ms = int(status.watchdog_ms)
    if got_ms != want_ms:
        got = f"{got_ms} ms" if got_ms else "not reported (PLC program without STATUS.watchdog_ms)"
        why.append(f"PLC watchdog time {got} differs from plc.watchdog = {want_ms} ms")
    want_t = float(cfg.robot.torque_max)
    got_t = float(status.torque_limit)
    if not abs(got_t - want_t) <= 1e-4 * max(1.0, want_t):
        got = (f"{got_t:g} N m" if got_t
               else "not reported (PLC program without STATUS.torque_limit)")
        why.append(f"PLC torque limit {got} differs from robot.torque_max = {want_t:g} N m")
    return why
