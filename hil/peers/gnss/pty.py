"""A simulated ZED-F9P on a pseudo-terminal: the test peer of GnssReceiver.

``PtyGnss`` opens a pty pair, puts the slave in raw mode before anything is written
(cooked mode would echo and rewrite CR), keeps the slave open so the port exists while
the firmware (re)opens it, and writes NMEA/UBX bytes to the master. ``port`` is the
slave's path for ``serial.Serial``. Writes never block: like a UART with nobody
listening, bytes that do not fit in the pty buffer are dropped and counted.

Works in the process of the reader (tests) or as its own process::

    python -m tmrctl.hil.peers.gnss.pty --lat 48.1 --lon 11.5 --rate 10

prints the port path on the first line of stdout, then emits epochs until killed.
"""

from __future__ import annotations

import argparse
import math
import os
import pty
import select
import sys
import threading
import time
import tty
from collections.abc import Iterable
from types import TracebackType

from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.gnss.quality import Quality, quality_from_name
from tmrctl.hil.peers.gnss.nmea import SimFix, epoch_sentences


class PtyGnss:
    """The receiver side of a serial GNSS link, on a pty pair."""

    def __init__(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master: int | None = master
        self._slave: int | None = slave
        self.port: str = os.ttyname(slave)
        self.bytes_sent = 0
        self.bytes_dropped = 0
        self.bytes_received = 0
        self._write_lock = threading.Lock()  # epochs and UBX answers come from two threads

    @property
    def closed(self) -> bool:
        """True after close()."""
        return self._master is None

    def send_bytes(self, data: bytes) -> int:
        """Write raw bytes; returns how many were written (the rest is dropped)."""
        if self._master is None:
            raise ValueError("PtyGnss is closed")
        view = memoryview(data)
        written = 0
        with self._write_lock:
            while written < len(view):
                try:
                    n = os.write(self._master, view[written:])
                except BlockingIOError:
                    break
                written += n
        self.bytes_sent += written
        self.bytes_dropped += len(view) - written
        return written

    def receive(self, timeout: float) -> bytes:
        """What the host wrote to the receiver (UBX, RTCM3), waiting up to timeout s;
        b"" when nothing came or the pty is closed."""
        fd = self._master
        if fd is None:
            return b""
        try:
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                return b""
            data = os.read(fd, 65536)
        except (OSError, ValueError):  # closed meanwhile
            return b""
        self.bytes_received += len(data)
        return data

    def send_lines(self, lines: Iterable[bytes | str]) -> int:
        """Write sentences (bytes or str, with or without CRLF) as one burst."""
        chunks = []
        for line in lines:
            raw = line.encode("ascii") if isinstance(line, str) else line
            chunks.append(raw if raw.endswith(b"\n") else raw + b"\r\n")
        return self.send_bytes(b"".join(chunks))

    def send(self, fix: SimFix, talker: str = "GN") -> int:
        """Write one epoch's sentences (RMC, VTG, GGA, GST, HDT as the fix gives)."""
        return self.send_bytes(b"".join(epoch_sentences(fix, talker)))

    def close(self) -> None:
        """Close both ends; the port path disappears. Safe to call more than once."""
        for attr in ("_master", "_slave"):
            fd = getattr(self, attr)
            setattr(self, attr, None)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self) -> PtyGnss:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    """Run a simulated receiver moving at constant velocity; prints the port first."""
    ap = argparse.ArgumentParser(prog="gnss_pty", description=__doc__.splitlines()[0])
    ap.add_argument("--lat", type=float, default=48.137154)
    ap.add_argument("--lon", type=float, default=11.576124)
    ap.add_argument("--height", type=float, default=520.0, help="m above ellipsoid")
    ap.add_argument("--rate", type=float, default=10.0, help="epochs per second")
    ap.add_argument("--speed", type=float, default=0.0, help="m/s along --course")
    ap.add_argument("--course", type=float, default=0.0, help="ENU yaw, rad")
    ap.add_argument("--heading", type=float, default=None, help="ENU yaw, rad (HDT)")
    ap.add_argument("--quality", default="fixed")
    ap.add_argument("--duration", type=float, default=math.inf, help="s, default forever")
    ap.add_argument("--t0", type=float, default=36000.0, help="UTC seconds of day")
    args = ap.parse_args(argv)
    quality: Quality = quality_from_name(args.quality)
    ltp = LocalTangentPlane(args.lat, args.lon, args.height)
    period = 1.0 / args.rate
    with PtyGnss() as peer:
        print(peer.port, flush=True)
        start = time.monotonic()
        k = 0
        try:
            while k * period < args.duration:
                t = k * period
                d = args.speed * t
                lat, lon, h = ltp.to_geodetic(
                    d * math.cos(args.course), d * math.sin(args.course), 0.0
                )
                peer.send(
                    SimFix(
                        args.t0 + t,
                        lat,
                        lon,
                        h,
                        quality,
                        std_east=0.01,
                        std_north=0.01,
                        std_up=0.02,
                        speed_mps=args.speed,
                        course_rad=args.course,
                        heading_rad=args.heading,
                    )
                )
                k += 1
                delay = start + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
