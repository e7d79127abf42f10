"""``tmrctl probe gnss``: show what a GNSS receiver (or a raw capture) actually sends.

    tmrctl probe gnss --port /dev/ttyACM0 [--baud 115200] [--duration 10] [--origin LAT,LON,H]
                      [--configure [--rate HZ] [--layers ram|ram+bbr|ram+bbr+flash]]
    tmrctl probe gnss --replay capture.log [--origin LAT,LON,H]

Prints one line per epoch (UTC time, quality, ENU and lat/lon/h, speed, course, heading,
sigmas) and at the end the accepted and rejected sentence counts by reason. Uses the
firmware's own parser (NmeaParser), so a capture is judged exactly as the robot would.
Without --origin the first fix is the ENU origin. Errors (missing file, port that cannot
be opened, bad arguments) print one line to stderr and return 2.

``--configure`` first configures the receiver as the service does at start (one
CFG-VALSET per key, each ACK-ACKed; a NAK or timeout is one line naming the key, exit 2),
prints each key's answer, then listens and reports whether the fixes match the
configuration (rate, high-precision NMEA).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, TextIO

from tmrctl.firmware import config
from tmrctl.firmware.config import GNSS_BAUD_RATES
from tmrctl.firmware.devices.gnss.receiver import IMPLAUSIBLE_REASONS, GnssFix, NmeaParser

EXIT_OK = 0
EXIT_ERROR = 2


def _origin(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"origin must be LAT,LON[,H], got {text!r}")
    try:
        values = [float(p) for p in parts] + ([0.0] if len(parts) == 2 else [])
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"origin must be numbers LAT,LON[,H], got {text!r}"
        ) from None
    lat, lon, h = values
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(h)):
        raise argparse.ArgumentTypeError(f"origin out of range: {text!r}")
    return lat, lon, h


class _ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise _UsageError(message)


class _UsageError(Exception):
    pass


class _PortLost(Exception):
    """The port went away during a live probe (after some data may have been parsed)."""


def _opt(value: float | None, fmt: str, digits: int = 4) -> str:
    return "-" if value is None else _num(value, fmt, digits)


def _num(value: float, fmt: str, digits: int) -> str:
    """Format without printing a negative zero (-0.000)."""
    return format(round(value, digits) + 0.0, fmt)


def format_fix(fix: GnssFix) -> str:
    """One human-readable line for a fix."""
    t = fix.t_utc
    hh, rest = divmod(t, 3600.0)
    mm, ss = divmod(rest, 60.0)
    return (
        f"{int(hh):02d}:{int(mm):02d}:{ss:05.2f} {fix.quality.name.lower():6s} "
        f"sv={fix.num_sv:2d} hdop={_opt(fix.hdop, '.2f')} "
        f"E={_num(fix.east, '+.3f', 3)} N={_num(fix.north, '+.3f', 3)} "
        f"U={_num(fix.up, '+.3f', 3)} m "
        f"lat={fix.lat_deg:.9f} lon={fix.lon_deg:.9f} h={fix.height:.3f} "
        f"speed={_opt(fix.speed_mps, '.3f', 3)} m/s course={_opt(fix.course_rad, '+.4f')} rad "
        f"heading={_opt(fix.heading_rad, '+.4f')} rad "
        f"std_e={_opt(fix.std_east, '.3f', 3)} std_n={_opt(fix.std_north, '.3f', 3)}"
    )


class _Printer:
    """Prints each epoch once it is complete (its refinements after the GGA included)."""

    def __init__(self, out: TextIO, check: Any = None) -> None:
        self.out = out
        self.pending: GnssFix | None = None
        self.check = check  # a ubx_config.FixCheck after --configure

    def __call__(self, fix: GnssFix, new_epoch: bool) -> None:
        if new_epoch:
            self.flush()
            if self.check is not None:
                self.check.observe(fix.t_utc, fix.lat_deg, fix.lon_deg)
        self.pending = fix

    def flush(self) -> None:
        if self.pending is not None:
            print(format_fix(self.pending), file=self.out, flush=True)
            self.pending = None


def format_counts(parser: NmeaParser) -> list[str]:
    """Summary lines: accepted, skipped (not used), rejected by reason, types seen."""
    c = parser.counts
    lines = [
        f"accepted: sentences_ok={c['sentences_ok']} fixes={c['fixes']}",
        f"skipped: ignored={c['ignored']} unknown={c['unknown']} ubx={c['ubx']} "
        f"rtcm={c['rtcm']}",
        f"rejected: empty={c['empty']} bad_checksum={c['bad_checksum']} "
        f"truncated={c['truncated']} parse_errors={c['parse_errors']} "
        f"garbage={c['garbage']} ({c['garbage_bytes']} bytes) over_budget={c['over_budget']}",
        "implausible: " + " ".join(
            [f"total={c['implausible']}"]
            + [f"{k}={c[k]}" for k in (*IMPLAUSIBLE_REASONS, "time_reset") if c[k]]),
    ]
    if parser.types:
        lines.append(
            "ignored/unknown types: "
            + " ".join(f"{k}={v}" for k, v in sorted(parser.types.items()))
        )
    if parser.ltp is not None:
        lat0, lon0, h0 = parser.ltp.origin
        lines.append(f"origin: {lat0:.9f},{lon0:.9f},{h0:.3f}")
    return lines


def _replay(path: str, parser: NmeaParser) -> None:
    with open(path, "rb") as f:
        while chunk := f.read(65536):
            parser.feed(chunk, time.monotonic())


def _live(port: str, baud: int, duration: float, parser: NmeaParser) -> None:
    import serial  # only the live mode needs pyserial

    try:
        ser = serial.Serial(port, baud, timeout=0.05)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise OSError(f"cannot open serial port {port}: {exc}") from None
    try:
        end = time.monotonic() + duration
        while time.monotonic() < end:
            try:
                waiting = ser.in_waiting
                data = ser.read(waiting if waiting > 0 else 1)
            except (serial.SerialException, OSError) as exc:
                raise _PortLost(f"serial port {port} lost: {exc}") from None
            if data:
                parser.feed(data, time.monotonic())
    finally:
        ser.close()


def main(argv: list[str]) -> int:
    """Entry point for ``tmrctl probe gnss ARGS``; returns the exit code."""
    ap = _ArgParser(prog="tmrctl probe gnss", description="Show parsed GNSS fixes.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--port", help="serial device, e.g. /dev/ttyACM0")
    src.add_argument("--replay", metavar="FILE", help="raw capture to parse")
    ap.add_argument("--baud", type=int, default=115200)
    ap.add_argument("--duration", type=float, default=10.0, help="s to listen on --port")
    ap.add_argument("--origin", type=_origin, default=None, help="LAT,LON[,H] ENU origin")
    ap.add_argument("--configure", action="store_true",
                    help="configure the receiver first (as the service does at start)")
    ap.add_argument("--rate", type=float, default=10.0, help="navigation rate, Hz")
    ap.add_argument("--layers", default="ram", choices=("ram", "ram+bbr", "ram+bbr+flash"))
    ap.add_argument("--ack-timeout", type=float, default=1.0, help="s per ACK-ACK")
    ap.add_argument("--heading", action="store_true",
                    help="with --configure: also UBX-NAV-RELPOSNED (dual-antenna heading)")
    try:
        args = ap.parse_args(argv)
    except _UsageError as exc:
        print(f"tmrctl probe gnss: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    if not (math.isfinite(args.duration) and args.duration > 0):
        print(f"tmrctl probe gnss: --duration must be a finite time > 0 s, got "
              f"{args.duration!r}", file=sys.stderr)
        return EXIT_ERROR
    if args.baud not in GNSS_BAUD_RATES:
        print(f"tmrctl probe gnss: --baud must be a standard rate "
              f"({', '.join(map(str, GNSS_BAUD_RATES))}), got {args.baud}",
              file=sys.stderr)
        return EXIT_ERROR

    check = None
    if args.configure:
        if args.port is None:
            print("tmrctl probe gnss: --configure needs --port", file=sys.stderr)
            return EXIT_ERROR
        if not (0.5 <= args.rate <= 40.0 and 0.01 <= args.ack_timeout <= 60.0):
            print("tmrctl probe gnss: --rate must be in [0.5, 40] Hz and --ack-timeout in "
                  "[0.01, 60] s", file=sys.stderr)
            return EXIT_ERROR
        from tmrctl.firmware.devices.gnss.ubx_config import (
            FixCheck,
            ReceiverConfigError,
            configure_receiver,
            desired_items,
            layer_mask,
        )

        try:
            cfg = config.replace(config.Config(), {
                "sensors.gnss_rate": args.rate, "sensors.heading": args.heading,
                "gnss.baudrate": args.baud}, "tmrctl probe gnss")
        except config.ConfigError as e:
            print(f"tmrctl probe gnss: {e.problems[0]}", file=sys.stderr)
            return EXIT_ERROR
        items = desired_items(cfg)
        try:
            report = configure_receiver(args.port, items, args.baud,
                                        layer_mask(args.layers), args.ack_timeout)
        except ReceiverConfigError as exc:
            print(f"tmrctl probe gnss: {exc}", file=sys.stderr)
            return EXIT_ERROR
        for line in report.lines():
            print(f"configure: {line}")
        check = FixCheck(args.rate)

    error: str | None = None
    printer = _Printer(sys.stdout, check)
    parser = NmeaParser(args.origin, printer)
    try:
        if args.replay is not None:
            _replay(args.replay, parser)
        else:
            _live(args.port, args.baud, args.duration, parser)
    except KeyboardInterrupt:
        pass
    except _PortLost as exc:
        error = str(exc)
    except OSError as exc:
        detail = exc.strerror if exc.filename else str(exc)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"tmrctl probe gnss: {where}{detail}", file=sys.stderr)
        return EXIT_ERROR
    parser.flush()
    printer.flush()
    for line in format_counts(parser):
        print(line)
    if check is not None:
        if check.verdict is None:
            print("check: too few fixes to judge rate and precision")
        elif check.verdict:
            print(f"check: receiver misconfigured: {check.verdict}")
        else:
            print(f"check: {args.rate:g} Hz high-precision fixes, as configured")
    if error is not None:
        print(f"tmrctl probe gnss: {error}", file=sys.stderr)
        return EXIT_ERROR
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
