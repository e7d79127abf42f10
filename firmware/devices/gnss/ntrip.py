"""NTRIP client: RTK corrections from a caster into the receiver's port.

Our own small client rather than pygnssutils' ``GNSSNTRIPClient``: that one reads the
response header and the source table with unbounded ``recv`` loops into memory (a
100 MB source table is kept whole) and has no overall deadline for the header, and it
runs its own threads and queues around a GUI-oriented API. Here every read is bounded:

- the response header: at most ``MAX_HEADER`` bytes and ``timeout`` seconds in all
  (an endless or dripped header is cut off with one error line);
- the source table: at most ``MAX_SOURCETABLE`` bytes;
- the correction stream: each ``recv`` has ``timeout``; a stream silent for that long
  is reconnected; RTCM3 frames are framed and CRC-checked (:mod:`rtcm3`), corrupt
  frames are dropped and counted, and only good frames are written to the receiver;
- NTRIP v2 chunked transfer encoding is undone with bounded chunk sizes;
- a stream faster than ``MAX_RATE`` (a flood, not corrections) is dropped, and the
  companion runs at nice 10, so a hostile caster cannot take a CPU from the loop.

Reconnects back off exponentially (``backoff_min`` doubling to ``backoff_max``). The
password is read from ``password_file`` (mode 0600 or 0640, else refused), sent only as
HTTP Basic authorisation, and appears in no message: errors name the caster, mountpoint
and HTTP status, never the user or password.

Run as the service's companion process (``python -m tmrctl.firmware.devices.gnss.ntrip``): it writes
the frames into the receiver's serial port and reports on stdout, one JSON line per
event (``state`` changes with one human line, ``rtcm`` batches with types and station),
so that no byte of it runs in the control process. ``tmrctl probe ntrip`` uses the same
client to print a source table or a mountpoint's message types, rates and base position.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import os
import socket
import ssl
import stat
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from tmrctl.firmware.config_records import GnssNtripConfig
from tmrctl.firmware.devices.gnss.rtcm3 import Rtcm3Framer, message_type, station_id

MAX_HEADER = 16 * 1024
MAX_SOURCETABLE = 1024 * 1024
MAX_CHUNK = 1 << 20
MAX_RATE = 64 * 1024  # B/s over RATE_WINDOW: corrections are 1-10 kB/s; more is a flood
RATE_WINDOW = 2.0
USER_AGENT = "NTRIP tmrctl/1.0"


class NtripError(Exception):
    """One line naming what went wrong (never containing credentials)."""


@dataclass
class NtripSettings:
    """The [gnss.ntrip] section plus the password (from its file)."""

    host: str
    port: int = 2101
    mountpoint: str = ""
    version: int = 2
    user: str = ""
    password: str = ""
    tls: bool = False
    gga_interval: float = 10.0
    backoff_min: float = 1.0
    backoff_max: float = 30.0
    timeout: float = 10.0

    @property
    def where(self) -> str:
        mp = f"/{self.mountpoint}" if self.mountpoint else ""
        return f"{self.host}:{self.port}{mp}"


def read_password(path: str) -> str:
    """The password in ``path`` (first line); NtripError if the mode is looser than 0640."""
    if not path:
        return ""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as e:
        raise NtripError(f"gnss.ntrip.password_file {path}: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NtripError(f"gnss.ntrip.password_file {path}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode not in (0o600, 0o640, 0o400, 0o440):
            raise NtripError(f"gnss.ntrip.password_file {path}: mode {mode:04o} is too "
                             "open (use 0600 or 0640)")
        data = os.read(fd, 4096)
    finally:
        os.close(fd)
    try:
        return data.decode("utf-8").splitlines()[0].strip() if data.strip() else ""
    except UnicodeDecodeError:
        raise NtripError(f"gnss.ntrip.password_file {path}: not UTF-8 text") from None


def settings_from_config(n: GnssNtripConfig) -> NtripSettings:
    """NtripSettings from the validated [gnss.ntrip] section (reads and checks the
    password file)."""
    if not n.host:
        raise NtripError("gnss.ntrip.host is empty")
    return NtripSettings(n.host, n.port, n.mountpoint, n.version, n.user,
                         read_password(n.password_file), n.tls, n.gga_interval,
                         n.backoff_min, n.backoff_max, n.timeout)


def gga_sentence(lat: float, lon: float, h: float, t: float | None = None) -> bytes:
    """A GGA for the caster (VRS / nearest base): the robot's approximate position."""
    from pynmeagps import GET, NMEAMessage

    now = time.gmtime(time.time() if t is None else t)
    import datetime

    return NMEAMessage("GP", "GGA", GET, time=datetime.time(now.tm_hour, now.tm_min,
                                                            now.tm_sec),
                       lat=lat, lon=lon, quality=1, numSV=12, HDOP=1.0, alt=round(h, 1),
                       altUnit="M", sep=0.0, sepUnit="M").serialize()


class NtripClient:
    """One caster; :meth:`run` keeps a stream going until ``stop()``."""

    def __init__(self, settings: NtripSettings,
                 report: Callable[[dict[str, Any]], None] = lambda ev: None,
                 gga: bytes | None = None) -> None:
        self.s = settings
        self.report = report
        self.gga = gga
        self.framer = Rtcm3Framer()
        self.stopped = False
        self.connects = 0
        self.failures = 0
        self.bytes_in = 0
        self._sock: socket.socket | None = None
        self._state = ""

    # ------------------------------------------------------------ connection
    def _connect(self) -> socket.socket:
        s = self.s
        try:
            sock = socket.create_connection((s.host, s.port), timeout=s.timeout)
        except OSError as e:
            raise NtripError(f"caster {s.host}:{s.port} unreachable: "
                             f"{e.strerror or e.__class__.__name__}") from None
        sock.settimeout(s.timeout)
        if s.tls:
            try:
                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=s.host)
            except (OSError, ssl.SSLError) as e:
                sock.close()
                raise NtripError(f"caster {s.host}:{s.port}: TLS failed: "
                                 f"{getattr(e, 'reason', None) or e.__class__.__name__}"
                                 ) from None
        return sock

    def _request(self, mountpoint: str) -> bytes:
        s = self.s
        lines = [f"GET /{mountpoint} HTTP/{'1.1' if s.version == 2 else '1.0'}",
                 f"Host: {s.host}:{s.port}", f"User-Agent: {USER_AGENT}"]
        if s.version == 2:
            lines += ["Ntrip-Version: Ntrip/2.0", "Connection: close"]
        if s.user or s.password:
            token = base64.b64encode(f"{s.user}:{s.password}".encode()).decode()
            lines.append(f"Authorization: Basic {token}")
        return ("\r\n".join(lines) + "\r\n\r\n").encode()

    def _header(self, sock: socket.socket) -> tuple[str, dict[str, str], bytes]:
        """(status line, headers lower-cased, bytes after the header), bounded."""
        deadline = time.monotonic() + self.s.timeout
        buf = bytearray()
        while True:
            end = buf.find(b"\r\n\r\n")
            if end < 0 and buf.startswith(b"ICY 200"):  # v1 casters may end with one CRLF
                end2 = buf.find(b"\r\n")
                if end2 >= 0:
                    return "ICY 200 OK", {}, bytes(buf[end2 + 2:])
            if end >= 0:
                break
            if len(buf) > MAX_HEADER:
                raise NtripError(f"caster {self.s.where}: response header longer than "
                                 f"{MAX_HEADER} bytes")
            left = deadline - time.monotonic()
            if left <= 0:
                raise NtripError(f"caster {self.s.where}: no complete response header "
                                 f"within {self.s.timeout:g} s")
            sock.settimeout(min(left, self.s.timeout))
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            except OSError as e:
                raise NtripError(f"caster {self.s.where}: {e.strerror or e}") from None
            if not data:
                raise NtripError(f"caster {self.s.where}: closed the connection without "
                                 "a response")
            buf += data
        head = bytes(buf[:end]).decode("latin-1").split("\r\n")
        headers = {}
        for line in head[1:]:
            k, _, v = line.partition(":")
            headers[k.strip().lower()] = v.strip()
        sock.settimeout(self.s.timeout)
        return head[0].strip(), headers, bytes(buf[end + 4:])

    def open(self, mountpoint: str) -> tuple[socket.socket, str, dict[str, str], bytes]:
        sock = self._connect()
        try:
            sock.sendall(self._request(mountpoint))
            status, headers, rest = self._header(sock)
        except (NtripError, OSError) as e:
            sock.close()
            if isinstance(e, NtripError):
                raise
            raise NtripError(f"caster {self.s.where}: {e.strerror or e}") from None
        return sock, status, headers, rest

    # ---------------------------------------------------------- source table
    def sourcetable(self) -> list[str]:
        """The caster's source table lines (bounded at MAX_SOURCETABLE bytes)."""
        sock, status, headers, rest = self.open("")
        try:
            if "200" not in status or not (status.startswith("SOURCETABLE")
                                           or "sourcetable" in headers.get("content-type",
                                                                           "")):
                raise NtripError(f"caster {self.s.host}:{self.s.port}: no source table "
                                 f"({_short(status)})")
            data = bytearray(rest)
            chunks = _Dechunker() if "chunked" in headers.get("transfer-encoding", "") \
                else None
            if chunks is not None:
                data = bytearray(chunks.feed(bytes(rest)))
            while b"ENDSOURCETABLE" not in data:
                if len(data) > MAX_SOURCETABLE:
                    raise NtripError(f"caster {self.s.host}:{self.s.port}: source table "
                                     f"longer than {MAX_SOURCETABLE // 1024} kB")
                try:
                    more = sock.recv(65536)
                except TimeoutError:
                    raise NtripError(f"caster {self.s.host}:{self.s.port}: source table "
                                     "stalled") from None
                if not more:
                    break
                data += chunks.feed(more) if chunks is not None else more
        finally:
            sock.close()
        text = bytes(data).decode("latin-1")
        return [ln for ln in text.splitlines() if ln and ln != "ENDSOURCETABLE"]

    # ------------------------------------------------------------- streaming
    def stream_once(self, on_frames: Callable[[list[bytes]], None],
                    duration: float = math.inf) -> None:
        """Connect, check the answer, then pass good frames on until an error/stop."""
        s = self.s
        if not s.mountpoint:
            raise NtripError("gnss.ntrip.mountpoint is empty")
        sock, status, headers, rest = self.open(s.mountpoint)
        self._sock = sock
        try:
            code = status.split(" ")[1] if " " in status else ""
            if status.startswith("SOURCETABLE") or "sourcetable" in headers.get(
                    "content-type", ""):
                raise NtripError(f"caster {s.where}: no such mountpoint (caster sent its "
                                 "source table)")
            if code == "401":
                raise NtripError(f"caster {s.where}: credentials refused (401)")
            if code == "404":
                raise NtripError(f"caster {s.where}: no such mountpoint (404)")
            if code != "200":
                raise NtripError(f"caster {s.where}: refused: {_short(status)}")
            self.connects += 1
            self._set_state("streaming", f"NTRIP streaming from {s.where}")
            chunks = _Dechunker() if "chunked" in headers.get("transfer-encoding", "") \
                else None
            next_gga = time.monotonic()
            end = time.monotonic() + duration
            window_t, window_bytes = time.monotonic(), 0
            data = rest
            while not self.stopped and time.monotonic() < end:
                window_bytes += len(data)
                now = time.monotonic()
                if window_bytes > MAX_RATE * RATE_WINDOW or now - window_t >= RATE_WINDOW:
                    if window_bytes / max(now - window_t, RATE_WINDOW) > MAX_RATE:
                        raise NtripError(f"caster {s.where}: sends "
                                         f"{window_bytes / (now - window_t) / 1024:.0f} "
                                         f"kB/s, more than corrections ({MAX_RATE // 1024} "
                                         "kB/s limit)")
                    window_t, window_bytes = now, 0
                if self.gga is not None and s.gga_interval > 0 \
                        and time.monotonic() >= next_gga:
                    sock.sendall(self.gga)
                    next_gga = time.monotonic() + s.gga_interval
                if data:
                    self.bytes_in += len(data)
                    if chunks is not None:
                        data = chunks.feed(data)
                    frames = self.framer.feed(data)
                    if frames:
                        on_frames(frames)
                try:
                    data = sock.recv(16384)
                except TimeoutError:
                    raise NtripError(f"caster {s.where}: no data for {s.timeout:g} s"
                                     ) from None
                if not data:
                    raise NtripError(f"caster {s.where}: closed the stream")
        except OSError as e:
            raise NtripError(f"caster {s.where}: {e.strerror or e}") from None
        finally:
            self._sock = None
            sock.close()

    def run(self, on_frames: Callable[[list[bytes]], None]) -> None:
        """Stream with reconnects and back-off until :meth:`stop`."""
        backoff = self.s.backoff_min
        while not self.stopped:
            t0 = time.monotonic()
            try:
                self.stream_once(on_frames)
            except NtripError as e:
                self.failures += 1
                if time.monotonic() - t0 > 10 * backoff:  # it had been working a while
                    backoff = self.s.backoff_min
                self._set_state("error", f"{e}; retrying in {backoff:g} s", force=True)
            if self.stopped:
                break
            time.sleep(backoff)
            backoff = min(backoff * 2.0, self.s.backoff_max)

    def stop(self) -> None:
        self.stopped = True
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _set_state(self, state: str, message: str, force: bool = False) -> None:
        if state != self._state or force:
            self._state = state
            self.report({"ev": "state", "state": state, "msg": message})


class _Dechunker:
    """HTTP/1.1 chunked transfer decoding, incremental and bounded."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.left = 0  # bytes of the current chunk still to come (+2 for its CRLF)

    def feed(self, data: bytes) -> bytes:
        self.buf += data
        out = bytearray()
        while True:
            if self.left > 0:
                take = min(self.left, len(self.buf))
                body = self.buf[:take]
                # the last two bytes of each chunk are its CRLF
                keep = max(0, min(take, self.left - 2))
                out += body[:keep]
                del self.buf[:take]
                self.left -= take
                if self.left > 0:
                    break
                continue
            eol = self.buf.find(b"\r\n")
            if eol < 0:
                if len(self.buf) > 64:
                    raise NtripError("caster: bad chunked encoding")
                break
            try:
                size = int(bytes(self.buf[:eol]).split(b";")[0], 16)
            except ValueError:
                raise NtripError("caster: bad chunked encoding") from None
            if size < 0 or size > MAX_CHUNK:
                raise NtripError("caster: chunk too large")
            del self.buf[:eol + 2]
            self.left = size + 2
        return bytes(out)


def _short(status: str) -> str:
    text = "".join(c for c in status if c.isprintable())
    return text[:80] or "empty status line"


# ------------------------------------------------------------------ companion
def _open_port(path: str) -> int:
    return os.open(path, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)


def companion(argv: list[str] | None = None) -> int:
    """The service's companion: caster -> receiver port; JSON lines on stdout."""
    ap = argparse.ArgumentParser(prog="tmrctl-ntrip")
    ap.add_argument("--settings", required=True,
                    help="JSON of NtripSettings (no password), or - to read it from stdin "
                    "(the service does: a command line is readable by every local user)")
    ap.add_argument("--password-file", default="")
    ap.add_argument("--port", required=True, help="the receiver's serial port")
    ap.add_argument("--gga", default="", help="LAT,LON,H sent as GGA (VRS)")
    a = ap.parse_args(argv)

    def out(ev: dict[str, Any]) -> None:
        try:
            sys.stdout.write(json.dumps(ev) + "\n")
            sys.stdout.flush()
        except (BrokenPipeError, ValueError):  # the service is gone
            os._exit(0)

    try:
        os.nice(10)  # below the service (and the recorder): a flood cannot starve them
    except OSError:
        pass
    try:
        text = sys.stdin.read(65536) if a.settings == "-" else a.settings
        s = NtripSettings(**json.loads(text))
        s.password = read_password(a.password_file)
    except (NtripError, TypeError, ValueError) as e:
        out({"ev": "state", "state": "error", "msg": str(e)})
        return 2
    gga = None
    if a.gga:
        lat, lon, h = (float(v) for v in a.gga.split(","))
        gga = gga_sentence(lat, lon, h)
    try:
        fd = _open_port(a.port)
    except OSError as e:
        out({"ev": "state", "state": "error", "msg": f"cannot open {a.port}: {e.strerror}"})
        return 2
    client = NtripClient(s, out, gga)
    dropped = [0]

    def on_frames(frames: list[bytes]) -> None:
        data = b"".join(frames)
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        except OSError as e:
            out({"ev": "state", "state": "error", "msg": f"{a.port}: {e.strerror}"})
            n = 0
        dropped[0] += len(data) - n
        types: dict[str, int] = {}
        station = None
        for f in frames:
            mt = message_type(f)
            types[str(mt)] = types.get(str(mt), 0) + 1
            if mt in (1005, 1006):
                station = station_id(f)
        out({"ev": "rtcm", "frames": len(frames), "bytes": len(data), "types": types,
             "station": station, "corrupt": client.framer.corrupt,
             "good": client.framer.frames, "junk": client.framer.junk_bytes,
             "dropped": dropped[0]})

    import signal

    signal.signal(signal.SIGTERM, lambda *_: client.stop())
    try:
        client.run(on_frames)
    except KeyboardInterrupt:
        pass
    finally:
        os.close(fd)
    return 0


# ---------------------------------------------------------------------- probe
def probe(argv: list[str]) -> int:
    """``tmrctl probe ntrip --caster HOST:PORT [--mountpoint M] [...]``."""
    ap = argparse.ArgumentParser(prog="tmrctl probe ntrip",
                                 description="show a caster's source table or a stream")
    ap.add_argument("--caster", required=True, metavar="HOST:PORT")
    ap.add_argument("--mountpoint", default="")
    ap.add_argument("--user", default="")
    ap.add_argument("--password-file", default="")
    ap.add_argument("--version", type=int, choices=(1, 2), default=2)
    ap.add_argument("--tls", action="store_true")
    ap.add_argument("--duration", type=float, default=10.0, help="s to listen to a stream")
    ap.add_argument("--timeout", type=float, default=10.0)
    try:
        a = ap.parse_args(argv)
    except SystemExit as e:
        return 2 if e.code else 0
    host, _, port_text = a.caster.rpartition(":")
    try:
        port = int(port_text)
        if not host or not 0 < port < 65536:
            raise ValueError
        if not (0 < a.duration < 1e6 and 0 < a.timeout < 1e6):
            raise ArithmeticError
    except ValueError:
        print(f"tmrctl probe ntrip: --caster must be HOST:PORT, got {a.caster!r}",
              file=sys.stderr)
        return 2
    except ArithmeticError:
        print("tmrctl probe ntrip: --duration and --timeout must be > 0", file=sys.stderr)
        return 2
    try:
        s = NtripSettings(host, port, a.mountpoint, a.version, a.user,
                          read_password(a.password_file), a.tls, 0.0, 1.0, 1.0, a.timeout)
        client = NtripClient(s)
        if not a.mountpoint:
            for line in client.sourcetable():
                print(line)
            return 0
        return _probe_stream(client, a.duration)
    except NtripError as e:
        print(f"tmrctl probe ntrip: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


def _probe_stream(client: NtripClient, duration: float) -> int:
    from pyrtcm import RTCMReader, ecef2llh

    counts: dict[int, int] = {}
    base: list[str] = []
    t0 = time.monotonic()

    def on_frames(frames: list[bytes]) -> None:
        for f in frames:
            mt = message_type(f)
            counts[mt] = counts.get(mt, 0) + 1
            if mt in (1005, 1006) and not base:
                try:
                    m = RTCMReader.parse(f)
                    lat, lon, h = ecef2llh(m.DF025, m.DF026, m.DF027)
                    base.append(f"base station {m.DF003}: lat {lat:.8f} lon {lon:.8f} "
                                f"h {h:.3f} m (ECEF {m.DF025:.4f} {m.DF026:.4f} "
                                f"{m.DF027:.4f})")
                except Exception:  # noqa: BLE001 - a malformed 1005 is reported as such
                    base.append("base station: malformed 1005/1006")

    try:
        client.stream_once(on_frames, duration)
    except NtripError as e:
        if not counts:
            raise
        print(f"tmrctl probe ntrip: {e}", file=sys.stderr)
    span = max(1e-9, time.monotonic() - t0)
    print(f"stream {client.s.where}: {client.bytes_in} bytes in {span:.1f} s "
          f"({client.bytes_in / span:.0f} B/s); {client.framer.frames} frames, "
          f"{client.framer.corrupt} corrupt")
    for mt in sorted(counts):
        print(f"  RTCM {mt}: {counts[mt]} ({counts[mt] / span:.2f} /s)")
    for line in base or ["base station: no 1005/1006 seen"]:
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(companion())
