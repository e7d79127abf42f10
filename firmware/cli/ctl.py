"""Client of the operator control socket (protocol: :mod:`tmrctl.firmware.io.control_socket`).

Library use::

    reply = request("/run/tmrctl/ctl.sock", "start", trajectory="figure8")

Command line (wired in as ``tmrctl ctl ...``; ``main`` gets the arguments after ``ctl``)::

    tmrctl ctl --socket PATH status|arm|disarm|stop
    tmrctl ctl --socket PATH start --trajectory figure8|circle|line|FILE.csv

Exit status: 0 the service accepted the command, 1 the service refused it (the reason is
printed), 2 the service cannot be reached or did not answer (or a usage error).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import sys
import time
from typing import Any

from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.args import seconds

__all__ = [
    "DEFAULT_SOCKET",
    "ControlConnectionError",
    "ControlProtocolError",
    "main",
    "request",
]

DEFAULT_SOCKET = "/run/tmrctl/ctl.sock"
_MAX_REPLY = 1 << 20
_ids = itertools.count(1)


class ControlConnectionError(ConnectionError):
    """The control socket cannot be reached; the message says why."""


class ControlProtocolError(RuntimeError):
    """The service answered something that is not a reply line, or did not answer in time."""


def request(path: str, cmd: str, timeout: float = 2.0, **args: Any) -> dict[str, Any]:
    """Send one request and return the decoded reply object.

    Raises :class:`ControlConnectionError` when the socket cannot be reached and
    :class:`ControlProtocolError` when no valid reply arrives within ``timeout`` seconds.
    """
    req_id = next(_ids)
    line = json.dumps({"v": 1, "cmd": cmd, "id": req_id, **args}).encode("utf-8") + b"\n"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    deadline = time.monotonic() + timeout
    try:
        sock.settimeout(timeout)
        try:
            sock.connect(path)
        except FileNotFoundError:
            raise ControlConnectionError(
                f"no control socket at {path} (is the service running?)"
            ) from None
        except ConnectionRefusedError:
            raise ControlConnectionError(
                f"connection refused on {path} (the service is not listening)"
            ) from None
        except PermissionError:
            raise ControlConnectionError(
                f"permission denied on {path} (are you in the service's group?)"
            ) from None
        except TimeoutError:
            raise ControlConnectionError(f"timed out connecting to {path}") from None
        except OSError as exc:
            why = exc.strerror or exc
            raise ControlConnectionError(f"cannot connect to {path}: {why}") from None
        buf = bytearray()
        try:
            sock.sendall(line)
            while b"\n" not in buf:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                sock.settimeout(remaining)
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
                if len(buf) > _MAX_REPLY:
                    raise ControlProtocolError(
                        f"reply from {path} is longer than {_MAX_REPLY} bytes"
                    )
        except TimeoutError:
            raise ControlProtocolError(f"no reply from {path} within {timeout:g} s") from None
        except ConnectionResetError:
            if b"\n" not in buf:
                raise ControlProtocolError(
                    f"{path} closed the connection without a reply"
                ) from None
        except OSError as exc:
            raise ControlConnectionError(f"connection to {path} failed: {exc}") from None
    finally:
        sock.close()
    nl = buf.find(b"\n")
    if nl < 0:
        raise ControlProtocolError(f"{path} closed the connection without a reply")
    try:
        reply = json.loads(buf[:nl].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ControlProtocolError(f"reply from {path} is not JSON: {exc}") from None
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise ControlProtocolError(f"reply from {path} is not a reply object: {reply!r:.200}")
    return reply


LOAD_WAIT_S = 90.0  # a trajectory file is loaded off the loop; the service's own limit is 60 s


def wait_for_start(path: str, reply: dict[str, Any], timeout: float = 2.0,
                   wait_s: float = LOAD_WAIT_S) -> dict[str, Any]:
    """The final outcome of a ``start`` whose reply says a file is ``loading``: polls
    ``status`` until the service reports how that load ended (a reply-like dict with
    ``ok`` and ``message`` or ``error``). Other replies are returned as they are."""
    seq = reply.get("loading")
    if not reply.get("ok") or not isinstance(seq, int) or isinstance(seq, bool):
        return reply
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        status = request(path, "status", timeout=timeout).get("status", {})
        out = (status.get("trajectory_load") or {}).get("outcome") if isinstance(
            status, dict) else None
        if isinstance(out, dict) and out.get("seq") == seq:
            ok = bool(out.get("ok"))
            msg = str(out.get("message", ""))
            return {"ok": ok, "id": reply.get("id"), **({"message": msg} if ok
                                                        else {"error": msg})}
        time.sleep(0.1)
    raise ControlProtocolError(f"the trajectory did not finish loading within {wait_s:g} s")


def _parser() -> argparse.ArgumentParser:
    p = cliargs.ArgumentParser(
        prog="tmrctl ctl",
        description="Send an operator command to the running loop service.",
    )
    default_socket = os.environ.get("TMRCTL_CTL_SOCKET", DEFAULT_SOCKET)
    p.add_argument(
        "--socket",
        default=default_socket,
        metavar="PATH",
        help=f"control socket (default {default_socket}; env TMRCTL_CTL_SOCKET)",
    )
    p.add_argument("--timeout", type=seconds, default=2.0, help="seconds to wait for the reply")
    p.add_argument("--json", action="store_true", help="print the raw reply as JSON")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    sub.add_parser("status", help="print the supervisor and service status")
    sub.add_parser("arm", help="enable the drives")
    sub.add_parser("disarm", help="zero torque and disable the drives (accepted in every state)")
    sub.add_parser("reset", help="clear a latched FAULT or SAFE_STOP once its cause is gone")
    start = sub.add_parser("start", help="drive a trajectory (only when armed)")
    start.add_argument(
        "--trajectory",
        required=True,
        metavar="NAME|FILE",
        help="figure8, circle, line, or a CSV file",
    )
    start.add_argument(
        "--approach",
        action="store_true",
        help="first drive a slow, smooth path from the robot's pose to the start",
    )
    sub.add_parser("stop", help="controlled stop, then disarm")
    return p


def _trajectory_arg(value: str) -> str:
    """A built-in name stays as is; a file becomes an absolute path (the service's cwd differs)."""
    if "/" in value or value.endswith(".csv") or os.path.exists(value):
        return os.path.abspath(value)
    return value


def _print_status(status: Any, indent: int = 0) -> None:
    if not isinstance(status, dict):
        print(" " * indent + json.dumps(status))
        return
    width = max((len(str(k)) for k in status), default=0)
    for key in sorted(status, key=str):
        value = status[key]
        if isinstance(value, dict):
            print(" " * indent + f"{key}:")
            _print_status(value, indent + 2)
        else:
            text = value if isinstance(value, str) else json.dumps(value)
            print(" " * indent + f"{str(key) + ':':<{width + 1}} {text}")


def main(argv: list[str] | None = None) -> int:
    """Run ``tmrctl ctl``; returns the exit status (0 ok, 1 refused, 2 unreachable)."""
    try:
        ns = _parser().parse_args(argv)
    except SystemExit as exc:  # usage error or --help
        return exc.code if isinstance(exc.code, int) else 2
    args: dict[str, Any] = {}
    if ns.cmd == "start":
        args["trajectory"] = _trajectory_arg(ns.trajectory)
        if ns.approach:
            args["approach"] = True
    try:
        reply = request(ns.socket, ns.cmd, timeout=ns.timeout, **args)
        if ns.cmd == "start":
            reply = wait_for_start(ns.socket, reply, ns.timeout)
    except (ControlConnectionError, ControlProtocolError) as exc:
        print(f"tmrctl ctl: {exc}", file=sys.stderr)
        return 2
    if ns.json:
        print(json.dumps(reply, indent=2, sort_keys=True))
    elif reply["ok"]:
        if "status" in reply:
            _print_status(reply["status"])
        else:
            print(f"{ns.cmd}: {reply.get('message', 'ok')}")
    if not reply["ok"]:
        why = reply.get("error", "no reason given")
        print(f"tmrctl ctl: {ns.cmd} refused: {why}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
