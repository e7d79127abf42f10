"""An S7 PLC emulator: a real snap7 Server running :class:`PlcProgram` cyclically.

The server holds the COMMAND and STATUS DBs as bytearrays (snap7 keeps them by
reference). A cycle thread scans every ``cycle_s``: copy the COMMAND DB under the
area lock, run the program, write the STATUS DB under the area lock.

Fault hooks:

* ``slow_s``: every DB read/write request is answered ``slow_s`` late (a sleep in
  the connection's handler thread after the data access and before the reply is sent);
* ``estop``: the e-stop input of the program;
* ``frozen``: the cycle stops (PLC in STOP / hung) while the server keeps answering.

snap7's ``Server.stop()`` only closes the listener (handler threads keep serving),
so a PLC restart is emulated by running the peer as a process
(``python -m tmrctl.hil.peers.plc.s7 --port 0 --portfile F``) and killing it.

The jobs a PLC link sends every tick (one read-var or write-var item of bytes in a
registered DB, in range) are answered by ``_TrackingServer.answer_db_job`` with the
bytes snap7's own handlers produce (a test compares them), without snap7's dict-based
parser, its debug logging and its event records; every other request (and every
malformed or out-of-range one) goes to snap7's ``_process_request`` unchanged. Each
connection is served through ``BufferedISOConnection``: one ``recv`` takes every frame
that arrived together (a pipelined write + read), and the replies to them leave in one
``send``, where snap7's connection makes three system calls per 4-byte header and body.
"""

from __future__ import annotations

import argparse
import logging
import os
import selectors
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from types import TracebackType

import snap7
from snap7.datatypes import S7Area
from snap7.error import S7ConnectionError
from snap7.s7protocol import S7Function
from snap7.server import (
    EVC_CLIENT_DISCONNECTED,
    EVC_CLIENT_EXCEPTION,
    EVC_DATA_READ,
    EVC_DATA_WRITE,
    ServerISOConnection,
)
from snap7.type import SrvArea

from tmrctl.firmware.devices.plc.blocks import (
    COMMAND_SIZE,
    DB_COMMAND_DEFAULT,
    DB_STATUS_DEFAULT,
    STATUS_SIZE,
    PlcCommand,
    pack_status_into,
    unpack_command_into,
)
from tmrctl.firmware.runtime.realtime import die_with_parent
from tmrctl.hil.peers.plc.program import PlcProgram

DriveModel = Callable[[PlcProgram, float], None]
log = logging.getLogger("tmrctl.hil.s7_peer")


# JOB header from the PDU ref on, then the one item's address (12 bytes).
_JOB_ITEM = struct.Struct(">HHHxx3sBHHBBH")
_SPEC_BYTES = b"\x12\x0a\x10"  # variable spec, 10 bytes follow, S7-Any syntax
_READ_ACK = struct.Struct(">BBHHHHBBBBBBH")
_WRITE_ACK = struct.Struct(">BBHHHHBBBBB")
_TPKT_DT = struct.Struct(">BBHBBB")  # TPKT v3 + length, COTP DT header


class BufferedISOConnection(ServerISOConnection):
    """snap7's server-side ISO connection (its handshake), with buffered frames.

    ``receive_data`` returns one S7 PDU (COTP DT fragments joined) from an input buffer
    that one ``recv`` fills with everything that has arrived; ``send_data`` queues the
    reply and sends the queue as soon as no further complete request is waiting. The
    socket keeps the 5 s timeout snap7's connection set (TimeoutError while idle, as
    there: the handler goes on waiting)."""

    def __init__(self, client_socket: socket.socket) -> None:
        super().__init__(client_socket)
        self._in = bytearray()
        self._out = bytearray()

    def _frame_len(self) -> int:
        """Length of the complete TPKT frame at the head of the input, else 0."""
        buf = self._in
        if len(buf) < 4:
            return 0
        if buf[0] != 3:
            raise S7ConnectionError(f"Invalid TPKT version: {buf[0]}")
        n = (buf[2] << 8) | buf[3]
        if n < 7:
            raise S7ConnectionError(f"Invalid TPKT length: {n}")
        return n if len(buf) >= n else 0

    def _flush(self) -> None:
        if self._out:
            out = bytes(self._out)
            self._out.clear()
            self.socket.sendall(out)

    def _next_frame(self) -> bytes:
        n = self._frame_len()
        while not n:
            self._flush()
            try:
                chunk = self.socket.recv(65536)
            except TimeoutError:
                if self._in:
                    raise S7ConnectionError("Receive deadline exceeded after partial "
                                            "frame") from None
                raise
            if not chunk:
                raise ConnectionResetError("Connection closed by peer")
            self._in += chunk
            if len(self._in) > self.MAX_REASSEMBLED_SIZE:
                raise S7ConnectionError("Receive buffer overflow")
            n = self._frame_len()
        frame = bytes(self._in[:n])
        del self._in[:n]
        return frame

    def receive_data(self) -> bytes:
        fragments: list[bytes] = []
        total = 0
        while True:
            frame = self._next_frame()
            kind, eot = frame[5], frame[6]
            if kind == self.COTP_DR:
                try:
                    self._flush()
                    self.socket.sendall(self._build_tpkt(self._build_cotp_dc()))
                except OSError:
                    pass  # the peer may already be gone
                raise ConnectionAbortedError("Client requested disconnect")
            if kind != self.COTP_DT:
                raise S7ConnectionError(f"Expected COTP DT, got {kind:#02x}")
            total += len(frame) - 7
            if total > self.MAX_REASSEMBLED_SIZE:
                raise S7ConnectionError("Reassembled COTP request too large")
            fragments.append(frame[7:])
            if eot & 0x80:
                return fragments[0] if len(fragments) == 1 else b"".join(fragments)

    def send_data(self, data: bytes) -> None:
        self._out += _TPKT_DT.pack(3, 0, len(data) + 7, 2, self.COTP_DT, 0x80)
        self._out += data
        if not self._frame_len():
            self._flush()



class _TrackingServer(snap7.Server):
    """snap7's Server with the bench's additions: it remembers its client sockets, so
    that a PLC crash can be emulated in-process by closing them (Server.stop() alone
    leaves the connections serving); it serves each connection through
    ``BufferedISOConnection`` and answers the per-tick DB jobs itself
    (``answer_db_job``). Everything else is snap7's own handling."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.client_sockets: list[object] = []

    rt_priority = 0  # > 0: answer clients from a SCHED_FIFO thread (the HIL bench)
    data_job_hook: Callable[[], None] | None = None  # called for each DB read/write job

    def _handle_client(self, client_socket, address):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        self.client_sockets.append(client_socket)
        if self.rt_priority > 0:  # a PLC answers promptly; do not queue behind the plant
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            except (OSError, AttributeError):
                pass
        try:
            conn = BufferedISOConnection(client_socket)
            if conn.accept_connection():
                self._serve_connection(conn, address)
        except Exception as exc:  # noqa: BLE001 - as snap7: a client never kills the server
            log.error("client handler error for %s: %s", address, exc)
        finally:
            self._client_gone(client_socket, address)

    def _serve_connection(self, conn: BufferedISOConnection, address: tuple[str, int]
                          ) -> None:
        """Request -> reply until the client leaves or the server stops (snap7's loop,
        including its block-download hand-shake, on the buffered connection)."""
        while self.running:
            try:
                reply = self._process_request(conn.receive_data(), address)
                if reply:
                    conn.send_data(reply)
                context = self._download_contexts.get(address)
                if context is not None and context["phase"] == "start_ack":
                    context["phase"] = "awaiting_fragment"
                    conn.send_data(self._build_download_service_request(
                        context, S7Function.DOWNLOAD_BLOCK))
            except TimeoutError:
                continue
            except (ConnectionResetError, ConnectionAbortedError):
                return
            except Exception as exc:  # noqa: BLE001 - drop this client, keep serving
                log.error("error handling client %s: %s", address, exc)
                self._emit_event(EVC_CLIENT_EXCEPTION, sender=self._event_sender(address))
                return

    def _client_gone(self, client_socket: socket.socket, address: tuple[str, int]) -> None:
        """snap7's bookkeeping when a client handler ends."""
        try:
            client_socket.close()
        except OSError:
            pass
        with self.client_lock:
            me = threading.current_thread()
            if me in self.clients:
                self.clients.remove(me)
            self.client_count = max(0, self.client_count - 1)
        self._download_contexts.pop(address, None)
        self._upload_contexts.pop(address, None)
        self._emit_event(EVC_CLIENT_DISCONNECTED, sender=self._event_sender(address))

    def _process_request(self, request_data, client_address):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
        reply = self.answer_db_job(request_data)
        if reply is not None:
            return reply
        return super()._process_request(request_data, client_address)

    def answer_db_job(self, pdu: bytes) -> bytes | None:
        """The reply to a single-item byte read/write of a registered DB, in range (what
        snap7 answers, byte for byte); None for anything else (snap7 handles it)."""
        if len(pdu) < 24 or pdu[0] != 0x32 or pdu[1] != 0x01 or pdu[11] != 1:
            return None
        func = pdu[10]
        (ref, plen, dlen, spec, word_len, count, db, area, a_hi,
         a_lo) = _JOB_ITEM.unpack_from(pdu, 4)
        if (plen != 14 or spec != _SPEC_BYTES or word_len != 0x02 or area != 0x84
                or count == 0):
            return None
        key = (S7Area.DB, db)
        mem = self.memory_areas.get(key)
        start = ((a_hi << 16) | a_lo) >> 3
        if mem is None or start + count > len(mem):
            return None
        if func == 0x04:
            if dlen != 0 or len(pdu) != 24:
                return None
            with self.area_locks[key]:
                data = bytes(mem[start:start + count])
            reply = _READ_ACK.pack(0x32, 3, 0, ref, 2, 4 + count, 0, 0, 0x04, 1, 0xFF, 0x04,
                                   8 * count) + data
        elif func == 0x05:
            if (dlen != 4 + count or len(pdu) != 28 + count or pdu[24] != 0
                    or pdu[25] != 0x04 or ((pdu[26] << 8) | pdu[27]) != 8 * count):
                return None
            with self.area_locks[key]:
                mem[start:start + count] = pdu[28:]
            reply = _WRITE_ACK.pack(0x32, 3, 0, ref, 2, 1, 0, 0, 0x05, 1, 0xFF)
        else:
            return None
        hook = self.data_job_hook
        if hook is not None:
            hook()
        return reply

    def drop_clients(self) -> None:
        for sk in self.client_sockets:
            try:
                sk.shutdown(socket.SHUT_RDWR)  # type: ignore[attr-defined]
                sk.close()  # type: ignore[attr-defined]
            except OSError:
                pass
        self.client_sockets.clear()


def ideal_drive(program: PlcProgram, t: float) -> None:
    """Default drive model: the measured torques are the previous scan's outputs."""
    program.meas_torque_l = program.torque_out_l
    program.meas_torque_r = program.torque_out_r


class PlcCycle:
    """The PLC scan thread shared by the S7 and Modbus peers.

    ``io_in(buf)`` must fill ``buf`` with the COMMAND block; ``io_out(buf)`` must
    publish the STATUS block. ``drive(program, t)`` runs before each scan.
    """

    def __init__(self, program: PlcProgram, cycle_s: float, drive: DriveModel | None,
                 io_in: Callable[[bytearray], None], io_out: Callable[[bytearray], None],
                 name: str) -> None:
        self.program = program
        self.cycle_s = cycle_s
        self.drive = drive
        self._running = threading.Event()  # cleared while frozen: the thread then sleeps
        self._running.set()
        self.estop = False
        self.overruns = 0
        self._io_in = io_in
        self._io_out = io_out
        self._cmd = PlcCommand()
        self._cmd_buf = bytearray(COMMAND_SIZE)
        self._st_buf = bytearray(STATUS_SIZE)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.rt_priority = 0  # > 0: scan from a SCHED_FIFO thread (the real-time HIL bench)

    @property
    def frozen(self) -> bool:
        """True: no scans (a PLC in STOP, or a lockstep bench that calls scan_once)."""
        return not self._running.is_set()

    @frozen.setter
    def frozen(self, value: bool) -> None:
        if value:
            self._running.clear()
        else:
            self._running.set()

    def start(self) -> None:
        """Start scanning."""
        self._thread.start()

    def stop(self) -> None:
        """Stop scanning and wait for the thread."""
        self._stop.set()
        self._running.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def scan_once(self, t: float) -> None:
        """One cycle: inputs, drive model, program scan, outputs."""
        self._io_in(self._cmd_buf)
        unpack_command_into(self._cmd_buf, self._cmd)
        prog = self.program
        prog.estop = self.estop
        if self.drive is not None:
            self.drive(prog, t)
        st = prog.scan(t, self._cmd)
        pack_status_into(self._st_buf, st)
        self._io_out(self._st_buf)

    def _run(self) -> None:
        if self.rt_priority > 0:  # a PLC scans on time whatever the host's load
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            except (OSError, AttributeError):
                pass
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self._running.is_set():  # frozen: sleep until thawed, no polling
                self._running.wait()
                next_t = time.monotonic()
                continue
            self.scan_once(time.monotonic())
            next_t += self.cycle_s
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.overruns += 1
                next_t = time.monotonic()


class PeerHooks:
    """The fault hooks and the lockstep scan shared by the S7 and Modbus peers."""

    _cycle: PlcCycle

    @property
    def estop(self) -> bool:
        """The e-stop input."""
        return self._cycle.estop

    @estop.setter
    def estop(self, value: bool) -> None:
        self._cycle.estop = bool(value)

    @property
    def frozen(self) -> bool:
        """True: the PLC cycle is halted (the server still answers)."""
        return self._cycle.frozen

    @frozen.setter
    def frozen(self, value: bool) -> None:
        self._cycle.frozen = bool(value)

    def scan(self, t: float) -> None:
        """One PLC scan at time t (lockstep benches freeze the cycle and call this)."""
        self._cycle.scan_once(t)


class S7Peer(PeerHooks):
    """A PLC on 127.0.0.1 speaking S7, running ``program`` every ``cycle_s``.

    Args:
        program: the PLC program (a default PlcProgram() if None).
        host, port: where to listen (port 0: ephemeral; read ``.port`` after start()).
        db_command, db_status: DB numbers.
        cycle_s: scan period (s).
        drive: drive model called before each scan (default: ideal_drive).
    """

    def __init__(self, program: PlcProgram | None = None, host: str = "127.0.0.1",
                 port: int = 0, db_command: int = DB_COMMAND_DEFAULT,
                 db_status: int = DB_STATUS_DEFAULT, cycle_s: float = 0.001,
                 drive: DriveModel | None = ideal_drive) -> None:
        self.program = program if program is not None else PlcProgram()
        self.host = host
        self.port = port
        self.db_command = db_command
        self.db_status = db_status
        self.slow_s = 0.0
        self.rt_priority = 0
        self.requests = 0
        self.command_db = bytearray(COMMAND_SIZE)
        self.status_db = bytearray(STATUS_SIZE)
        self._server: snap7.Server | None = None
        self._cycle = PlcCycle(self.program, cycle_s, drive, self._io_in, self._io_out,
                               "s7peer-cycle")

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> S7Peer:
        """Start the server and the cycle; ``.port`` is the real port afterwards."""
        srv = self._serve()
        if srv.server_socket is None:
            raise RuntimeError("snap7 server did not open a socket")
        self.port = srv.server_socket.getsockname()[1]
        self._server = srv
        self._cycle.scan_once(time.monotonic())  # a valid STATUS before the first client
        self._cycle.rt_priority = self.rt_priority
        self._cycle.start()
        return self

    def _serve(self) -> _TrackingServer:
        """A snap7 server on host:port holding the two DBs (by reference)."""
        srv = _TrackingServer(log=False)
        srv.rt_priority = self.rt_priority
        srv.register_area(SrvArea.DB, self.db_command, self.command_db)
        srv.register_area(SrvArea.DB, self.db_status, self.status_db)
        srv.set_events_callback(self._on_event)
        srv.data_job_hook = self._data_job
        srv.start_to(self.host, self.port)
        return srv

    def kill(self) -> None:
        """Emulate a PLC crash: the scan stops, the listener closes, clients are cut."""
        self._cycle.frozen = True
        srv = self._server
        self._server = None
        if srv is not None:
            srv.stop()
            srv.drop_clients()

    def restart(self) -> None:
        """Power the PLC up again on the same port (program state reset: watchdog tripped)."""
        if self._server is not None:
            return
        prog = self.program
        fresh = PlcProgram(watchdog_s=prog.watchdog_s, torque_limit_nm=prog.torque_limit_nm)
        fresh.dc_bus_v = prog.dc_bus_v
        self.program = fresh
        self._cycle.program = fresh
        self._server = self._serve()
        self._cycle.frozen = False

    def stop(self) -> None:
        """Stop the cycle and the listener (open connections may linger; see module)."""
        self._cycle.stop()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> S7Peer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # ----------------------------------------------------------------- internals
    def _on_event(self, event: object) -> None:
        """snap7's event callback (the jobs snap7 itself answered)."""
        code = getattr(event, "EvtCode", 0)
        if code == EVC_DATA_READ or code == EVC_DATA_WRITE:
            self._data_job()

    def _data_job(self) -> None:
        """Each DB read/write job, after the data access and before the reply."""
        self.requests += 1
        if self.slow_s > 0:
            time.sleep(self.slow_s)

    def _io_in(self, buf: bytearray) -> None:
        srv = self._server
        if srv is None:
            buf[:] = self.command_db
            return
        srv.lock_area(SrvArea.DB, self.db_command)
        try:
            buf[:] = self.command_db
        finally:
            srv.unlock_area(SrvArea.DB, self.db_command)

    def _io_out(self, buf: bytearray) -> None:
        srv = self._server
        if srv is None:
            self.status_db[:] = buf
            return
        srv.lock_area(SrvArea.DB, self.db_status)
        try:
            self.status_db[:] = buf
        finally:
            srv.unlock_area(SrvArea.DB, self.db_status)


def write_portfile(path: str, port: int) -> None:
    """Write ``port`` to ``path`` atomically (a reader never sees a partial file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="ascii") as f:
        f.write(f"{port}\n")
    os.replace(tmp, path)


def serve_until_signal(peer_start: Callable[[], int], peer_stop: Callable[[], None],
                       portfile: str | None) -> None:
    """Start a peer, publish its port (stdout and portfile), run until SIGTERM/SIGINT."""
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    port = peer_start()
    print(f"PORT {port}", flush=True)
    if portfile:
        write_portfile(portfile, port)
    try:
        while not done.wait(0.2):
            pass
    finally:
        peer_stop()


def process_state(pid: int) -> str:
    """The state letter of process ``pid`` from /proc (``R``, ``S``, ``T`` stopped, ``Z``
    dead and not yet reaped ...); "" when it is gone or /proc cannot tell."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""


class PeerProcess:
    """A PLC peer as its own process (``python -m tmrctl.hil.peers.<kind>_peer``), so
    that a PLC crash (kill), a hung PLC (SIGSTOP) and a restart on the same port can be
    emulated. ``port`` is the bound port once the constructor returns (it reads the
    ``PORT n`` line the process prints); ``cpu`` pins the process to one CPU;
    ``rt_priority`` > 0 has the S7 peer answer from SCHED_FIFO threads where allowed.
    """

    MODULES = {"s7": "tmrctl.hil.peers.plc.s7", "modbus": "tmrctl.hil.peers.plc.modbus"}

    def __init__(self, kind: str = "s7", port: int = 0, cpu: int | None = None,
                 timeout_s: float = 15.0, rt_priority: int = 0) -> None:
        cmd = [sys.executable, "-m", self.MODULES[kind], "--port", str(port)]
        if rt_priority:
            cmd += ["--rt-priority", str(rt_priority)]
        pin = None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu}))
        # a PLC left behind by a crashed test or benchmark would keep scanning every
        # 1 ms and disturb every timing measured after it: it dies with its starter
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                     text=True,
                                     preexec_fn=die_with_parent(signal.SIGKILL, pin))
        assert self.proc.stdout is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            ready = sel.select(timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("PORT "):
            self.kill()
            raise RuntimeError(f"the {kind} peer process did not come up ({line!r})")
        self.port = int(line.split()[1])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def pause(self, timeout_s: float = 2.0) -> None:
        """SIGSTOP: a hung PLC (the kernel keeps the connection, nothing answers).
        Returns once the process is stopped (the signal takes a moment to land; a
        reaction time counted from here starts when the PLC really went silent)."""
        self.proc.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            state = process_state(self.proc.pid)
            if state in ("T", "t", ""):  # stopped; or gone / no /proc: nothing to wait for
                return
            time.sleep(0.0002)

    def resume(self) -> None:
        self.proc.send_signal(signal.SIGCONT)

    def kill(self) -> None:
        """A PLC crash (SIGKILL; a paused process is killed too). Safe to call twice."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
        self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def peer_arg_parser(description: str) -> argparse.ArgumentParser:
    """Command-line options shared by the peer processes."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="0: ephemeral")
    ap.add_argument("--portfile", default=None, help="write the bound port here")
    ap.add_argument("--watchdog-s", type=float, default=0.05)
    ap.add_argument("--torque-limit", type=float, default=10.0)
    ap.add_argument("--cycle-s", type=float, default=0.001)
    ap.add_argument("--dc-bus-v", type=float, default=48.0)
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="> 0: answer clients from SCHED_FIFO threads at this priority, "
                         "where allowed (a PLC answers promptly; S7 peer only)")
    return ap


def run_peer_process(peer_class: Callable[..., PeerHooks], description: str,
                     argv: list[str] | None = None) -> None:
    """Process entry of a PLC peer (S7 or Modbus): options from ``argv``, then serve the
    PLC program until SIGTERM (or until killed)."""
    a = peer_arg_parser(description).parse_args(argv)
    prog = PlcProgram(watchdog_s=a.watchdog_s, torque_limit_nm=a.torque_limit)
    prog.dc_bus_v = a.dc_bus_v
    peer = peer_class(prog, host=a.host, port=a.port, cycle_s=a.cycle_s)
    if a.rt_priority:
        if not hasattr(peer, "rt_priority"):
            raise SystemExit(f"{description}: --rt-priority is not supported here")
        peer.rt_priority = a.rt_priority

    def start() -> int:
        peer.start()
        return peer.port

    serve_until_signal(start, peer.stop, a.portfile)


def main(argv: list[str] | None = None) -> None:
    """``python -m tmrctl.hil.peers.plc.s7 --port 0 --portfile F``."""
    run_peer_process(S7Peer, "S7 PLC emulator running the tmrctl PLC program", argv)


if __name__ == "__main__":
    main()
