"""`tmrctl config check FILE`: validate a configuration; exit 0 when valid, else list every
problem (naming the key and the allowed range) and exit 2."""

from __future__ import annotations

import sys

from tmrctl.firmware import cliargs, config
from tmrctl.firmware.lockstep import stale_socket_problem


def main(argv: list[str] | None = None) -> int:
    ap = cliargs.ArgumentParser(prog="tmrctl config", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    chk = sub.add_parser("check", help="validate a config file")
    chk.add_argument("file")
    chk.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("keys", help="list every key with its default and allowed range")
    a = ap.parse_args(argv)
    if a.cmd == "keys":
        for section, keys in config.SCHEMA.items():
            print(f"[{section}]")
            for name, spec in keys.items():
                print(f"  {name} = {spec.default!r:28}  # {spec.allowed()}; {spec.doc}")
        return 0
    try:
        cfg = config.load(a.file, overrides=a.set)
        # what `tmrctl run` refuses before it starts, on this machine
        bad = stale_socket_problem(cfg["service"]["lockstep_socket"], "service.lockstep_socket")
        if bad:
            raise config.ConfigError([bad])
        from tmrctl.firmware.devices.base import DeviceError
        from tmrctl.firmware.gnss_field import check_ntrip_config

        try:
            check_ntrip_config(cfg)  # the password file, as `run` checks it at start
        except DeviceError as e:
            raise config.ConfigError([str(e)]) from None
    except config.ConfigError as e:
        for line in e.problems:
            print(f"{line}", file=sys.stderr)
        print(f"{a.file}: {len(e.problems)} problem(s)", file=sys.stderr)
        return 2
    print(f"{a.file}: valid")
    return 0
