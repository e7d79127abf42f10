"""Frame readers: python-can's socket read directly gives what python-can's recv gives."""

from __future__ import annotations

import math
import os
import select
import socket
import time

import can
import msgpack
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame
from can.interfaces.udp_multicast.utils import pack_message

from tmrctl.firmware.devices.base import Health
from tmrctl.firmware.devices.encoder.can_card import EncoderCard
from tmrctl.firmware.devices.encoder.frames import (
    BAD_FRAME,
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    BusFrameReader,
    BusFrameWriter,
    SocketcanFrameReader,
    UdpMulticastFrameReader,
    UdpMulticastFrameWriter,
    frame_reader,
    frame_writer,
    open_bus,
)
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator

GROUP = "239.74.163.5"

MESSAGES = [
    can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02\x03", is_extended_id=True),
    can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x4, is_error_frame=True, data=bytes(8), is_extended_id=True),
]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_bus(port: int) -> can.BusABC:
    return open_bus("udp_multicast", GROUP, {"port": port})


def wait_readable(sock_owner: can.BusABC, timeout: float = 2.0) -> None:
    select.select([sock_owner.fileno()], [], [], timeout)
    time.sleep(0.02)  # the rest of a burst


def drain(reader) -> list:
    out = []
    while (f := reader.recv()) is not None:
        out.append(f)
    return out


@pytest.fixture
def buses():
    port = free_udp_port()
    tx, rx_a, rx_b = udp_bus(port), udp_bus(port), udp_bus(port)
    yield port, tx, rx_a, rx_b
    for b in (tx, rx_a, rx_b):
        b.shutdown()


def test_readers_are_chosen_by_bus():
    port = free_udp_port()
    bus = udp_bus(port)
    virt = can.Bus(interface="virtual", channel="frames-choice")
    filtered = open_bus("udp_multicast", GROUP,
                        {"port": port, "can_filters": [{"can_id": 0x181, "can_mask": 0x7FF}]})
    try:
        readers = [frame_reader(bus), frame_reader(bus, direct=False), frame_reader(virt),
                   frame_reader(filtered)]
        assert [type(r) for r in readers] == [UdpMulticastFrameReader, BusFrameReader,
                                              BusFrameReader, BusFrameReader]
        for r in readers:
            r.close()
    finally:
        for b in (bus, virt, filtered):
            b.shutdown()


def test_udp_multicast_direct_reader_matches_python_can(buses):
    port, tx, rx_a, rx_b = buses
    direct, generic = frame_reader(rx_a), frame_reader(rx_b, direct=False)
    assert isinstance(direct, UdpMulticastFrameReader)
    try:
        assert direct.recv() is None and generic.recv() is None  # nothing pending
        fd_msg = can.Message(arbitration_id=0x181, data=bytes(12), is_fd=True,
                             is_extended_id=False)
        # python-can's bus refuses to send FD with fd=False: put it on the wire directly
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            raw.sendto(pack_message(fd_msg), (GROUP, port))
            for m in MESSAGES:
                tx.send(m)
        wait_readable(rx_a)
        got_direct = drain(direct)
        got_generic = []
        for _ in range(len(MESSAGES) + 1):  # python-can returns None for the FD frame
            f = generic.recv()
            if f is not None:
                got_generic.append(f)
        assert got_direct == got_generic
        assert [f[0] for f in got_direct] == [
            0x181, 0x7FF, 0x1ABCDEF | CAN_EFF_FLAG, 0x123 | CAN_RTR_FLAG,
            0x4 | CAN_EFF_FLAG | CAN_ERR_FLAG]
        assert got_direct[0][1] == bytes(range(8)) and got_direct[2][1] == b"\x01\x02\x03"
        assert all(type(d) is bytes for _, d in got_direct)
    finally:
        direct.close()
        generic.close()


def test_udp_multicast_garbage_is_one_bad_frame_not_an_error(buses):
    port, tx, rx_a, _ = buses
    direct = frame_reader(rx_a)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            # the bus is confined to lo: only what is sent through lo reaches it
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                           socket.inet_aton("127.0.0.1"))
            raw.sendto(b"\xc1garbage", (GROUP, port))  # 0xc1 is never valid msgpack
            raw.sendto(msgpack.packb({"arbitration_id": 5}), (GROUP, port))  # fields missing
            raw.sendto(msgpack.packb([1, 2, 3]), (GROUP, port))  # not a map
            too_big = {k: False for k in ("is_extended_id", "is_remote_frame",
                                          "is_error_frame", "is_fd")}
            too_big |= {"arbitration_id": 0x800, "data": b"", "timestamp": 0.0}
            raw.sendto(msgpack.packb(too_big), (GROUP, port))  # an 11-bit id > 0x7FF
        tx.send(MESSAGES[0])
        wait_readable(rx_a)
        got = drain(direct)
        assert [f[0] for f in got] == [BAD_FRAME] * 4 + [0x181]
        assert got[0][1] == b"\xc1garbage"
    finally:
        direct.close()


def test_socketcan_reader_decodes_kernel_frames():
    """The kernel's can_frame layout, as python-can builds it, on a datagram socket."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    reader = SocketcanFrameReader(b)
    try:
        assert reader.recv() is None
        for m in MESSAGES:
            a.send(build_can_frame(m))
        fd = can.Message(arbitration_id=0x99, data=bytes(range(12)), is_fd=True,
                         is_extended_id=False)
        a.send(build_can_frame(fd))
        a.send(b"\x01\x02\x03")  # a runt
        bad_len = bytearray(build_can_frame(MESSAGES[0]))
        bad_len[4] = 9  # a classic frame claiming 9 data bytes
        a.send(bytes(bad_len))
        got = drain(reader)
        expect = [(0x181, bytes(range(8))), (0x7FF, b""),
                  (0x1ABCDEF | CAN_EFF_FLAG, b"\x01\x02\x03"),
                  (0x123 | CAN_RTR_FLAG, bytes(4)),  # len = the DLC, as python-can reads it
                  (0x4 | CAN_EFF_FLAG | CAN_ERR_FLAG, bytes(8)),
                  (0x99, bytes(range(12)))]
        assert got[:6] == expect
        assert [f[0] for f in got[6:]] == [BAD_FRAME, BAD_FRAME]
        # the reader owns a duplicate of the socket: closing it leaves the bus's socket
        reader.close()
        a.send(build_can_frame(MESSAGES[0]))
        assert b.recv(64)[:4] == (0x181).to_bytes(4, "little")
    finally:
        a.close()
        b.close()


def run_card_sequence(card: EncoderCard, emu: EncoderCardEmulator, rx: can.BusABC) -> dict:
    """Wrap, loss, duplicates, gyro and a card reset through one reader."""
    t = 0.0
    out = []
    for k in range(60):
        t = k * 0.002
        if k == 10:
            emu.drop_next(2)
        if k == 20:
            emu.duplicate_next(3)
        if k == 30:
            emu.drop_next(1, "status")
        if k == 40:
            emu.reset_card()
        emu.publish(t, 3.0 * t - 1.0, -2.0 * t, 0.1 * math.sin(t))
        wait_readable(rx, 0.05) if k % 10 == 0 else None
        card.read(t + 0.001)
        out.append((card.count_l, card.count_r, card.samples))
    time.sleep(0.05)
    card.read(t + 0.002)
    names = ("frames", "samples", "lost", "duplicates", "unpaired", "bad_frames",
             "foreign_frames", "gyro_frames", "card_resets", "count_l", "count_r",
             "card_time_us", "yaw_rate")
    return {n: getattr(card, n) for n in names} | {"last": out[-1]}


def test_encoder_card_gives_the_same_counters_on_both_readers():
    """The same card traffic (each card on its own port) through the direct reader and
    through python-can's recv: identical counters, angles and clock."""
    results, kinds, opened = [], [], []
    try:
        for direct in (True, False):
            port = free_udp_port()
            tx, rx = udp_bus(port), udp_bus(port)
            opened += [tx, rx]
            emu = EncoderCardEmulator(bus=tx, counts_offset=2**32 - 3000)
            card = EncoderCard(interface="udp_multicast", channel=GROUP, bus=rx,
                               direct_socket=direct)
            card.configure()
            card.activate()
            kinds.append(card.reader_kind)
            results.append(run_card_sequence(card, emu, rx))
            card.cleanup()
    finally:
        for b in opened:
            b.shutdown()
    assert kinds == ["udp_multicast socket", "python-can recv"]
    a, b = results
    assert a == b
    assert a["lost"] >= 2 and a["duplicates"] >= 3 and a["card_resets"] == 1
    assert a["samples"] > 40 and a["gyro_frames"] > 40


def test_direct_reader_survives_a_closed_socket_and_reopens():
    port = free_udp_port()
    card = EncoderCard(interface="udp_multicast", channel=GROUP, bus_kwargs={"port": port},
                       reopen_backoff_s=0.01)
    card.configure()
    card.activate()
    tx = udp_bus(port)
    emu = EncoderCardEmulator(bus=tx)
    try:
        emu.publish(0.0, 0.0, 0.0)
        wait_readable(card.bus)
        card.read(0.0)
        assert card.health is Health.OK and card.reader_kind == "udp_multicast socket"
        card._reader._sock.close()  # the socket dies under the reader
        card.read(0.001)
        assert card.health is Health.LOST and card.bus_errors == 1
        card.read(0.05)  # after the backoff: a new bus, a new reader
        assert card.reopens == 1 and card.reader_kind == "udp_multicast socket"
        emu.publish(0.06, 1.0, 0.0)
        wait_readable(card.bus)
        card.read(0.06)
        assert card.health is Health.OK and card.theta_l == pytest.approx(1.0, abs=1e-3)
    finally:
        card.cleanup()
        tx.shutdown()
    assert card.reader_kind == "closed"


def test_udp_multicast_writer_sends_python_cans_datagram(buses):
    port, tx, rx_a, _ = buses
    w = frame_writer(tx)
    assert isinstance(w, UdpMulticastFrameWriter)
    assert isinstance(frame_writer(tx, direct=False), BusFrameWriter)
    sniff = socket.socket(fileno=os.dup(rx_a.fileno()))
    try:
        frames = [(0x181, bytes(range(8))), (0x7FF, b""), (0x183, b"\x01\x02\x03")]
        for fid, data in frames:
            w.send(fid, data)
        wait_readable(rx_a)
        for fid, data in frames:  # the very bytes python-can's send would put on the wire
            blob = sniff.recv(4096)
            want = pack_message(can.Message(arbitration_id=fid, data=data,
                                            is_extended_id=False))
            assert blob == want
        with pytest.raises(ValueError):
            w.send(0x800, b"")
        with pytest.raises(ValueError):
            w.send(0x100, bytes(9))
        w.send(0x182, b"\x05" * 8)  # and python-can's recv takes it
        wait_readable(rx_a)
        msg = rx_a.recv(1.0)
        assert msg.arbitration_id == 0x182 and bytes(msg.data) == b"\x05" * 8
    finally:
        sniff.close()
