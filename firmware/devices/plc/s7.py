"""Siemens S7-1200 over S7 (ISO-on-TCP, port 102) with python-snap7.

Per tick: ``write(now)`` writes the whole COMMAND DB, ``read(now)`` reads the whole
STATUS DB: one S7 write-var and one read-var job each, one request and one reply at a
time (the AmQ of 1 that snap7 negotiates).

python-snap7's Client does the connection: ISO/COTP connect, the PDU negotiation and a
check that both DBs exist with the right size. Its per-call path (logging hooks, rate
limiter, reconnect wrapper, a parsed dict per reply) costs about 35 us of CPU a job
here, more than the loop's own work, so the per-tick jobs go through
:class:`S7Jobs`: the two request frames are built once by snap7's own
``S7Protocol`` builders, and each tick only stamps the PDU reference (and the COMMAND
bytes) into them, sends the frame on the client's socket and checks the reply in place
(TPKT length, ACK_DATA, PDU reference, header error class/code, item return code,
transport size and length). Anything else drops the link.

The socket timeout is ``timeout_s`` (snap7's Parameter timeouts are not used by the
pure-Python client: the effective timeout is ``client.connection.timeout`` plus the
socket's own timeout, both set here).

On any error or timeout the link is dropped at once (Health.LOST, ``errors`` +1):
after a timeout snap7 keeps ``client.connected`` True while every call fails, so
the adapter never reuses a client that failed. Reconnection (``disconnect()`` of the
old client + ``connect()`` of a new one) runs in the connector thread of
:class:`~tmrctl.firmware.devices.plc.blocks.PlcAdapterBase`; snap7's connect has
a fixed internal 5 s timeout, which then only delays the reconnect, never the loop.
"""

from __future__ import annotations

import struct
from typing import Any

import snap7
from snap7.s7protocol import S7Area, S7WordLen

from tmrctl.firmware.devices.base import DeviceError, register
from tmrctl.firmware.devices.plc.blocks import (
    COMMAND_SIZE,
    DB_COMMAND_DEFAULT,
    DB_STATUS_DEFAULT,
    STATUS_SIZE,
    PlcAdapterBase,
    check_host_port,
)

_TPKT_COTP = struct.Struct(">BBHBBB")  # TPKT v3 + length, COTP DT (len 2, 0xF0, EOT)
_HEADER = 7  # TPKT (4) + COTP DT (3) in front of every S7 PDU
_REF_AT = _HEADER + 4  # PDU reference in the S7 header
# S7 ACK_DATA header: protocol id, type 3, reserved, ref, param len, data len, class, code
_ACK = struct.Struct(">BBHHHHBB")
_ITEM_RC = {0x01: "hardware fault", 0x03: "access denied (PUT/GET not allowed?)",
            0x05: "address out of range", 0x06: "data type not supported",
            0x07: "data type inconsistent", 0x0A: "object does not exist (DB missing or "
            "optimized block access?)"}


class S7Jobs:
    """The per-tick S7 jobs on a connected socket: write COMMAND, read STATUS.

    Frames are built once with snap7's ``S7Protocol`` (same bytes snap7 would send);
    each job stamps a new PDU reference, sends its frame and checks the whole reply in
    a preallocated buffer. Replies are received greedily into one input buffer (the two
    replies of ``exchange`` often come in one segment: one ``recv`` instead of four);
    bytes beyond a reply stay there for the next. Every method raises on any failure
    (timeout, short or foreign reply, S7 error); the adapter then drops the link (and
    these jobs with it: a new link gets new ones).
    """

    def __init__(self, client: Any, db_command: int, db_status: int) -> None:
        self.client = client
        self.sock = client.connection.socket
        protocol = client.protocol
        w = protocol.build_write_request(S7Area.DB, db_command, 0, S7WordLen.BYTE,
                                         bytes(COMMAND_SIZE))
        r = protocol.build_read_request(S7Area.DB, db_status, 0, S7WordLen.BYTE, STATUS_SIZE)
        self.write_frame = bytearray(_TPKT_COTP.pack(3, 0, _HEADER + len(w), 2, 0xF0, 0x80) + w)
        self.read_frame = bytearray(_TPKT_COTP.pack(3, 0, _HEADER + len(r), 2, 0xF0, 0x80) + r)
        self._both = bytearray(len(self.write_frame) + len(self.read_frame))
        self._data_at = len(self.write_frame) - COMMAND_SIZE
        self.ref = protocol.sequence
        # replies: write = header 12 + params 2 + item rc 1; read = 12 + 2 + 4 + data
        self.write_reply_len = _HEADER + 15
        self.read_reply_len = _HEADER + 18 + STATUS_SIZE
        self._wbuf = bytearray(64)
        self._rbuf = bytearray(64)
        self._in = bytearray(512)
        self._in_view = memoryview(self._in)
        self._have = 0  # bytes received and not yet taken
        self.status = memoryview(self._rbuf)[_HEADER + 18:self.read_reply_len]

    def _stamp(self, frame: bytearray) -> int:
        self.ref = ref = (self.ref + 1) & 0xFFFF
        frame[_REF_AT] = ref >> 8
        frame[_REF_AT + 1] = ref & 0xFF
        return ref

    def _reply(self, buf: bytearray, ref: int, want: int, func: int) -> None:
        """Take one reply frame (its TPKT length) into ``buf``, receiving as needed;
        check it."""
        inb, view = self._in, self._in_view
        have = self._have
        need = 4
        while True:
            if have >= 4 and need == 4:
                if inb[0] != 3:
                    raise DeviceError(f"not an ISO-on-TCP (TPKT) reply: {bytes(inb[:4])!r}")
                need = (inb[2] << 8) | inb[3]
                if not _HEADER + 12 <= need <= 64:
                    raise DeviceError(f"S7 reply of {need} bytes")
            if have >= need:
                break
            if have == len(inb):
                raise DeviceError("S7 replies overflow the input buffer")
            n = self.sock.recv_into(view[have:])
            if not n:
                raise ConnectionError("the PLC closed the connection")
            have += n
        buf[:need] = view[:need]
        rest = have - need
        if rest:
            inb[:rest] = bytes(view[need:have])  # a copy: the ranges may overlap
        self._have = rest
        pid, kind, _, r_ref, _, _, e_class, e_code = _ACK.unpack_from(buf, _HEADER)
        if pid != 0x32 or kind != 3:
            raise DeviceError(f"not an S7 ACK_DATA reply (id {pid:#x}, type {kind})")
        if r_ref != ref:
            raise DeviceError(f"S7 reply to PDU {r_ref}, expected {ref}")
        if e_class or e_code:
            raise DeviceError(f"S7 error class {e_class:#04x} code {e_code:#04x}")
        if need < _HEADER + 15 or buf[_HEADER + 12] != func:
            raise DeviceError(f"S7 reply of {need} bytes / function {buf[_HEADER + 12]:#x},"
                              f" expected {want} / {func:#x}")
        rc = buf[_HEADER + 14]
        if rc != 0xFF:
            raise DeviceError(f"S7 item error {rc:#04x}: {_ITEM_RC.get(rc, 'unknown')}")
        if need != want:
            raise DeviceError(f"S7 reply of {need} bytes, expected {want}")

    def _status_view(self) -> memoryview:
        buf = self._rbuf
        bits = (buf[_HEADER + 16] << 8) | buf[_HEADER + 17]
        if buf[_HEADER + 15] != 0x04 or bits != 8 * STATUS_SIZE:
            raise DeviceError(f"S7 read reply: transport {buf[_HEADER + 15]:#x}, {bits} "
                              f"bits; expected 0x4, {8 * STATUS_SIZE}")
        return self.status

    def write_command(self, data: bytes | bytearray) -> None:
        """One write-var job of the COMMAND block."""
        frame = self.write_frame
        frame[self._data_at:] = data
        ref = self._stamp(frame)
        self.sock.sendall(frame)
        self._reply(self._wbuf, ref, self.write_reply_len, 0x05)

    def read_status(self) -> memoryview:
        """One read-var job of the STATUS block; a view of its bytes (valid until the
        next read)."""
        ref = self._stamp(self.read_frame)
        self.sock.sendall(self.read_frame)
        self._reply(self._rbuf, ref, self.read_reply_len, 0x04)
        return self._status_view()

    def exchange(self, data: bytes | bytearray) -> memoryview:
        """Write COMMAND and read STATUS with both jobs in flight (one send, then both
        replies in order): one round trip instead of two. The PLC must accept a second
        job before it answered the first (see the adapter's ``pipeline``)."""
        wf, rf, both = self.write_frame, self.read_frame, self._both
        wf[self._data_at:] = data
        ref_w = self._stamp(wf)
        ref_r = self._stamp(rf)
        n = len(wf)
        both[:n] = wf
        both[n:] = rf
        self.sock.sendall(both)
        self._reply(self._wbuf, ref_w, self.write_reply_len, 0x05)
        self._reply(self._rbuf, ref_r, self.read_reply_len, 0x04)
        return self._status_view()


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise DeviceError(f"{name}={value!r}: must be an int in {lo}..{hi}")
    return value


@register("plc", "s7")
class S7Plc(PlcAdapterBase):
    """The PLC over S7 (python-snap7 client).

    Args:
        host: PLC address.
        port: ISO-on-TCP port (102 on a real CPU).
        rack, slot: CPU position (S7-1200: 0, 1).
        db_command, db_status: DB numbers of the COMMAND and STATUS blocks.
        timeout_s: I/O timeout of one request (a few ms).
        backoff_initial_s, backoff_max_s: reconnect backoff.
        connect_timeout_s: kept for symmetry with Modbus; snap7's connect uses its
            own fixed 5 s in the connector thread.
        plc_stale_s: PLC life counter must move within this (else DEGRADED).
        max_seq_lag: allowed lag of the PLC's seq echo, in writes (else DEGRADED).
        pipeline: write() sends the COMMAND write and the STATUS read together and
            waits for both replies (one round trip a tick instead of two); the next
            read() uses that STATUS without a request. The status is then the one the
            PLC had before it scanned this command. Needs a PLC that takes a second
            job while the first is open: python-snap7's own parallel dispatch does
            this at a PDU of 240 and more, but snap7 negotiates one job in flight, so
            verify it on your CPU before enabling it (the HIL bench's server does).
    """

    name = "plc_s7"
    protocol = "s7"

    @classmethod
    def from_config(cls, *, host: str, port: int, rack: int, slot: int, db_command: int,
                    db_status: int, timeout: float, one_exchange: bool, **_other: Any
                    ) -> S7Plc:
        """From the ``[plc]`` section as keyword arguments (the other backends' and the
        loop's keys are not this adapter's)."""
        return cls(host=host, port=port, rack=rack, slot=slot, db_command=db_command,
                   db_status=db_status, timeout_s=timeout, pipeline=one_exchange)

    def __init__(self, host: str, port: int = 102, rack: int = 0, slot: int = 1,
                 db_command: int = DB_COMMAND_DEFAULT, db_status: int = DB_STATUS_DEFAULT,
                 timeout_s: float = 0.004, backoff_initial_s: float = 0.05,
                 backoff_max_s: float = 2.0, connect_timeout_s: float = 1.0,
                 plc_stale_s: float = 0.05, max_seq_lag: int = 10,
                 pipeline: bool = False) -> None:
        super().__init__(timeout_s=timeout_s, backoff_initial_s=backoff_initial_s,
                         backoff_max_s=backoff_max_s, connect_timeout_s=connect_timeout_s,
                         plc_stale_s=plc_stale_s, max_seq_lag=max_seq_lag)
        check_host_port(host, port)
        self.host = host
        self.port = port
        self.rack = _check_int("rack", rack, 0, 7)
        self.slot = _check_int("slot", slot, 0, 31)
        self.db_command = _check_int("db_command", db_command, 1, 65535)
        self.db_status = _check_int("db_status", db_status, 1, 65535)
        if db_command == db_status:
            raise DeviceError(f"db_command and db_status are both DB{db_command}")
        if not isinstance(pipeline, bool):
            raise DeviceError(f"pipeline={pipeline!r}: must be a bool")
        self.pipeline = pipeline

    def _describe(self) -> str:
        return f"s7://{self.host}:{self.port}"

    # ----------------------------------------------------------------- connector thread
    def _open(self) -> Any:
        client = snap7.Client()
        try:
            client.connect(self.host, self.rack, self.slot, self.port)
            conn = client.connection
            if conn is None or conn.socket is None:
                raise ConnectionError("snap7 connected without a socket")
            # check both DBs exist with the right size before the loop uses the link
            conn.timeout = self.connect_timeout_s
            conn.socket.settimeout(self.connect_timeout_s)
            data = client.db_read(self.db_status, 0, STATUS_SIZE)
            if len(data) != STATUS_SIZE:
                raise DeviceError(f"DB{self.db_status}: read {len(data)} bytes, want "
                                  f"{STATUS_SIZE}")
            client.db_read(self.db_command, 0, COMMAND_SIZE)
            conn.timeout = self.timeout_s
            conn.socket.settimeout(self.timeout_s)
            return S7Jobs(client, self.db_command, self.db_status)
        except BaseException:
            self._close_client(client)
            raise

    def _close(self, link: Any) -> None:
        self._close_client(link.client)

    @staticmethod
    def _close_client(client: Any) -> None:
        try:
            conn = client.connection
            if conn is not None and conn.socket is not None:
                conn.socket.settimeout(0.05)
            client.disconnect()
        except Exception:  # noqa: BLE001, S110 - closing a dead client
            pass

    # ----------------------------------------------------------------- loop thread
    def _send_command(self, link: Any, buf: bytearray) -> memoryview | None:
        if self.pipeline:
            return link.exchange(buf)
        link.write_command(buf)
        return None

    def _fetch_status(self, link: Any) -> memoryview:
        return link.read_status()
