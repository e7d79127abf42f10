"""The `tmrctl` command: one entry point for the simulator, the service and the tools."""

from __future__ import annotations

import json
import os
import sys

from tmrctl.firmware.cli import args as cliargs

DELEGATED = {"record": "tmrctl.host.recorder.record", "replay": "tmrctl.host.analysis.replay",
             "report": "tmrctl.host.analysis.report", "run": "tmrctl.firmware.runtime.service",
             "config": "tmrctl.firmware.cli.config_check", "hil": "tmrctl.hil.bench",
             "demo": "tmrctl.host.demo", "campaign": "tmrctl.host.campaign.command",
             "tune": "tmrctl.host.campaign.tune"}
# run as a program, these end without the interpreter's teardown: once a demo has
# written its results, freeing matplotlib, scipy and numpy module by module only delays
# the prompt (a few tenths of a second)
EXIT_AT_ONCE = ("demo",)


def _delegate(module: str, argv: list[str]) -> int:
    """Run a sub-tool whose module has main(argv) -> int."""
    import importlib

    return int(importlib.import_module(module).main(argv))


def _exit_now(code: int) -> None:
    """End the process with ``code`` once stdout and stderr are out."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say
            pass
    os._exit(code)


def _preloaded(command: str) -> list[str] | int:
    """``--preload COMMAND [LABEL]``: import the command's module now, then read its
    arguments as one JSON line from stdin. A caller that knows the arguments only later
    (``tmrctl demo``: the service's endpoints come from the bench) thereby has the
    imports done while it waits. LABEL is only shown by ps (whose process this is).
    Returns the full argv, or an exit code: 0 at EOF (the caller gave up), 2 on bad
    input."""
    import importlib

    if command not in DELEGATED:
        print(f"tmrctl: error: --preload: unknown command {command!r}", file=sys.stderr)
        return 2
    module = importlib.import_module(DELEGATED[command])
    if hasattr(module, "preload"):  # what the command imports later, on first use
        module.preload()
    line = sys.stdin.readline()
    if not line:
        return 0
    try:
        args = json.loads(line)
    except ValueError:
        args = None
    if not (isinstance(args, list) and all(isinstance(x, str) for x in args)):
        print("tmrctl: error: --preload: expected the arguments as a JSON list of strings "
              "on stdin", file=sys.stderr)
        return 2
    return [command, *args]


def main(argv: list[str] | None = None) -> int:
    program = argv is None  # run as the program (not called from Python)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--preload"] and len(argv) in (2, 3):  # internal: see _preloaded
        preloaded = _preloaded(argv[1])
        if isinstance(preloaded, int):
            return preloaded
        argv = preloaded
        if program:  # started by tmrctl demo, which waits for its exit
            _exit_now(_delegate(DELEGATED[argv[0]], argv[1:]))
    # tools with their own argument parsers
    if argv[:2] == ["probe", "gnss"]:
        return _delegate("tmrctl.firmware.cli.probe_gnss", argv[2:])
    if argv[:2] == ["probe", "ntrip"]:
        from tmrctl.firmware.devices.gnss.ntrip import probe

        return probe(argv[2:])
    if argv[:1] == ["ctl"]:
        return _delegate("tmrctl.firmware.cli.ctl", argv[1:])
    if argv[:1] == ["commission"]:
        return _delegate("tmrctl.firmware.cli.commission", argv[1:])
    if argv[:1] and argv[0] in DELEGATED:
        code = _delegate(DELEGATED[argv[0]], argv[1:])
        if program and argv[0] in EXIT_AT_ONCE:
            _exit_now(code)
        return code

    from tmrctl.host import simcmd

    parser = cliargs.ArgumentParser(
        prog="tmrctl", description="Control software for a slip-aware tracked mobile robot.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p_sim = sub.add_parser("sim", help=simcmd.HELP, description=simcmd.HELP)
    simcmd.add_arguments(p_sim)
    sub.add_parser("probe", help="probe a device: tmrctl probe gnss --port PORT [--configure] | "
                   "--replay F; tmrctl probe ntrip --caster HOST:PORT [--mountpoint M]")
    sub.add_parser("ctl", help="talk to the running service: tmrctl ctl status|arm|...")
    sub.add_parser("commission", help="jog, encoder check, torque test (service ARMED)")
    sub.add_parser("record", help="record the loop's telemetry stream to MCAP")
    sub.add_parser("replay", help="summary, metrics, figures and re-run of an MCAP log")
    sub.add_parser("report", help="compare several runs (logs or metrics.json)")
    sub.add_parser("run", help="the robot-side loop service: tmrctl run --config FILE")
    sub.add_parser("config", help="tmrctl config check FILE: validate a config")
    sub.add_parser("hil", help="the hardware-in-the-loop bench: tmrctl hil --config FILE")
    sub.add_parser("demo", help="bench + service on the built-in simulated robot")
    sub.add_parser("campaign", help="Monte Carlo campaign of simulated runs (Dask)")
    sub.add_parser("tune", help="tune controller gains with Optuna over a campaign spec")
    args = parser.parse_args(argv)
    if args.command == "sim":
        try:
            return simcmd.main(args)
        except KeyboardInterrupt:
            print("tmrctl sim: interrupted", file=sys.stderr)
            return 130
    parser.print_help()
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
