"""`tmrctl config check FILE`: validate a configuration; exit 0 when valid, else list every
problem (naming the key and the allowed range) and exit 2. `tmrctl config keys [--toml]`
lists every key; `tmrctl config example` prints the example config to start from."""

from __future__ import annotations

import sys
from importlib import resources

from tmrctl.firmware import config
from tmrctl.firmware.cli import args as cliargs
from tmrctl.firmware.config import Config
from tmrctl.firmware.runtime.lockstep import stale_socket_problem


def _autostart_problem(cfg: Config) -> str | None:
    """A ``service.autostart`` file that `run` would refuse to load, as `run` loads it."""
    from tmrctl.firmware.runtime.trajectory_loader import BUILTIN, LoadError, TrajectoryLoader

    name = cfg.service.autostart
    if not name or name in (*BUILTIN, "arm"):
        return None
    loader = TrajectoryLoader(cfg.service.trajectory_dir, cfg.trajectory.speed)
    try:
        loader.load_now(name)
    except LoadError as e:
        return f"service.autostart: {e}"
    finally:
        loader.close()
    return None


def example_text() -> str:
    """The example config shipped as package data (the same file as
    docs/examples/tmrctl.toml)."""
    return (resources.files("tmrctl.firmware") / "data" / "tmrctl.example.toml").read_text()


def main(argv: list[str] | None = None) -> int:
    ap = cliargs.ArgumentParser(prog="tmrctl config", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    chk = sub.add_parser("check", help="validate a config file")
    chk.add_argument("file")
    chk.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    keys = sub.add_parser("keys", help="list every key with its default and allowed range")
    keys.add_argument("--toml", action="store_true",
                      help="print a valid TOML document of every default (with comments)")
    sub.add_parser("example", help="print the example config to start from "
                   "(docs/examples/tmrctl.toml)")
    a = ap.parse_args(argv)
    if a.cmd == "keys":
        if a.toml:
            print(config.to_toml(header="every key of tmrctl's config at its default"))
            return 0
        for section, specs in config.SCHEMA.items():
            print(f"[{section}]")
            for name, spec in specs.items():
                print(f"  {name} = {config.toml_value(spec.default):28}  # {spec.allowed()}; "
                      f"{spec.doc}")
        return 0
    if a.cmd == "example":
        sys.stdout.write(example_text())
        return 0
    try:
        cfg = config.load(a.file, overrides=a.set)
        # what `tmrctl run` refuses before it starts, on this machine
        svc = cfg.service
        problems = [p for p in (
            stale_socket_problem(svc.lockstep_socket, "service.lockstep_socket"),
            svc.control_socket and stale_socket_problem(svc.control_socket,
                                                           "service.control_socket"),
            _autostart_problem(cfg)) if p]
        if problems:
            raise config.ConfigError(problems)
        from tmrctl.firmware.devices.base import DeviceError
        from tmrctl.firmware.devices.gnss.field import check_ntrip_config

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
