"""``tmrctl record``: receive the loop's telemetry stream and write it to MCAP.

Runs as its own process, so that JSON encoding and chunk compression never touch the
control loop's GIL. It binds a Unix datagram socket (``--socket PATH``, the robot's own
loop) or a UDP address (``--udp HOST:PORT``, a stream forwarded to a laptop), decodes the
records with ``tmrctl.firmware.io.telemetry`` and writes:

=============== ============================== ==============================
record          topic                          schema
=============== ============================== ==============================
TICK            /tick                          tmrctl.Tick
                /pose, /reference_pose         foxglove.PoseInFrame
                /true_pose (simulator only)    foxglove.PoseInFrame
TIMING          /timing                        tmrctl.Timing
EVENT           /events, /log                  tmrctl.Event, foxglove.Log
RAW             /raw/plc, /raw/can, /raw/nmea  tmrctl.RawPlc/RawCan/RawNmea
(at the end)    /recorder                      tmrctl.RecorderStats
=============== ============================== ==============================

Accounting: ``seq`` in each record counts the records the publisher got into the kernel,
so a jump is a record lost in transit (``gaps``); the publisher's own drops arrive in
each record's header (``sender_dropped``). Up to the last record received,
received + sender_dropped + gaps + skipped_before_start == records published
(skipped_before_start: the first record's seq, records sent before the recorder
listened). The totals go into a final /recorder message and into the
``tmrctl.recorder.summary`` metadata record.

SIGTERM or SIGINT: finish the MCAP (summary, footer) and exit 0. SIGKILL: the file is
readable up to its last flush (at most ``--flush-s`` old).

Disk limits (``tmrctl.host.recorder.storage``): ``--min-free-mb`` keeps that much of the disk free
(below it the log is closed, summary written, and the recorder exits 1 saying why);
``--keep-mb`` deletes the oldest logs of the directory beyond that total (dashcam). A
write the OS refuses (ENOSPC) closes the log the same way, using a small reserve file
for the summary. The reason is in the summary (``stopped_by``), on stderr, and, with
``--status-fd N``, as a JSON line on that file descriptor (the service reads it).

Live view (``--live [PORT]``): everything written to the MCAP is also served to Foxglove
over its WebSocket protocol on 127.0.0.1:PORT (default 8765; 0 picks a free port), with
the same topics and JSON schemas, using foxglove-sdk (``LiveView``). Open Foxglove, "Open
connection", ``ws://127.0.0.1:PORT``, and load ``docs/foxglove/tmrctl_layout.json``.
A message is only serialised for the live view while a client subscribes to its topic.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import socket
import stat
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.args import non_negative, port, positive, seconds
from tmrctl.firmware.devices.base import DeviceError
from tmrctl.firmware.io import telemetry as tm
from tmrctl.host.log import schemas
from tmrctl.host.log.mcap_log import McapLog
from tmrctl.host.recorder import tap as recordtap
from tmrctl.host.recorder.storage import MIB, StorageGuard

_SEQ_MOD = 1 << 32
_TYPE_NAMES = {code: name.lower() for code, name in tm.RECORD_TYPES.items()}


LIVE_PORT = 8765  # Foxglove's default WebSocket port


class LiveView:
    """Serves messages to Foxglove over its WebSocket protocol (foxglove-sdk), on
    ``host:port`` (port 0: a free one; read ``port``). Raises ValueError if foxglove-sdk
    is not installed, OSError if the port cannot be bound."""

    def __init__(self, port: int = LIVE_PORT, host: str = "127.0.0.1",
                 name: str = "tmrctl record") -> None:
        try:
            import foxglove
        except ImportError:
            raise ValueError("--live needs foxglove-sdk (pip install foxglove-sdk)") from None
        self._fox = foxglove
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._ctx)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise OSError(f"live view: cannot serve on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self._server.port)
        self._channels: dict[str, Any] = {}
        self.published = 0
        self.errors = 0

    @property
    def url(self) -> str:
        """Where Foxglove connects."""
        return f"ws://{self.host}:{self.port}"

    def publish(self, topic: str, schema: str, t: float, msg: dict) -> None:
        """Offer one message (skipped cheaply while no client subscribes to ``topic``)."""
        ch = self._channels.get(topic)
        if ch is None:
            sch = self._fox.Schema(name=schema, encoding=schemas.SCHEMA_ENCODING,
                                   data=schemas.schema_bytes(schema))
            ch = self._channels[topic] = self._fox.Channel(
                topic, schema=sch, message_encoding=schemas.MESSAGE_ENCODING,
                context=self._ctx)
        if not ch.has_sinks():
            return
        try:
            ch.log(msg, log_time=round(t * 1e9))
            self.published += 1
        except Exception:  # noqa: BLE001 - the live view never stops the recording
            self.errors += 1

    def close(self) -> None:
        """Stop serving. Idempotent."""
        if self._server is not None:
            self._server.stop()
            self._server = None


class _TeeLog:
    """An McapLog whose writes also go to a LiveView (everything else is the log's)."""

    def __init__(self, log: McapLog, live: LiveView) -> None:
        self._log = log
        self._live = live

    def write(self, topic: str, schema: str, t: float, msg: dict,
              publish_t: float | None = None) -> None:
        self._log.write(topic, schema, t, msg, publish_t)
        self._live.publish(topic, schema, t, msg)

    def write_nulled(self, topic: str, schema: str, t: float, msg: dict) -> None:
        self._log.write_nulled(topic, schema, t, msg)
        self._live.publish(topic, schema, t, msg)

    def close(self) -> None:
        try:
            self._log.close()
        finally:
            self._live.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._log, name)


class Recorder:
    """Decodes telemetry datagrams and writes them to an McapLog.

    ``out``: a directory (a file ``tmrctl_<UTC time>.mcap`` is created in it) or a path
    ending in ``.mcap``. ``socket_path`` / ``udp``: where to receive (neither: feed
    datagrams yourself with handle()). ``metadata``: name -> {key: value} stored in every
    segment (the run's robot / controller / terrain config). ``live``: a LiveView that
    also serves every message written (closed with the recorder).
    """

    def __init__(
        self,
        out: str | os.PathLike,
        *,
        socket_path: str | None = None,
        udp: tuple[str, int] | None = None,
        rotate_bytes: int | None = None,
        metadata: dict[str, dict[str, Any]] | None = None,
        flush_interval_s: float = 1.0,
        frame_id: str = "world",
        live: LiveView | None = None,
        min_free_bytes: int = 0,
        keep_bytes: int = 0,
        status_fd: int | None = None,
        forward: tuple[str, int] | None = None,
    ) -> None:
        out = Path(out)
        if out.suffix != ".mcap":
            out.mkdir(parents=True, exist_ok=True)
            stem = time.strftime("tmrctl_%Y%m%d-%H%M%S", time.gmtime())
            out, n = out / f"{stem}.mcap", 1
            while out.exists():
                out, n = out.with_name(f"{stem}-{n}.mcap"), n + 1
        self.status_fd = status_fd
        self.stop_reason = ""  # why recording stopped before it was asked to ("": it was not)
        self.summary_written = False
        self.guard = StorageGuard(out.parent, min_free_bytes, keep_bytes)
        if keep_bytes:  # a quarter of the budget a segment: there is always one to delete
            quarter = max(64 * 1024, keep_bytes // 4)
            rotate_bytes = min(rotate_bytes or quarter, quarter)
        refused = self.guard.enforce([])
        if refused:
            raise OSError(refused)
        self.guard.reserve()
        self.frame_id = frame_id
        self.receiver: Any = None
        self.taps: recordtap.Taps | None = None
        self.subscribed = False
        if socket_path is not None and recordtap.is_live_socket(socket_path):
            # a recorder (the service's) owns this socket: attach as a second subscriber
            # instead of taking it away from it
            self.receiver = recordtap.Subscription(socket_path)
            self.subscribed = True
        elif socket_path is not None or udp is not None:
            self.receiver = tm.TelemetryReceiver(socket_path, udp)
            self.taps = recordtap.Taps(forward, metadata)
        source = socket_path if socket_path is not None else udp
        meta = {
            "tmrctl.recorder": {
                "source": str(source),
                "telemetry_version": str(tm.VERSION),
                "schema_version": str(schemas.SCHEMA_VERSION),
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "host": socket.gethostname(),
            }
        }
        meta.update(metadata or {})
        try:
            self.log = McapLog(
                out, metadata=meta, rotate_bytes=rotate_bytes, flush_interval_s=flush_interval_s
            )
        except OSError:
            self.guard.release()
            raise
        self.live = live
        if live is not None:
            self.log = _TeeLog(self.log, live)
        self.received = 0
        self.gaps = 0
        self.bad = 0
        self.restarts = 0
        self.skipped_before_start = 0  # seq of the first record (sent before we listened)
        self.datagrams = 0
        self.by_type: dict[str, int] = {name: 0 for name in _TYPE_NAMES.values()}
        self.last_error = ""
        self._next_seq: int | None = None
        self._sender_dropped = 0  # as reported by the current publisher session
        self._dropped_before = 0  # drops of earlier publisher sessions (restarts)
        self._last_t = 0.0
        self._stop = threading.Event()

    # ----------------------------------------------------------------- running

    @property
    def path(self) -> Path:
        """The first file of the log."""
        return self.log.paths[0]

    @property
    def sender_dropped(self) -> int:
        """Records the publisher(s) reported as dropped."""
        return self._dropped_before + self._sender_dropped

    def run(self, duration: float | None = None, poll_s: float = 0.1,
            wake_fd: int | None = None) -> None:
        """Receive and record until stop() (or ``duration`` seconds), then record what is
        still queued and close(). ``wake_fd``: readable when a signal came (the
        process's ``signal.set_wakeup_fd``), so that a SIGTERM's stop() is seen at once,
        not after the poll."""
        if self.receiver is None:
            raise ValueError("recorder has no socket to receive from")
        deadline = None if duration is None else time.monotonic() + duration
        next_check = time.monotonic() + 1.0
        segments = 1
        received = 0  # bytes received since the last check of the disk limits
        budget = self.guard.check_budget()
        self.say("recording", path=str(self.path))
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if now >= next_check or len(self.log.paths) != segments or received > budget:
                    # the disk limits: about once a second, at once on a new segment, and
                    # before a fast stream could have written half the room left
                    next_check, segments = now + 1.0, len(self.log.paths)
                    self.stop_reason = self.guard.enforce(self.log.paths)
                    if self.stop_reason:
                        break
                    received, budget = 0, self.guard.check_budget()
                got = self._receive(poll_s, wake_fd)
                if got is None:
                    self.log.maybe_flush()
                    continue
                received += len(got[0])
                self._dispatch(*got)
            if not self.stop_reason:
                self._drain()
        except OSError as exc:  # the disk filled up (ENOSPC) or went away
            self.stop_reason = f"write error: {exc}"
        finally:
            self.close()
            if self.stop_reason:
                self.say("stopped", reason=self.stop_reason, summary=self.summary_written)
            else:
                self.say("done", summary=self.summary_written)

    def _receive(self, timeout: float, wake_fd: int | None) -> tuple[bytes, Any] | None:
        """The next datagram, or None after ``timeout`` s or when ``wake_fd`` is readable."""
        if wake_fd is None or not hasattr(self.receiver, "fileno"):  # a subscription
            return self.receiver.recv_from(timeout=timeout)
        ready, _, _ = select.select([self.receiver, wake_fd], [], [], timeout)
        if wake_fd in ready:
            try:
                os.read(wake_fd, 512)
            except OSError:  # BlockingIOError: emptied already
                pass
        return self.receiver.recv_from(timeout=0.0) if self.receiver in ready else None

    def say(self, state: str, **fields: Any) -> None:
        """One JSON status line on ``status_fd`` (the service's monitor), if any."""
        if self.status_fd is None:
            return
        line = json.dumps({"state": state, **fields}, default=str) + "\n"
        try:
            os.write(self.status_fd, line.encode())
        except OSError:  # nobody listens any more (the service is gone)
            self.status_fd = None

    def _drain(self, limit_s: float = 1.0) -> None:
        """Record what is already queued on the socket (on stop), for at most limit_s."""
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            got = self.receiver.recv_from(timeout=0.0)
            if got is None:
                return
            self._dispatch(*got)

    def _dispatch(self, data: bytes, addr: Any) -> None:
        """A received datagram: the forwarded config, a subscription, or telemetry
        (recorded, then forwarded to the taps)."""
        if data.startswith(recordtap.META):
            self.add_remote_metadata(data)
        elif self.taps is None or not self.taps.control(data, addr):
            self.handle(data)
            if self.taps is not None:
                self.taps.send(data)

    def add_remote_metadata(self, data: bytes) -> None:
        """The config the sending recorder forwards (META datagram): stored once as this
        log's metadata (in every later segment too), unless it was given already."""
        for name, rec in recordtap.parse_meta(data).items():
            if name not in self.log.metadata:
                self.log.metadata[name] = rec
                self.log.add_metadata(name, rec)

    def stop(self) -> None:
        """Ask run() to finish (safe from a signal handler or another thread)."""
        self._stop.set()

    def handle(self, datagram: bytes) -> None:
        """Decode one datagram (one or several records) and write its records."""
        self.datagrams += 1
        offset = 0
        while offset < len(datagram):
            try:
                rtype, seq, fields = tm.decode(datagram, offset)
            except tm.DecodeError as exc:
                self.bad += 1
                self.last_error = str(exc)
                return  # the rest of the datagram cannot be framed
            offset += fields["length"]
            self._account(seq, fields["sender_dropped"])
            self.received += 1
            self.by_type[_TYPE_NAMES[rtype]] += 1
            try:
                self._write(rtype, seq, fields)
            except (ValueError, KeyError, TypeError) as exc:
                self.bad += 1
                self.last_error = f"{_TYPE_NAMES[rtype]} seq {seq}: {exc}"

    def stats(self) -> dict[str, Any]:
        """The accounting so far (see the module docstring)."""
        return {
            "t": self._last_t,
            "received": self.received,
            "gaps": self.gaps,
            "sender_dropped": self.sender_dropped,
            "bad": self.bad,
            "restarts": self.restarts,
            "skipped_before_start": self.skipped_before_start,
            "datagrams": self.datagrams,
            "by_type": dict(self.by_type),
        }

    def close(self) -> None:
        """Write the final /recorder stats, finish the MCAP, close the socket. Idempotent.

        After a write error the summary goes into the room the reserve file leaves; if
        even that is refused the log is closed as it is (``summary_written`` False)."""
        if self.log.closed:
            return
        stats = self.stats()
        try:
            try:
                self.log.write("/recorder", "tmrctl.RecorderStats", self._last_t, stats)
            except OSError:
                pass  # staged all the same; the close below writes it or says why not
            summary = {k: v for k, v in stats.items() if k != "by_type"}
            summary.update({f"by_type.{k}": v for k, v in stats["by_type"].items()})
            summary["last_error"] = self.last_error
            summary["stopped_by"] = self.stop_reason
            summary["files"] = [p.name for p in self.log.paths]
            summary["retention_deleted"] = len(self.guard.deleted)
            self.log.add_metadata("tmrctl.recorder.summary", summary)
        finally:
            self._close_log()
            self.guard.release()
            if self.receiver is not None:
                self.receiver.close()
            if self.taps is not None:
                self.taps.close()

    def _close_log(self) -> None:
        try:
            self.log.close()
        except OSError as exc:
            if not self.stop_reason:
                self.stop_reason = f"write error: {exc}"
            self.guard.release()  # room for the summary and footer
            try:
                self.log.close()
            except OSError as again:
                self.log.abandon()
                self.stop_reason += f"; log closed without its summary ({again})"
                return
        self.summary_written = True

    # ---------------------------------------------------------------- internals

    def _account(self, seq: int, sender_dropped: int) -> None:
        expected = self._next_seq
        if expected is not None and seq != expected:
            ahead = (seq - expected) % _SEQ_MOD
            if ahead < _SEQ_MOD // 2 and sender_dropped >= self._sender_dropped:
                self.gaps += ahead
            else:  # the publisher restarted (or the stream went backwards)
                self.restarts += 1
                self._dropped_before += self._sender_dropped
        elif expected is None:
            self.skipped_before_start = seq  # sent before we listened: not a transit loss
        self._next_seq = (seq + 1) % _SEQ_MOD
        self._sender_dropped = sender_dropped

    def _write(self, rtype: int, seq: int, f: dict[str, Any]) -> None:
        t = f["t"]
        if not (math.isfinite(t) and t >= 0.0):
            raise ValueError(f"time {t!r} is not a finite non-negative number")
        self._last_t = max(self._last_t, t)
        put = self.log.write_nulled  # its numbers are decoded telemetry, NaN already null
        if rtype == tm.TICK:
            put("/tick", "tmrctl.Tick", t, _tick_message(seq, f))
            if math.isfinite(f["x"]) and math.isfinite(f["y"]) and math.isfinite(f["phi"]):
                pose = schemas.pose_in_frame(t, f["x"], f["y"], f["phi"], self.frame_id)
                put("/pose", "foxglove.PoseInFrame", t, pose)
            if math.isfinite(f["x_d"]) and math.isfinite(f["y_d"]) and math.isfinite(f["phi_d"]):
                ref = schemas.pose_in_frame(t, f["x_d"], f["y_d"], f["phi_d"], self.frame_id)
                put("/reference_pose", "foxglove.PoseInFrame", t, ref)
            xt, yt, pt = f["x_true"], f["y_true"], f["phi_true"]
            if math.isfinite(xt) and math.isfinite(yt) and math.isfinite(pt):
                true = schemas.pose_in_frame(t, xt, yt, pt, self.frame_id)
                put("/true_pose", "foxglove.PoseInFrame", t, true)
        elif rtype == tm.INPUT:
            msg = {k: _json_number(f[k]) for k in tm.INPUT_FIELDS}
            for k in ("fix", "running", "start"):
                msg[k] = bool(f[k])
            msg["ideal"] = False
            for k in ("x", "y", "phi", "w_l", "w_r", "v_x", "w"):
                msg[k] = 0.0
            put("/input", "tmrctl.StepInput", t, msg)
        elif rtype == tm.TIMING:
            msg = {k: _json_number(f[k]) for k in tm.TIMING_FIELDS}
            msg["t"] = t
            put("/timing", "tmrctl.Timing", t, msg)
        elif rtype == tm.EVENT:
            msg = {k: f[k] for k in tm.EVENT_FIELDS}
            put("/events", "tmrctl.Event", t, msg)
            text = f["kind"]
            if f["from"] or f["to"]:
                text += f" {f['from']} -> {f['to']}"
            if f["reason"]:
                text += f": {f['reason']}"
            put("/log", "foxglove.Log", t, schemas.log_message(t, f["level"], text))
        elif rtype == tm.RAW:
            self._write_raw(t, f)

    def _write_raw(self, t: float, f: dict[str, Any]) -> None:
        direction = "tx" if f["flags"] & tm.RAW_TX else "rx"
        channel = f["channel"]
        data: bytes = f["data"]
        if channel == tm.RAW_PLC:
            msg = {"t": t, "direction": direction, "address": f["aux"], "data": data.hex(),
                   "truncated": bool(f["flags"] & tm.RAW_TRUNCATED)}  # fmt: skip
            self.log.write_nulled("/raw/plc", "tmrctl.RawPlc", t, msg)
        elif channel == tm.RAW_CAN:
            msg = {"t": t, "direction": direction, "id": f["aux"], "data": data.hex()}
            self.log.write_nulled("/raw/can", "tmrctl.RawCan", t, msg)
        elif channel == tm.RAW_NMEA:
            sentence = data.decode("ascii", "replace").rstrip("\r\n")
            msg = {"t": t, "direction": direction, "sentence": sentence}
            self.log.write_nulled("/raw/nmea", "tmrctl.RawNmea", t, msg)
        else:
            raise ValueError(f"unknown raw channel {channel}")


def _json_number(value: float) -> float | int | None:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _tick_message(seq: int, f: dict[str, Any]) -> dict[str, Any]:
    msg: dict[str, Any] = {"seq": seq}
    for name in tm.TICK_FIELDS:
        value = f[name]
        if name in tm.TICK_OPTIONAL:
            if math.isfinite(value):
                msg[name] = value
        else:
            msg[name] = _json_number(value)
    return msg


# ---------------------------------------------------------------------- CLI


def _say_fd(fd: int | None, state: str, reason: str) -> None:
    """A status line on ``fd`` from before a Recorder exists."""
    if fd is not None:
        try:
            os.write(fd, (json.dumps({"state": state, "reason": reason}) + "\n").encode())
        except OSError:
            pass


def _udp_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host or "127.0.0.1", int(port)


def _load_metadata(path: str) -> dict[str, dict[str, Any]]:
    """A JSON object of name -> object (each one MCAP metadata record); other top-level
    values are gathered in a record named "config"."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{path}: not a JSON file ({type(e).__name__})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    records = {k: v for k, v in data.items() if isinstance(v, dict)}
    rest = {k: v for k, v in data.items() if not isinstance(v, dict)}
    if rest:
        records.setdefault("config", {}).update(rest)
    return records


def build_parser() -> argparse.ArgumentParser:
    """The ``tmrctl record`` argument parser."""
    p = cliargs.ArgumentParser(prog="tmrctl record", description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--socket", metavar="PATH", help="Unix datagram socket to bind (one a "
                     "recorder already owns, e.g. the service's: attach to it as a second "
                     "subscriber, leaving it in place)")
    src.add_argument("--udp", metavar="HOST:PORT", type=_udp_address, help="UDP address to bind")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory (or FILE.mcap)")
    p.add_argument("--forward", metavar="HOST:PORT", type=_udp_address,
                   help="also forward the stream (and the config) over UDP to HOST:PORT")
    p.add_argument("--rotate-mb", type=positive, metavar="N", help="start a new file every N MiB")
    p.add_argument("--metadata", metavar="FILE.json", help="run config to store as metadata")
    p.add_argument("--flush-s", type=seconds, default=1.0, help="flush interval, s (default 1)")
    p.add_argument("--duration", type=seconds, help="stop after this many seconds")
    p.add_argument("--min-free-mb", type=non_negative, default=0.0, metavar="N",
                   help="keep N MiB of the disk free: close the log and stop below it")
    p.add_argument("--keep-mb", type=non_negative, default=0.0, metavar="N",
                   help="delete the oldest logs of the directory beyond N MiB in all")
    p.add_argument("--status-fd", type=int, metavar="FD",
                   help="write JSON status lines (recording, stopped + reason) to FD")
    p.add_argument("--live", type=port, nargs="?", const=LIVE_PORT, metavar="PORT",
                   help="also serve the stream to Foxglove on ws://127.0.0.1:PORT "
                   f"(default {LIVE_PORT}; 0: a free port); needs foxglove-sdk")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tmrctl record``; returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.status_fd is not None:
        try:
            mode = os.fstat(args.status_fd).st_mode
        except (OSError, OverflowError, ValueError):
            print(f"tmrctl record: error: --status-fd {args.status_fd}: not an open file "
                  "descriptor", file=sys.stderr)
            return 2
        if args.status_fd <= 2 or stat.S_ISDIR(mode):
            print(f"tmrctl record: error: --status-fd {args.status_fd}: must be a pipe or "
                  "file opened for it, not stdin/stdout/stderr or a directory",
                  file=sys.stderr)
            return 2
    try:
        metadata = _load_metadata(args.metadata) if args.metadata else None
        rotate = None if args.rotate_mb is None else max(1, int(args.rotate_mb * 1024 * 1024))
        live = LiveView(args.live) if args.live is not None else None
        rec = Recorder(
            args.out,
            socket_path=args.socket,
            udp=args.udp,
            rotate_bytes=rotate,
            metadata=metadata,
            flush_interval_s=args.flush_s,
            live=live,
            min_free_bytes=int(args.min_free_mb * MIB),
            keep_bytes=int(args.keep_mb * MIB),
            status_fd=args.status_fd,
            forward=args.forward,
        )
    except (OSError, ValueError, RecursionError, DeviceError) as exc:  # usage: nothing recorded
        if "live" in locals() and live is not None:
            live.close()
        _say_fd(args.status_fd, "stopped", str(exc))
        msg = f"{exc.filename}: {exc.strerror}" if isinstance(exc, OSError) and \
            exc.filename and exc.strerror else str(exc)
        print(f"tmrctl record: error: {msg}", file=sys.stderr)
        return 2

    def on_signal(signum: int, frame: object) -> None:
        rec.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    wake_r, wake_w = os.pipe()  # readable when a signal came: the loop sees stop() at once
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
    addr = rec.receiver.address
    where = f"udp {addr[0]}:{addr[1]}" if isinstance(addr, tuple) else f"unix {addr}"
    if rec.subscribed:
        where = f"the recorder of {args.socket} (attached as a second subscriber)"
    print(f"recording {where} -> {rec.path}", flush=True)
    if rec.live is not None:
        print(f"live: {rec.live.url} (Foxglove: Open connection, Foxglove WebSocket)",
              flush=True)
    try:
        rec.run(duration=args.duration, wake_fd=wake_r)
    except OSError as exc:  # the socket went away: the log is closed, say so
        print(f"tmrctl record: stopped by {exc}", file=sys.stderr)
        return 1
    if rec.stop_reason:
        print(f"tmrctl record: stopped: {rec.stop_reason}; "
              f"{'log closed with its summary' if rec.summary_written else 'log cut'}"
              f" -> {', '.join(map(str, rec.log.paths))}", file=sys.stderr)
        return 1
    s = rec.stats()
    print(
        f"done: {s['received']} records, {s['sender_dropped']} dropped by sender, "
        f"{s['gaps']} lost in transit, {s['bad']} bad -> "
        + ", ".join(str(p) for p in rec.log.paths if p.exists())
        + (f" ({len(rec.guard.deleted)} oldest deleted by --keep-mb)" if rec.guard.deleted
           else ""),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
