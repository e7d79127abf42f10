"""Operator control socket: a non-blocking Unix-domain server polled by the control loop.

The server owns no thread. The loop calls :meth:`ControlSocketServer.poll` every tick (or
every few ticks); a poll never blocks, does at most ``max_requests_per_poll`` requests and
stops starting new work once ``max_work_s`` is spent (one request is always served if
one is waiting, so a stalled VM cannot starve the socket). Each client has a bounded input
buffer (``max_line`` bytes per line) and the number of clients is bounded
(``max_clients``). Each client has ``line_timeout_s`` to complete a line from its first
byte (a byte does not reset it, so a slow drip cannot hold a slot), and when all slots
are taken the client idle the longest (no complete line for the longest time, nothing
being served) is evicted, so that a new operator connection always gets an answer.

Protocol, version 1
-------------------
Transport: ``SOCK_STREAM`` on a Unix-domain socket (default file mode 0660: the owner and
the service's group may connect). Requests and replies are UTF-8 JSON objects, one per
line (``\\n``-terminated; a trailing ``\\r`` is ignored, blank lines are ignored). A client
may send several requests on one connection; replies come back in order, one line each.

Request fields:

``cmd`` (string, required)
    ``"status"``, ``"arm"``, ``"disarm"``, ``"reset"``, ``"start"``, ``"stop"`` or
    ``"commission"``.
``task`` (string, required for ``commission``): ``"jog"``, ``"encoders"``, ``"torque"``
    or ``"report"``; a jog takes ``speed`` (m/s) and ``yaw_rate`` (rad/s), or ``left``
    and ``right`` track speeds (m/s), and must be sent again within the deadman time.
``trajectory`` (string, required for ``start`` and only valid there)
    A built-in name (``"figure8"``, ``"circle"``, ``"line"``) or an absolute path of a CSV
    file (``"/path/to/file.csv"``). Which names exist is the service's business.
``approach`` (boolean, optional, only for ``start``)
    First drive a slow, smooth path from the robot's pose to the trajectory's start.
``id`` (any JSON value, optional)
    Echoed unchanged in the reply (``null`` when absent).
``v`` (integer, optional)
    Protocol version; when given it must be 1.

Any other field is an error. Replies::

    {"ok": true,  "id": ..., "message": "armed"}              a command that was accepted
    {"ok": true,  "id": ..., "status": {...}}                  status
    {"ok": false, "id": ..., "error": "why, in words"}          refused or malformed

Errors name the problem: malformed JSON (with the column), not UTF-8, not an object,
missing/unknown ``cmd``, a missing field, an unknown field, a wrong type, a handler
exception (``internal error ...``: it never propagates into the loop). A line longer than
``max_line`` bytes gets an error reply and the connection is closed. A client that stays
silent for ``idle_timeout_s``, or that leaves a line incomplete for ``line_timeout_s``
from its first byte, is sent an error and closed. A new connection beyond
``max_clients`` evicts the longest-idle client (which is sent ``evicted ...``); only when
every client is being served does it get ``{"ok": false, "error": "too many clients
..."}`` and is closed.
Non-finite floats in a reply are written as ``null``.

Example::

    $ echo '{"cmd": "start", "trajectory": "figure8", "id": 7}' | nc -UN /run/tmrctl/ctl.sock
    {"ok":true,"id":7,"message":"running"}

The handler is ``handler(cmd: str, args: dict) -> dict``, supplied by the service. ``args``
holds the request's fields other than ``cmd``, ``id`` and ``v`` (so ``{"trajectory":
...}`` for start, ``{}`` otherwise). The returned dict is merged into the reply; ``ok``
defaults to true; a reply with ``ok`` false and no ``error`` gets its ``message`` (or
"refused") as the error.
"""

from __future__ import annotations

import errno
import json
import math
import os
import selectors
import socket
import stat
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from tmrctl.firmware.devices.base import DeviceError

__all__ = [
    "COMMANDS",
    "PROTOCOL_VERSION",
    "ControlSocketServer",
    "RequestError",
    "encode_reply",
    "parse_request",
]

PROTOCOL_VERSION = 1
COMMANDS = ("status", "arm", "disarm", "reset", "start", "stop", "commission")
_ENVELOPE = ("cmd", "id", "v")
_ARGS: dict[str, tuple[str, ...]] = {
    "status": (),
    "arm": (),
    "disarm": (),
    "reset": (),
    "start": ("trajectory", "approach"),
    "stop": (),
    "commission": ("task", "speed", "yaw_rate", "left", "right"),
}
COMMISSION_TASKS = ("jog", "encoders", "torque", "report")
_MAX_TRAJECTORY_CHARS = 1024
_SUN_PATH_MAX = 107  # bytes, without the terminating NUL

Handler = Callable[[str, dict[str, Any]], dict[str, Any]]


class RequestError(ValueError):
    """A request line that cannot be served; ``args[0]`` says why, ``req_id`` is echoed."""

    def __init__(self, message: str, req_id: Any = None) -> None:
        super().__init__(message)
        self.req_id = req_id


def parse_request(line: bytes) -> tuple[str, dict[str, Any], Any]:
    """Decode and validate one request line; returns (cmd, args, id).

    Raises :class:`RequestError` naming the problem.
    """
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(f"request is not valid UTF-8 (byte {exc.start})") from None
    try:
        req = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"malformed JSON: {exc.msg} at column {exc.colno}") from None
    except RecursionError:
        raise RequestError("malformed JSON: nested too deeply") from None
    if not isinstance(req, dict):
        raise RequestError(f"request must be a JSON object, got {type(req).__name__}")
    req_id = req.get("id")
    if "v" in req and (req["v"] != PROTOCOL_VERSION or isinstance(req["v"], bool)):
        raise RequestError(
            f"unsupported protocol version {repr(req['v'])[:40]}; this server speaks "
            f"{PROTOCOL_VERSION}",
            req_id,
        )
    if "cmd" not in req:
        raise RequestError("missing field 'cmd'", req_id)
    cmd = req["cmd"]
    if not isinstance(cmd, str):
        raise RequestError(f"field 'cmd' must be a string, got {type(cmd).__name__}", req_id)
    if cmd not in _ARGS:
        raise RequestError(
            f"unknown cmd {cmd[:40]!r}; expected one of {', '.join(COMMANDS)}", req_id
        )
    allowed = _ARGS[cmd]
    for key in req:
        if key not in _ENVELOPE and key not in allowed:
            where = ("only valid for start" if key in ("trajectory", "approach")
                     else "unknown field")
            raise RequestError(f"field {key[:40]!r} is {where} (cmd {cmd!r})", req_id)
    args: dict[str, Any] = {}
    if cmd == "start":
        if "trajectory" not in req:
            raise RequestError("missing field 'trajectory' for start", req_id)
        traj = req["trajectory"]
        if not isinstance(traj, str):
            raise RequestError(
                f"field 'trajectory' must be a string, got {type(traj).__name__}", req_id
            )
        if not traj or len(traj) > _MAX_TRAJECTORY_CHARS or "\x00" in traj:
            raise RequestError(
                f"field 'trajectory' must be 1..{_MAX_TRAJECTORY_CHARS} characters, no NUL",
                req_id,
            )
        if "/" in traj and not traj.startswith("/"):
            raise RequestError(
                "field 'trajectory' must be a built-in name or an absolute path", req_id
            )
        args["trajectory"] = traj
        if "approach" in req:
            if not isinstance(req["approach"], bool):
                raise RequestError("field 'approach' must be true or false", req_id)
            args["approach"] = req["approach"]
    if cmd == "commission":
        task = req.get("task")
        if task not in COMMISSION_TASKS:
            raise RequestError(f"field 'task' must be one of {', '.join(COMMISSION_TASKS)}",
                               req_id)
        args["task"] = task
        for key in ("speed", "yaw_rate", "left", "right"):
            if key in req:
                v = req[key]
                if isinstance(v, bool) or not isinstance(v, int | float) \
                        or not math.isfinite(v):
                    raise RequestError(f"field {key!r} must be a finite number", req_id)
                args[key] = float(v)
    return cmd, args, req_id


def _finite(obj: Any) -> Any:
    """A copy of obj with non-finite floats replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def encode_reply(reply: dict[str, Any]) -> bytes:
    """One reply line: compact JSON, non-finite floats as null. May raise TypeError."""
    try:
        text = json.dumps(reply, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(reply), separators=(",", ":"), allow_nan=False)
    return text.encode("utf-8") + b"\n"


def _error_line(message: str, req_id: Any = None) -> bytes:
    try:
        return encode_reply({"ok": False, "id": req_id, "error": message})
    except (TypeError, ValueError):
        return encode_reply({"ok": False, "id": None, "error": message})


class _Client:
    __slots__ = ("sock", "inbuf", "outbuf", "last_active", "eof", "queued", "events",
                 "line_t0", "last_line")

    def __init__(self, sock: socket.socket, now: float) -> None:
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.last_active = now
        self.line_t0 = now  # first byte of the line now in inbuf
        self.last_line = now  # connect, or the last complete line (eviction order)
        self.eof = False  # the peer shut down its sending side
        self.queued = False  # in the server's queue of clients with complete lines
        self.events = selectors.EVENT_READ


class ControlSocketServer:
    """Non-blocking Unix-domain ``SOCK_STREAM`` server of the line-JSON protocol above.

    ``handler(cmd, args) -> dict`` serves the validated requests. The socket file is
    created at ``path`` with ``mode`` (chmod after bind); a stale socket file (nobody
    listening) is removed first; any other existing file is left alone (DeviceError).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        mode: int = 0o660,
        *,
        handler: Handler,
        max_clients: int = 8,
        max_line: int = 4096,
        max_requests_per_poll: int = 4,
        idle_timeout_s: float = 30.0,
        line_timeout_s: float = 5.0,
        max_outbuf: int = 65536,
        backlog: int = 16,
    ) -> None:
        if not callable(handler):
            raise DeviceError(f"control socket handler must be callable, got {handler!r}")
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode <= 0o777:
            raise DeviceError(f"control socket mode must be an int in 0..0o777, got {mode!r}")
        for name, value in (
            ("max_clients", max_clients),
            ("max_line", max_line),
            ("max_requests_per_poll", max_requests_per_poll),
            ("max_outbuf", max_outbuf),
            ("backlog", backlog),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise DeviceError(f"control socket {name} must be an int >= 1, got {value!r}")
        if not (idle_timeout_s > 0.0):
            raise DeviceError(f"control socket idle_timeout_s must be > 0, got {idle_timeout_s!r}")
        if not (0.0 < line_timeout_s < math.inf):
            raise DeviceError(f"control socket line_timeout_s must be > 0, got {line_timeout_s!r}")
        self.path = os.fspath(path)
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            raise DeviceError(
                f"control socket path is longer than {_SUN_PATH_MAX} bytes: {self.path!r}"
            )
        self.mode = mode
        self.handler = handler
        self.max_clients = max_clients
        self.max_line = max_line
        self.max_requests_per_poll = max_requests_per_poll
        self.idle_timeout_s = float(idle_timeout_s)
        self.line_timeout_s = float(line_timeout_s)
        self.max_outbuf = max_outbuf
        # counters
        self.accepted = 0
        self.rejected_clients = 0
        self.requests = 0
        self.error_replies = 0
        self.handler_errors = 0
        self.dropped_oversize = 0
        self.dropped_idle = 0
        self.dropped_line_timeout = 0
        self.evicted = 0
        self.dropped_partial = 0
        self.dropped_slow = 0
        self.dropped_broken = 0
        self.poll_errors = 0
        self.last_error = ""
        self._clients: dict[int, _Client] = {}
        self._queue: deque[_Client] = deque()
        self._next_idle_scan = 0.0
        self._closed = False
        self._sel = selectors.DefaultSelector()
        self._listener = self._bind(backlog)
        st = os.lstat(self.path)
        self._file_id = (st.st_dev, st.st_ino)
        self._sel.register(self._listener, selectors.EVENT_READ, None)

    # ---------------------------------------------------------------- set-up
    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise DeviceError(f"control socket path {self.path!r}: {exc.strerror}") from None
        if not stat.S_ISSOCK(st.st_mode):
            raise DeviceError(
                f"control socket path {self.path!r} exists and is not a socket; "
                "refusing to remove it"
            )
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.2)
        try:
            probe.connect(self.path)
        except (ConnectionRefusedError, FileNotFoundError):
            pass  # stale: nobody listening
        except OSError as exc:
            if exc.errno not in (errno.ECONNREFUSED, errno.ENOENT, errno.EAGAIN):
                raise DeviceError(
                    f"control socket path {self.path!r}: cannot probe it: {exc}"
                ) from None
        else:
            raise DeviceError(f"another server is listening on {self.path!r}")
        finally:
            probe.close()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise DeviceError(
                f"cannot remove stale control socket {self.path!r}: {exc.strerror}"
            ) from None

    def _bind(self, backlog: int) -> socket.socket:
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(self.path)
        except OSError as exc:
            sock.close()
            raise DeviceError(f"cannot bind control socket {self.path!r}: {exc.strerror}") from None
        try:
            os.chmod(self.path, self.mode)
            sock.listen(backlog)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            try:
                os.unlink(self.path)
            except OSError:
                pass
            raise DeviceError(f"cannot set up control socket {self.path!r}: {exc}") from None
        return sock

    # ---------------------------------------------------------------- polling
    @property
    def client_count(self) -> int:
        """Connected clients."""
        return len(self._clients)

    def fileno(self) -> int:
        """The selector's fd (readable when the socket has work), for an outer poll."""
        return self._sel.fileno()

    def poll(self, max_work_s: float = 0.0002) -> int:
        """Serve what is ready without blocking; returns the number of lines handled."""
        if self._closed:
            return 0
        try:
            return self._poll(max_work_s)
        except Exception as exc:  # never raise into the loop
            self.poll_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return 0

    def _poll(self, max_work_s: float) -> int:
        now = time.perf_counter()
        deadline = now + max_work_s
        events = self._sel.select(0)
        for key, mask in events:
            client = key.data
            if client is None:
                self._accept(now)
                continue
            if client.sock.fileno() < 0:
                continue
            if mask & selectors.EVENT_WRITE:
                self._flush(client)
            if mask & selectors.EVENT_READ and client.sock.fileno() >= 0:
                self._read(client, now)
        served = 0
        queue = self._queue
        budget = self.max_requests_per_poll
        while queue and served < budget:
            if served and time.perf_counter() > deadline:
                break
            client = queue.popleft()
            client.queued = False
            if client.sock.fileno() < 0:
                continue
            served += self._serve_one(client)
            if client.sock.fileno() >= 0:
                self._after_serve(client)
        if now >= self._next_idle_scan:
            self._next_idle_scan = now + min(0.1, self.idle_timeout_s / 4.0,
                                             self.line_timeout_s / 4.0)
            self._drop_idle(now)
        return served

    def _accept(self, now: float) -> None:
        for _ in range(2):
            try:
                sock, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE and friends: count, keep serving
                self.poll_errors += 1
                self.last_error = f"accept: {exc}"
                return
            sock.setblocking(False)
            if len(self._clients) >= self.max_clients and not self._evict_one():
                self.rejected_clients += 1
                self._send_now(sock, _error_line(f"too many clients (max {self.max_clients})"))
                sock.close()
                continue
            client = _Client(sock, now)
            self._clients[sock.fileno()] = client
            self._sel.register(sock, selectors.EVENT_READ, client)
            self.accepted += 1

    def _evict_one(self) -> bool:
        """Close the client idle the longest (nothing queued or pending for it); False if
        every client is being served."""
        idle = [c for c in self._clients.values() if not c.queued and not c.outbuf]
        if not idle:
            return False
        oldest = min(idle, key=lambda c: c.last_line)
        self.evicted += 1
        self._reply_and_close(oldest, _error_line(
            f"evicted: the server is full (max {self.max_clients} clients) and this "
            "connection was idle the longest"))
        return True

    def _read(self, client: _Client, now: float) -> None:
        try:
            data = client.sock.recv(self.max_line + 1)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.dropped_broken += 1
            self._drop(client)
            return
        if not data:
            client.eof = True
            if client.inbuf and b"\n" not in client.inbuf:
                self.dropped_partial += 1
                self._reply_and_close(client, _error_line("connection closed mid-line"))
                return
            self._after_serve(client)
            return
        client.last_active = now
        buf = client.inbuf
        if not buf:
            client.line_t0 = now  # the deadline of this line runs from its first byte
        buf += data
        nl = buf.find(b"\n")
        if nl < 0:
            if len(buf) > self.max_line:
                self._oversize(client)
            return
        if nl > self.max_line:
            self._oversize(client)
            return
        self._enqueue(client)

    def _oversize(self, client: _Client) -> None:
        self.dropped_oversize += 1
        self._reply_and_close(
            client, _error_line(f"request line longer than {self.max_line} bytes; closing")
        )

    def _enqueue(self, client: _Client) -> None:
        if not client.queued:
            client.queued = True
            self._queue.append(client)
        self._set_events(client)

    def _serve_one(self, client: _Client) -> int:
        """Consume one line of the client's input; returns 1 if a line was consumed."""
        buf = client.inbuf
        nl = buf.find(b"\n")
        if nl < 0:
            return 0
        if nl > self.max_line:
            self._oversize(client)
            return 1
        line = bytes(buf[:nl])
        del buf[: nl + 1]
        if line.endswith(b"\r"):
            line = line[:-1]
        if not line.strip():
            return 1  # blank lines are ignored but count as work
        self.requests += 1
        client.outbuf += self._handle_line(line)
        client.last_active = client.last_line = client.line_t0 = time.perf_counter()
        self._flush(client)
        return 1

    def _after_serve(self, client: _Client) -> None:
        """Re-queue a client with more complete lines; close a finished half-closed one."""
        if len(client.outbuf) > self.max_outbuf:
            self.dropped_slow += 1
            self._drop(client)
            return
        if b"\n" in client.inbuf:
            if len(client.outbuf) <= self.max_line * 4:
                self._enqueue(client)
            else:
                self._set_events(client)  # wait for the peer to read; WRITE re-queues
            return
        if client.eof:
            if client.inbuf:
                self.dropped_partial += 1
                self._reply_and_close(client, _error_line("connection closed mid-line"))
            elif not client.outbuf:
                self._drop(client)
            else:
                self._set_events(client)
            return
        self._set_events(client)

    def _handle_line(self, line: bytes) -> bytes:
        try:
            cmd, args, req_id = parse_request(line)
        except RequestError as exc:
            self.error_replies += 1
            return _error_line(str(exc), exc.req_id)
        try:
            result = self.handler(cmd, args)
        except Exception as exc:
            self.handler_errors += 1
            self.error_replies += 1
            return _error_line(f"internal error in {cmd!r}: {type(exc).__name__}: {exc}", req_id)
        if not isinstance(result, dict):
            self.handler_errors += 1
            self.error_replies += 1
            return _error_line(
                f"internal error in {cmd!r}: handler returned {type(result).__name__}, "
                "not an object",
                req_id,
            )
        reply: dict[str, Any] = {"ok": True, "id": req_id}
        reply.update(result)
        reply["id"] = req_id
        if not isinstance(reply["ok"], bool):
            reply["ok"] = bool(reply["ok"])
        if not reply["ok"]:
            self.error_replies += 1
            if "error" not in reply:
                reply["error"] = str(reply.get("message", "refused"))
        try:
            return encode_reply(reply)
        except (TypeError, ValueError, RecursionError) as exc:
            self.handler_errors += 1
            return _error_line(f"internal error in {cmd!r}: reply not JSON: {exc}", req_id)

    # ---------------------------------------------------------------- output
    def _send_now(self, sock: socket.socket, data: bytes) -> int:
        try:
            return sock.send(data, socket.MSG_NOSIGNAL)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            return -1

    def _flush(self, client: _Client) -> None:
        if client.outbuf:
            sent = self._send_now(client.sock, client.outbuf)
            if sent < 0:
                self.dropped_broken += 1
                self._drop(client)
                return
            if sent:
                del client.outbuf[:sent]
        if not client.outbuf:
            if client.eof and not client.inbuf:
                self._drop(client)
                return
            if b"\n" in client.inbuf and not client.queued:
                self._enqueue(client)
                return
        self._set_events(client)

    def _set_events(self, client: _Client) -> None:
        """Register the client for what it waits for: READ unless queued or at EOF,
        WRITE while output is pending; unregistered while it waits for nothing."""
        sock = client.sock
        if sock.fileno() < 0:
            return
        events = 0
        if not client.queued and not client.eof:
            events |= selectors.EVENT_READ
        if client.outbuf:
            events |= selectors.EVENT_WRITE
        old = client.events
        if events == old:
            return
        if old == 0:
            self._sel.register(sock, events, client)
        elif events == 0:
            self._sel.unregister(sock)
        else:
            self._sel.modify(sock, events, client)
        client.events = events

    def _reply_and_close(self, client: _Client, line: bytes) -> None:
        self.error_replies += 1
        self._send_now(client.sock, bytes(client.outbuf) + line)
        self._drop(client, drain=True)

    def _drop(self, client: _Client, drain: bool = False) -> None:
        sock = client.sock
        fd = sock.fileno()
        if fd < 0:
            return
        self._clients.pop(fd, None)
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        if drain:  # discard what the peer already sent so it sees EOF, not ECONNRESET
            try:
                sock.recv(65536)
            except OSError:
                pass
        sock.close()
        client.inbuf.clear()
        client.outbuf.clear()

    def _drop_idle(self, now: float) -> None:
        limit = self.idle_timeout_s
        line_limit = self.line_timeout_s
        for client in list(self._clients.values()):
            if client.inbuf and not client.queued and now - client.line_t0 > line_limit:
                self.dropped_line_timeout += 1
                self._reply_and_close(client, _error_line(
                    f"request line not completed within {line_limit:g} s; closing"))
            elif now - client.last_active > limit:
                self.dropped_idle += 1
                self._reply_and_close(
                    client, _error_line(f"idle for more than {limit:g} s; closing")
                )

    # ---------------------------------------------------------------- teardown
    def close(self) -> None:
        """Close every client and the listener; remove the socket file if still ours."""
        if self._closed:
            return
        self._closed = True
        for client in list(self._clients.values()):
            self._drop(client)
        self._queue.clear()
        try:
            self._sel.unregister(self._listener)
        except (KeyError, ValueError):
            pass
        self._listener.close()
        self._sel.close()
        try:
            st = os.lstat(self.path)
            if (st.st_dev, st.st_ino) == self._file_id:
                os.unlink(self.path)
        except OSError:
            pass

    def stats(self) -> dict[str, Any]:
        """Counters, for the service's status and metrics."""
        return {
            "clients": len(self._clients),
            "accepted": self.accepted,
            "rejected_clients": self.rejected_clients,
            "requests": self.requests,
            "error_replies": self.error_replies,
            "handler_errors": self.handler_errors,
            "dropped_oversize": self.dropped_oversize,
            "dropped_idle": self.dropped_idle,
            "dropped_line_timeout": self.dropped_line_timeout,
            "evicted": self.evicted,
            "dropped_partial": self.dropped_partial,
            "dropped_slow": self.dropped_slow,
            "dropped_broken": self.dropped_broken,
            "poll_errors": self.poll_errors,
            "last_error": self.last_error,
        }

    def __enter__(self) -> ControlSocketServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass
