"""The loop's publishing side, as ros2_controllers' broadcasters: telemetry, status, summary.

:meth:`Broadcaster.publish` packs the tick's TICK and INPUT records from the step's input
and output records (:class:`~tmrctl.firmware.control.step.StepInput`,
:class:`~tmrctl.firmware.control.step.StepOutput`) and this tick's raw device traffic; the
supervisor's events, the periodic TIMING record and the sd_notify STATUS line go out from
here too. It never blocks the loop (see firmware/io/telemetry.py).
"""

from __future__ import annotations

import logging
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.control.step import StepInput, StepOutput
from tmrctl.firmware.devices.base import Health
from tmrctl.firmware.io.telemetry import (
    FLAG_GNSS_FIX,
    FLAG_RUNNING,
    FLAG_SATURATED,
    FLAG_SPEED_LIMITED,
    RAW_NMEA,
    STATE_CODE,
    TelemetryPublisher,
)
from tmrctl.firmware.safety.supervisor import State

_DISARMED = State.DISARMED  # (a global: an Enum class attribute lookup is slow)

log = logging.getLogger("tmrctl.run")


def shout(reason: str) -> str:
    """"recorder stopped: why" as STATUS shows it: the first words in capitals."""
    head, sep, rest = reason.partition(": ")
    return head.upper() + sep + rest


class Broadcaster:
    """Telemetry records, events and status lines of the loop."""

    def __init__(self, cfg: Config, io: Any, notifier: Any) -> None:
        self.telemetry = TelemetryPublisher(None)  # replaced once the recorder listens
        self.io = io
        self.notifier = notifier
        self.log_raw = cfg.service.log_raw
        self._raw_idle_every = cfg.record.idle_raw_decimation
        self._raw_k = 0
        self._nmea_buf = bytearray()
        self.events: list[Any] = []  # every supervisor event of the run (the summary's)
        self._state: State | None = None
        self._code = 0

    # ------------------------------------------------------------------ per tick
    def publish(self, t: float, inp: StepInput, out: StepOutput, state: State) -> None:
        """This tick's TICK and INPUT records (and raw traffic with service.log_raw)."""
        if state is not self._state:  # (an Enum hashes in Python: once per change)
            self._state, self._code = state, STATE_CODE[state]
        code = self._code
        fix = inp.fix
        self.telemetry.publish_step(
            t, inp, out, code,
            (FLAG_RUNNING | (FLAG_SATURATED if out.saturated else 0)
             | (FLAG_SPEED_LIMITED if out.speed_limited else 0) if out.running else 0)
            | (FLAG_GNSS_FIX if fix else 0))
        if self.log_raw:
            # disarmed nothing is driven: every Nth tick's PLC blocks and CAN frames tell
            # the same story at a tenth of the log (/tick and /input, which the replay
            # tools re-run from, stay at the full rate)
            self._raw_k += 1
            self.publish_raw(t, state is not _DISARMED
                             or self._raw_k % self._raw_idle_every == 0)

    def publish_raw(self, t: float, blocks: bool = True) -> None:
        """This tick's device traffic: PLC blocks and CAN frames (unless ``blocks`` is
        False), complete NMEA sentences."""
        tel, io = self.telemetry, self.io
        plc = io.plc
        can_raw = io.can_raw
        if blocks:
            tel.publish_device_traffic(t, plc.command_raw, plc.status_raw, can_raw)
        can_raw.clear()
        q = io.nmea_raw
        if q:
            buf = self._nmea_buf
            while q:
                buf += q.popleft()
            *lines, rest = bytes(buf).split(b"\n")
            self._nmea_buf = bytearray(rest[-512:])
            for line in lines:
                if line.strip():
                    tel.publish_raw(t, RAW_NMEA, line)

    # ------------------------------------------------------------------ events
    def event(self, t: float, kind: str, text: str, level: int | None = None) -> None:
        if level is None:
            self.telemetry.publish_event(t, kind, text)
        else:
            self.telemetry.publish_event(t, kind, text, level=level)

    def drain_events(self, sup: Any) -> None:
        """The supervisor's state changes into the log and the journal."""
        for ev in sup.drain_events():
            self.events.append(ev)
            reason = ev.reason
            self.telemetry.publish_event(ev.t, "state", reason, ev.from_state.value,
                                         ev.to_state.value)
            log.warning("t=%.3f %s -> %s: %s", ev.t, ev.from_state.value, ev.to_state.value,
                        reason)

    def field_events(self, t: float, field: Any) -> None:
        """The NTRIP companion's news (taken by ``field.poll``) into events."""
        while field.events:
            kind, text, level = field.events.popleft()
            self.telemetry.publish_event(t, kind, text, level=level)

    def publish_timing(self, t: float, stats: Any, field: Any, state: State, monitor: Any,
                       recmon: Any) -> None:
        """The TIMING record and the sd_notify STATUS line (every status period)."""
        if field.events:  # the start-up fix check's verdict, without NTRIP too
            self.field_events(t, field)
        if field.ntrip:  # the correction age etc. into the log every status period
            self.telemetry.publish_event(t, "gnss_corrections", field.status_line(t))
        snap = stats.snapshot()
        lat, stg = snap["lateness"], snap["stages"]
        self.telemetry.publish_timing(
            t, snap["period_s"], snap["ticks"], snap["overruns"], lat["p50_us"],
            lat["p99_us"], lat["max_us"], stg["read"]["p50_us"], stg["update"]["p50_us"],
            stg["write"]["p50_us"], stg["wire"]["p50_us"], stg["own"]["p50_us"],
            stg["own"]["p99_us"], stg["work"]["p50_us"], stg["work"]["p99_us"])
        rec = "" if recmon.recording else f"{shout(recmon.reason)}; "
        self.notifier.status(f"{state.value}; {monitor.summary()}; {rec}"
                             f"overruns {snap['overruns']}; "
                             f"lateness p50 {lat['p50_us']:.0f} us; tick work p50 "
                             f"{stg['own']['p50_us']:.0f} us + PLC wire "
                             f"{stg['wire']['p50_us']:.0f} us")

    # ------------------------------------------------------------------ status, summary
    def status(self, svc: Any) -> dict[str, Any]:
        """The control socket's ``status`` reply: the service's parts as they stand."""
        st = svc.sup.status()
        snap = svc.stats.snapshot()
        return {
            "supervisor": st, "t": svc.t, "pose": [svc.stack.x, svc.stack.y, svc.stack.phi],
            "trajectory": svc.trajectory.name if svc.trajectory else None,
            "devices": {n: Health(d.health).name for n, d in svc.devices.items()},
            "device_health": svc.monitor.report(svc.t),
            "missing": svc.monitor.unhealthy(),
            "timing": {"ticks": snap["ticks"], "overruns": snap["overruns"],
                       "skipped": snap["skipped"],
                       # overruns / ticks; skipped deadlines apart (both: missed_share)
                       "overrun_share": snap["tick_overrun_share"],
                       "skipped_share": snap["skipped_share"],
                       "missed_share": snap["overrun_share"],
                       "lateness_p50_us": snap["lateness"]["p50_us"],
                       "lateness_p99_us": snap["lateness"]["p99_us"],
                       "own_p50_us": snap["stages"]["own"]["p50_us"],
                       "own_p99_us": snap["stages"]["own"]["p99_us"],
                       "wire_p50_us": snap["stages"]["wire"]["p50_us"],
                       "loop_stalls": svc.loop_stalls,
                       "loop_stall_max_ms": round(svc.loop_stall_max_s * 1e3, 3)},
            "telemetry_dropped": self.telemetry.dropped, "realtime": svc.rt_report,
            # the GNSS adapter's counters: sentences, frames, refusals by reason
            "gnss": {**dict(getattr(svc.gnss, "counters", None) or {}),
                     **svc.field.status(svc.t)},
            "recorder": svc.recmon.status(),
            "trajectory_load": {**svc.loader.status(), "outcome": svc.operator.load_outcome},
        }

    def summary(self, svc: Any) -> dict[str, Any]:
        """What the run's report needs: timing, stops, events, drops, clocks."""
        snap = svc.stats.snapshot()
        return {"t": svc.t, "t0_clock": svc.t0_clock, "lockstep": svc.lockstep,
                "timing": snap, "t_start": svc.operator.t_start,
                "stops": [s._asdict() for s in svc.sup.stops],
                "events": [{"t": e.t, "from": e.from_state.value, "to": e.to_state.value,
                            "reason": e.reason} for e in self.events],
                "telemetry": {"records": self.telemetry.records, "dropped": self.telemetry.dropped},
                "barrier_waits": svc.io.barrier_waits,
                "loop_stalls": svc.loop_stalls, "loop_stall_max_s": svc.loop_stall_max_s,
                "barrier_timeouts": svc.io.barrier_timeouts, "realtime": svc.rt_report,
                "cpu": svc.cpu_report, "devices": self.device_counters(svc),
                "recorder": svc.recmon.status(),
                "gnss": svc.field.summary()}

    def device_counters(self, svc: Any) -> dict[str, dict[str, Any]]:
        """The adapters' and the estimator's counters (copies; for reports, not per tick)."""
        def pick(dev: Any, names: tuple[str, ...]) -> dict[str, Any]:
            return {n: getattr(dev, n) for n in names if hasattr(dev, n)}

        est = svc.stack.est
        out = {"plc": pick(svc.plc, ("writes", "reads", "errors", "command_errors",
                                     "connects", "connect_failures", "last_error")),
               "encoder": pick(svc.enc, ("frames", "samples", "lost", "duplicates",
                                         "unpaired", "bad_frames", "card_resets",
                                         "bus_errors", "resyncs", "bad_bursts",
                                         "drain_limited")),
               "estimator": {"fixes": est.fixes, "rejected": est.rejected}}
        if isinstance(getattr(svc.enc, "bad_by_reason", None), dict):
            out["encoder"]["bad_by_reason"] = dict(svc.enc.bad_by_reason)
        counters = getattr(svc.gnss, "counters", None)
        if isinstance(counters, dict):
            out["gnss"] = dict(counters)
        return out
