"""The bench's NTRIP caster on loopback: the emulated base's RTCM3 for the service.

Serves NTRIP v1 (``ICY 200 OK``) and v2 (``HTTP/1.1 200 OK``, ``gnss/data``): the source
table for ``GET /``, a stream for a known mountpoint, ``401`` for wrong credentials (when
``user``/``password`` are set), and for an unknown mountpoint the source table (v1) or
``404`` (v2). Streaming is driven by the bench: :meth:`tick` with bench time sends one
epoch of :class:`~tmrctl.hil.peers.gnss.rtcm_base.BaseStation` frames every ``1/rate`` s
to every client (non-blocking; a client that cannot keep up loses the epoch, counted).

Faults: :meth:`set_down` closes the listener and every connection (``ntrip-down``: the
caster is gone, connects are refused) and reopens on the same port; ``garbage`` (the
``rtcm-garbage`` fault) corrupts one payload byte of every frame but 1005 while set, so
each is a frame with a bad CRC; ``corrupted`` counts them.
"""

from __future__ import annotations

import base64
import socket
import threading

from tmrctl.hil.peers.gnss.rtcm_base import BaseStation


class BenchCaster:
    """A minimal NTRIP caster (one mountpoint) on 127.0.0.1."""

    def __init__(self, base: BaseStation, mountpoint: str = "BENCH", rate: float = 1.0,
                 user: str = "", password: str = "", port: int = 0,
                 position: tuple[float, float] = (48.0, 11.0)) -> None:
        self.base = base
        self.mountpoint = mountpoint
        self.period = 1.0 / rate
        self.user, self.password = user, password
        self.position = position
        self.garbage = False
        self.down = False
        self.corrupted = 0
        self.epochs = 0
        self.bytes_sent = 0
        self.lost = 0
        self.gga_received = 0  # GGA sentences clients uploaded (VRS / nearest base)
        self.clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._next = 0.0
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.port = port
        self._listen()

    # ---------------------------------------------------------------- listener
    def _listen(self) -> None:
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(("127.0.0.1", self.port))
        ls.listen(8)
        self.port = ls.getsockname()[1]
        self._listener = ls
        self._thread = threading.Thread(target=self._accept, args=(ls,), daemon=True,
                                        name="bench-caster")
        self._thread.start()

    def _accept(self, ls: socket.socket) -> None:
        while True:
            try:
                conn, _ = ls.accept()
            except OSError:
                return  # listener closed
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def sourcetable(self) -> bytes:
        lat, lon = self.position
        rows = [f"STR;{self.mountpoint};tmrctl bench;RTCM 3.3;1005(1),1077(1),1097(1),"
                f"1127(1),1230(5);2;GPS+GAL+BDS;TMRCTL;DEU;{lat:.2f};{lon:.2f};0;0;"
                "tmrctl-hil;none;N;N;5000;bench", "CAS;127.0.0.1;0;tmrctl;tmrctl;0;DEU;"
                f"{lat:.2f};{lon:.2f};none", "ENDSOURCETABLE"]
        return ("\r\n".join(rows) + "\r\n").encode()

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(5.0)
        try:
            buf = b""
            while b"\r\n\r\n" not in buf and len(buf) < 8192:
                data = conn.recv(4096)
                if not data:
                    conn.close()
                    return
                buf += data
            head = buf.split(b"\r\n\r\n", 1)[0].decode("latin-1").split("\r\n")
            parts = head[0].split(" ")
            path = parts[1].lstrip("/") if len(parts) > 1 else ""
            v2 = any(h.lower().startswith("ntrip-version: ntrip/2") for h in head)
            auth = next((h.split(":", 1)[1].strip() for h in head
                         if h.lower().startswith("authorization:")), "")
            table = self.sourcetable()
            if not path or path != self.mountpoint:
                if v2 and path:
                    conn.sendall(b"HTTP/1.1 404 Not Found\r\nConnection: close\r\n\r\n")
                elif v2:
                    conn.sendall(b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\n"
                                 b"Content-Type: gnss/sourcetable\r\nContent-Length: "
                                 + str(len(table)).encode() + b"\r\n\r\n" + table)
                else:
                    conn.sendall(b"SOURCETABLE 200 OK\r\nContent-Type: text/plain\r\n"
                                 b"Content-Length: " + str(len(table)).encode()
                                 + b"\r\n\r\n" + table)
                conn.close()
                return
            if self.user or self.password:
                want = "Basic " + base64.b64encode(
                    f"{self.user}:{self.password}".encode()).decode()
                if auth != want:
                    conn.sendall(b"HTTP/1.1 401 Unauthorized\r\nConnection: close\r\n\r\n"
                                 if v2 else b"ERROR - Bad Password\r\n")
                    conn.close()
                    return
            conn.sendall(b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nContent-Type: "
                         b"gnss/data\r\nCache-Control: no-store\r\n\r\n" if v2
                         else b"ICY 200 OK\r\n\r\n")
            conn.setblocking(False)
            with self._lock:
                if self.down:
                    conn.close()
                    return
                self.clients.append(conn)
        except OSError:
            conn.close()

    # ------------------------------------------------------------------ stream
    def tick(self, t: float) -> None:
        """Bench time t: send an epoch when one is due (bench's loop thread)."""
        if t + 1e-9 < self._next:
            return
        self._next = (int(t / self.period + 1e-9) + 1) * self.period
        frames = self.base.epoch(int(round(t * 1000)) + 345_600_000)
        self.epochs += 1
        if self.garbage:
            bad = []
            for f in frames:
                if f[3:5] != b"\x3e\xd0":  # keep 1005 intact
                    g = bytearray(f)
                    g[len(g) // 2] ^= 0x5A
                    f = bytes(g)
                    self.corrupted += 1
                bad.append(f)
            frames = bad
        data = b"".join(frames)
        with self._lock:
            for c in list(self.clients):
                try:
                    try:
                        up = c.recv(4096)  # non-blocking: what the client sent us
                        self.gga_received += up.count(b"GGA,")
                    except BlockingIOError:
                        pass
                    n = c.send(data)
                    self.bytes_sent += n
                    if n < len(data):  # a partial epoch: drop the client (as a caster)
                        self.lost += 1
                        self._drop(c)
                except BlockingIOError:
                    self.lost += 1
                except OSError:
                    self._drop(c)

    def _drop(self, c: socket.socket) -> None:
        try:
            c.close()
        except OSError:
            pass
        if c in self.clients:
            self.clients.remove(c)

    # ------------------------------------------------------------------ faults
    def set_down(self, down: bool) -> None:
        """ntrip-down: close the listener and all streams; reopen when it ends."""
        if down == self.down:
            return
        with self._lock:
            self.down = down
            if down:
                for c in list(self.clients):
                    self._drop(c)
        if down:
            ls, self._listener = self._listener, None
            if ls is not None:
                try:
                    ls.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                ls.close()
        else:
            self._listen()

    def close(self) -> None:
        self.set_down(True)
