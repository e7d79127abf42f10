"""The bench's S7 server answers the per-tick DB jobs exactly as snap7's handlers do."""

from __future__ import annotations

import itertools
import time

import pytest
from snap7.datatypes import S7Area, S7WordLen
from snap7.s7protocol import S7Protocol
from snap7.type import SrvArea

from tmrctl.hil.peers.plc.s7 import S7Peer, _TrackingServer

ADDR = ("127.0.0.1", 5555)


def server() -> _TrackingServer:
    srv = _TrackingServer(log=False)
    srv.register_area(SrvArea.DB, 100, bytearray(range(40)))
    srv.register_area(SrvArea.DB, 101, bytearray(b"\xa5" * 64))
    return srv


def requests() -> list[bytes]:
    """Reads and writes in range, at the edges, out of range, of a missing DB, of other
    word lengths and areas, and a few malformed ones."""
    p = S7Protocol()
    out = []
    for db, start, n in itertools.product((100, 101, 7), (0, 3, 38, 63), (1, 2, 24, 40)):
        out.append(p.build_read_request(S7Area.DB, db, start, S7WordLen.BYTE, n))
        out.append(p.build_write_request(S7Area.DB, db, start, S7WordLen.BYTE,
                                         bytes((start + i) & 0xFF for i in range(n))))
    out.append(p.build_read_request(S7Area.DB, 100, 0, S7WordLen.WORD, 2))
    out.append(p.build_read_request(S7Area.MK, 100, 0, S7WordLen.BYTE, 4))
    out.append(p.build_write_request(S7Area.DB, 100, 0, S7WordLen.WORD, b"\x00\x01"))
    good = p.build_write_request(S7Area.DB, 100, 0, S7WordLen.BYTE, b"\x01\x02\x03\x04")
    out += [good[:-1], good + b"\x00", good[:11] + b"\x02" + good[12:], good[:20]]
    return out


def test_fast_answers_are_snap7s_byte_for_byte():
    fast, ref = server(), server()
    ref.answer_db_job = lambda pdu: None  # snap7's own handlers for every request
    handled = 0
    for req in requests():
        got = fast._process_request(req, ADDR)
        want = ref._process_request(req, ADDR)
        handled += fast.answer_db_job(req) is not None
        assert got == want, req.hex()
        for key in ref.memory_areas:
            assert fast.memory_areas[key] == ref.memory_areas[key]
    # the in-range byte jobs went the fast way (the answer repeats the same access)
    assert handled >= 40


def test_fast_jobs_count_as_requests_and_honour_slow_s():
    peer = S7Peer()
    peer.start()
    try:
        srv = peer._server
        req = S7Protocol().build_read_request(S7Area.DB, peer.db_status, 0, S7WordLen.BYTE, 8)
        n0 = peer.requests
        assert srv.answer_db_job(req) is not None
        peer.slow_s = 0.02
        t = time.perf_counter()
        srv._process_request(req, ADDR)
        assert time.perf_counter() - t >= 0.02
        assert peer.requests == n0 + 2
    finally:
        peer.stop()


@pytest.mark.parametrize("db", [100, 101])
def test_fast_write_then_read_round_trips(db):
    srv = server()
    p = S7Protocol()
    srv._process_request(p.build_write_request(S7Area.DB, db, 5, S7WordLen.BYTE,
                                               b"\xde\xad\xbe\xef"), ADDR)
    rep = srv._process_request(p.build_read_request(S7Area.DB, db, 4, S7WordLen.BYTE, 6), ADDR)
    assert rep[-6:] == bytes([srv.memory_areas[(S7Area.DB, db)][4]]) + b"\xde\xad\xbe\xef" \
        + bytes([srv.memory_areas[(S7Area.DB, db)][9]])


# ------------------------------------------------------------ the buffered connection
def connected(peer: S7Peer):
    import snap7

    c = snap7.Client()
    c.connect("127.0.0.1", 0, 1, peer.port)
    return c, c.connection.socket


def recv_frames(sock, n: int, timeout: float = 2.0) -> list[bytes]:
    """``n`` complete TPKT frames from the socket, in order."""
    sock.settimeout(timeout)
    buf = b""
    out = []
    while len(out) < n:
        while len(buf) < 4 or len(buf) < int.from_bytes(buf[2:4], "big"):
            chunk = sock.recv(4096)
            assert chunk, "server closed the connection"
            buf += chunk
        k = int.from_bytes(buf[2:4], "big")
        out.append(buf[:k])
        buf = buf[k:]
    return out


def tpkt(pdu: bytes, eot: bool = True) -> bytes:
    return bytes([3, 0]) + (len(pdu) + 7).to_bytes(2, "big") + bytes(
        [2, 0xF0, 0x80 if eot else 0x00]) + pdu


def test_snap7_client_through_the_buffered_connection():
    with S7Peer() as peer:
        c, _ = connected(peer)
        try:
            c.db_write(peer.db_command, 0, bytes(range(8)))
            assert c.db_read(peer.db_command, 0, 8) == bytearray(range(8))
            assert len(c.db_read(peer.db_status, 0, 16)) == 16
            assert c.get_cpu_state()  # not a DB job: snap7's own handler answers
        finally:
            c.disconnect()


def test_pipelined_and_fragmented_jobs_are_answered_in_order():
    p = S7Protocol()
    with S7Peer() as peer:
        c, sock = connected(peer)
        try:
            w = p.build_write_request(S7Area.DB, peer.db_command, 0, S7WordLen.BYTE,
                                      b"\x11\x22\x33\x44")
            r = p.build_read_request(S7Area.DB, peer.db_command, 0, S7WordLen.BYTE, 4)
            sock.sendall(tpkt(w) + tpkt(r))  # both jobs in one segment
            wr, rr = recv_frames(sock, 2)
            assert wr[7 + 12] == 0x05 and wr[-1] == 0xFF
            assert rr[7 + 12] == 0x04 and rr[-4:] == b"\x11\x22\x33\x44"
            # a job split over two COTP DT fragments (the first without EOT)
            r2 = p.build_read_request(S7Area.DB, peer.db_command, 1, S7WordLen.BYTE, 2)
            sock.sendall(tpkt(r2[:9], eot=False))
            sock.sendall(tpkt(r2[9:]))
            (rep,) = recv_frames(sock, 1)
            assert rep[-2:] == b"\x22\x33"
        finally:
            c.disconnect()


@pytest.mark.parametrize("bad", [b"\x04\x00\x00\x10" + bytes(12),  # TPKT version 4
                                 bytes([3, 0, 0, 7, 2, 0x80, 0])])  # COTP disconnect
def test_bad_or_closing_client_is_dropped_and_the_server_goes_on(bad):
    with S7Peer() as peer:
        c, sock = connected(peer)
        sock.sendall(bad)
        sock.settimeout(2.0)
        rest = b""
        while chunk := sock.recv(4096):  # a DC for the disconnect, then the close
            rest += chunk
        if bad[0] == 3:
            assert rest[:4] == b"\x03\x00\x00\x0a" and rest[5] == 0xC0  # disconnect confirm
        else:
            assert rest == b""  # garbage: closed without a word
        c2, _ = connected(peer)
        try:
            assert len(c2.db_read(peer.db_status, 0, 4)) == 4
        finally:
            c2.disconnect()
        c.disconnect()
