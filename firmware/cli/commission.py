"""`tmrctl commission jog|encoders|torque|report|stop`: commissioning over the control socket.

Each is refused unless the service is ARMED. A jog is sent again every ``--every``
seconds for ``--duration`` seconds; when this command stops sending (at the end, on
Ctrl-C, or when it dies), the service's deadman stops the robot and engages the brakes.
The encoder check and the torque test run on the robot by themselves; this command waits
for them and prints their report.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.cli.ctl import (
    DEFAULT_SOCKET,
    ControlConnectionError,
    ControlProtocolError,
    request,
)

PROG = "tmrctl commission"


def parser() -> argparse.ArgumentParser:
    p = cliargs.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--socket", default=os.environ.get("TMRCTL_CTL_SOCKET", DEFAULT_SOCKET),
                   help=f"the service's control socket (default {DEFAULT_SOCKET})")
    p.add_argument("--timeout", type=cliargs.seconds, default=30.0,
                   help="longest wait for a check's report, s")
    sub = p.add_subparsers(dest="task", required=True, metavar="TASK")
    jog = sub.add_parser("jog", help="drive slowly by hand, with a deadman")
    jog.add_argument("--speed", type=cliargs.finite, default=0.0, help="forward speed, m/s")
    jog.add_argument("--yaw-rate", type=cliargs.finite, default=0.0, help="yaw rate, rad/s (CCW +)")
    jog.add_argument("--left", type=cliargs.finite, help="left track speed, m/s (with --right)")
    jog.add_argument("--right", type=cliargs.finite, help="right track speed, m/s (with --left)")
    jog.add_argument("--duration", type=cliargs.seconds, default=1.0, help="how long, s")
    jog.add_argument("--every", type=cliargs.seconds, default=0.1,
                     help="refresh period, s (below the service's commission.deadman_s)")
    sub.add_parser("encoders", help="check encoder, gyro and torque signs and counts/rev")
    sub.add_parser("torque", help="torque step test on lifted tracks: suggests robot.J, mu_w")
    sub.add_parser("report", help="print the last commissioning report")
    sub.add_parser("stop", help="stop the task in progress (zero speed, then the brakes)")
    return p


def _print_report(rep: dict[str, Any] | None) -> None:
    if not rep:
        print("no report yet")
        return
    print(json.dumps(rep, indent=2, default=str))
    for line in rep.get("fixes", []) or []:
        print(f"fix: {line}")
    for line in rep.get("suggest", []) or []:
        print(f"suggest: {line}")


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    try:
        if a.task == "stop":
            rep = request(a.socket, "stop")
            print(rep.get("message") or rep.get("error"))
            return 0 if rep["ok"] else 1
        if a.task == "report":
            rep = request(a.socket, "commission", task="report")
            _print_report(rep.get("report"))
            return 0
        if a.task == "jog":
            if (a.left is None) != (a.right is None):
                print(f"{PROG}: error: --left and --right go together", file=sys.stderr)
                return 2
            args = ({"left": a.left, "right": a.right} if a.left is not None
                    else {"speed": a.speed, "yaw_rate": a.yaw_rate})
            end = time.monotonic() + a.duration
            first = True
            while time.monotonic() < end:
                rep = request(a.socket, "commission", task="jog", **args)
                if not rep["ok"]:
                    print(f"{PROG}: jog refused: {rep.get('error')}", file=sys.stderr)
                    return 1
                if first:
                    print(rep.get("message"))
                    first = False
                time.sleep(a.every)
            print("jog: refreshes stopped; the deadman brings the robot to rest")
            return 0
        rep = request(a.socket, "commission", task=a.task)
        if not rep["ok"]:
            print(f"{PROG}: {a.task} refused: {rep.get('error')}", file=sys.stderr)
            return 1
        print(rep.get("message"))
        deadline = time.monotonic() + a.timeout
        while time.monotonic() < deadline:
            time.sleep(0.2)
            rep = request(a.socket, "commission", task="report")
            if rep.get("running") is None:
                _print_report(rep.get("report"))
                r = rep.get("report") or {}
                return 0 if not r.get("fixes") and not r.get("aborted") else 1
        print(f"{PROG}: no report within {a.timeout:g} s", file=sys.stderr)
        return 1
    except (ControlConnectionError, ControlProtocolError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
