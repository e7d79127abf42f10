"""CAN frames on the per-tick path without ``can.Message`` objects (read; bench: send).

python-can opens the bus (the interface is chosen by name from the config, as always);
this module only reads the frames it delivers. ``bus.recv(0)`` costs a ``select``, a
``recvmsg`` with ancillary timestamp, a decode and a ``can.Message`` per frame: on this
machine about 25 us a frame inside the loop, which is half of a tick's budget. For the
two transports the service uses, a ``FrameReader`` reads the socket that python-can
opened directly, with one non-blocking ``recv_into`` a frame:

* **socketcan** (the robot): the kernel's ``struct can_frame`` (16 bytes: ``can_id`` u32
  with the EFF/RTR/ERR flag bits, ``len`` u8, 3 bytes padding, 8 data bytes), or a
  72-byte ``canfd_frame`` where the socket delivers FD frames;
* **udp_multicast** (tests and the HIL bench): python-can's datagram, a msgpack map with
  the fields of ``can.Message`` (``can.interfaces.udp_multicast.utils.pack_message``).
  As python-can does on a bus opened with ``fd=False``, FD frames are skipped.

Any other interface, or a bus with software receive filters, uses ``BusFrameReader``
(``bus.recv(0)``). Every reader returns the same thing: ``None`` when no frame is
pending, else ``(can_id, data)`` with ``can_id`` in SocketCAN form (11/29-bit id plus
``CAN_EFF_FLAG``, ``CAN_RTR_FLAG``, ``CAN_ERR_FLAG``) and ``data`` as bytes. A datagram
that does not decode as a frame is returned as ``(BAD_FRAME, raw)`` so that the caller
counts it; a broken socket raises ``OSError`` (the caller reopens the bus).

``open_bus`` is how every part of tmrctl opens a bus: on udp_multicast it confines
python-can's socket to this machine (``confine_to_loopback``), because python-can binds
``0.0.0.0:<port>`` and joins the group on the default (external) interface, so that any
host on the LAN could put frames on the stand-in bus.

The sending side (``frame_writer``, used by the HIL bench's card emulator) is the same
idea: on udp_multicast the datagram python-can's ``send`` would build (a test checks
the bytes), sent on python-can's socket; ``bus.send`` otherwise.
"""

from __future__ import annotations

import os
import socket
import struct
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any

import can

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
BAD_FRAME = -1  # can_id of a datagram that is not a frame

CAN_MTU = 16
CANFD_MTU = 72
_CAN_HEADER = struct.Struct("=IB")  # can_id, len (then 3 bytes, then data at offset 8)
_DONTWAIT = socket.MSG_DONTWAIT

Frame = tuple[int, bytes]


def socketcan_id(arbitration_id: int, extended: bool, remote: bool, error: bool) -> int:
    """The SocketCAN ``can_id`` word of a frame with these python-can attributes."""
    return (arbitration_id | (CAN_EFF_FLAG if extended else 0)
            | (CAN_RTR_FLAG if remote else 0) | (CAN_ERR_FLAG if error else 0))


class FrameReader(ABC):
    """One small interface: ``recv()`` -> ``(can_id, data)`` or None, never blocking."""

    kind = "abstract"

    @abstractmethod
    def recv(self) -> Frame | None:
        """The next pending frame, or None when there is none now."""

    def close(self) -> None:  # noqa: B027 - a default: most readers hold nothing
        """Release what the reader holds (not the bus: python-can owns that)."""


class BusFrameReader(FrameReader):
    """Any python-can bus, through ``bus.recv(0)``."""

    kind = "python-can recv"

    def __init__(self, bus: can.BusABC) -> None:
        self._recv = bus.recv

    def recv(self) -> Frame | None:
        msg = self._recv(0.0)
        if msg is None:
            return None
        return (socketcan_id(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
                             msg.is_error_frame), bytes(msg.data))


class _SocketFrameReader(FrameReader):
    """Reads a duplicate of python-can's socket with MSG_DONTWAIT.

    The duplicate has Python's default (blocking) mode, so ``recv_into`` with
    MSG_DONTWAIT (BlockingIOError: no frame) never waits first, whatever timeout
    python-can set on its own socket object; both share the kernel socket, so no frame
    is seen twice."""

    def __init__(self, sock: socket.socket, size: int) -> None:
        self._sock = socket.socket(fileno=os.dup(sock.fileno()))
        self._buf = bytearray(size)
        self._view = memoryview(self._buf)
        self._size = size

    def close(self) -> None:
        self._view.release()
        self._sock.close()


class SocketcanFrameReader(_SocketFrameReader):
    """python-can's socketcan bus: kernel ``can_frame`` / ``canfd_frame`` records."""

    kind = "socketcan raw socket"

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(sock, CANFD_MTU)

    def recv(self) -> Frame | None:
        try:  # no helper call: this runs for every frame and once more a tick
            n = self._sock.recv_into(self._buf, self._size, _DONTWAIT)
        except BlockingIOError:
            return None
        if n != CAN_MTU and n != CANFD_MTU:
            return (BAD_FRAME, bytes(self._view[:n]))
        can_id, length = _CAN_HEADER.unpack_from(self._buf)
        if length > n - 8:
            return (BAD_FRAME, bytes(self._view[:n]))
        return (can_id, bytes(self._view[8:8 + length]))


class UdpMulticastFrameReader(_SocketFrameReader):
    """python-can's udp_multicast bus: one msgpack map a datagram."""

    kind = "udp_multicast socket"

    def __init__(self, sock: socket.socket, max_buffer: int = 4096, fd: bool = False) -> None:
        import msgpack  # python-can's own dependency for this interface

        super().__init__(sock, max_buffer)
        self._unpackb = msgpack.unpackb
        self._fd = fd

    def recv(self) -> Frame | None:
        sock, buf, size, view = self._sock, self._buf, self._size, self._view
        while True:
            try:  # no helper call: this runs for every frame and once more a tick
                n = sock.recv_into(buf, size, _DONTWAIT)
            except BlockingIOError:
                return None
            try:
                d = self._unpackb(view[:n])
                if not self._fd and d.get("is_fd"):
                    continue  # what python-can does on a bus without FD
                aid, ext, data = d["arbitration_id"], d["is_extended_id"], d["data"]
                if not 0 <= aid <= (CAN_EFF_MASK if ext else 0x7FF):
                    return (BAD_FRAME, bytes(view[:n]))  # python-can's check refuses it
                if type(data) is not bytes:
                    # bytes(N) of an int N would be N zero bytes: only a byte string or a
                    # list of byte values (what pack_message may carry) is a payload
                    if type(data) is not list or len(data) > 64:
                        return (BAD_FRAME, bytes(view[:n]))
                    data = bytes(data)  # ValueError/TypeError unless all are 0..255 ints
                if len(data) > 64:
                    return (BAD_FRAME, bytes(view[:n]))
                # socketcan_id, inline (the flags' truth, as there)
                return ((aid | (CAN_EFF_FLAG if ext else 0)
                         | (CAN_RTR_FLAG if d["is_remote_frame"] else 0)
                         | (CAN_ERR_FLAG if d["is_error_frame"] else 0)), data)
            except Exception:  # noqa: BLE001 - any undecodable datagram is one bad frame
                return (BAD_FRAME, bytes(view[:n]))


# Linux socket options the socket module does not name (linux/in.h, linux/in6.h).
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def loopback_multicast_socket(group: str, port: int) -> socket.socket:
    """A UDP socket on multicast ``group``:``port`` that only this machine can reach.

    python-can's ``GeneralPurposeUdpMulticastBus`` takes no interface: it binds
    ``("", port)`` (so unicast datagrams to any address of the host are delivered too) and
    joins the group with ``INADDR_ANY`` (the kernel picks the external interface). Here,
    with the same options python-can sets otherwise (SO_REUSEADDR/PORT, SO_TIMESTAMPNS):

    * bound to the *group* address, so that only datagrams addressed to the group reach
      the socket, never unicast to one of the host's addresses;
    * the group joined on ``lo`` only (interface 127.0.0.1 / the index of ``lo``), with
      ``IP_MULTICAST_ALL`` off, so that the group's datagrams arriving on any other
      interface are not delivered to this socket even when another program on the host
      has joined the group there;
    * ``IP_MULTICAST_IF`` 127.0.0.1 and TTL (hop limit) 0: what it sends leaves through
      ``lo`` and is never put on a wire; multicast loop stays on, so the kernel still
      delivers it to the other members on this machine.

    Raises OSError when the host cannot do this (e.g. IPv6 multicast on a ``lo``
    without the MULTICAST flag): refusing is safer than falling back to the LAN."""
    infos = socket.getaddrinfo(group, port, type=socket.SOCK_DGRAM)
    if not infos:
        raise OSError(f"cannot resolve multicast group {group!r}")
    family = infos[0][0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        packed = socket.inet_pton(family, group)
        if family == socket.AF_INET:
            lo = socket.inet_aton("127.0.0.1")
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
            sock.bind((group, port))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, packed + lo)
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        else:
            lo_index = socket.if_nametoindex("lo")
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, lo_index)
            sock.bind((group, port, 0, lo_index))
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP,
                            packed + struct.pack("@I", lo_index))
            sock.setsockopt(socket.IPPROTO_IPV6, IPV6_MULTICAST_ALL, 0)
    except OSError:
        sock.close()
        raise
    return sock


def confine_to_loopback(bus: can.BusABC) -> None:
    """Replace the socket of python-can's udp_multicast ``bus`` by one that only this
    machine can reach (``loopback_multicast_socket``). A socket cannot be rebound, so a
    new one takes the place of python-can's, which is closed. Raises OSError (also when
    python-can's internals are not what this was written for: python-can 4.x)."""
    mc = getattr(bus, "_multicast", None)
    old = getattr(mc, "_socket", None)
    if not isinstance(old, socket.socket) or not hasattr(mc, "group"):
        raise OSError("udp_multicast bus without the python-can 4.x socket layout")
    new = loopback_multicast_socket(mc.group, mc.port)
    mc._socket = new
    mc.timestamp_nanosecond = True
    mc.received_ancillary_buffer_size = socket.CMSG_SPACE(mc.received_timestamp_struct_size)
    mc._last_send_timeout = None
    old.close()


def open_bus(interface: str, channel: str | int,
             kwargs: Mapping[str, Any] | None = None) -> can.BusABC:
    """``can.Bus`` as tmrctl opens it. udp_multicast: no FD (platform.md), hop limit 0,
    and confined to this machine (``confine_to_loopback``)."""
    kw = dict(kwargs or {})
    if interface != "udp_multicast":
        return can.Bus(interface=interface, channel=channel, **kw)
    kw.setdefault("fd", False)
    kw["hop_limit"] = 0
    bus = can.Bus(interface=interface, channel=channel, **kw)
    try:
        confine_to_loopback(bus)
    except OSError:
        bus.shutdown()
        raise
    return bus


def frame_reader(bus: can.BusABC, direct: bool = True) -> FrameReader:
    """The fastest reader for this bus; ``BusFrameReader`` unless ``direct`` applies."""
    if direct and not getattr(bus, "filters", None):
        name = type(bus).__name__
        sock: Any = None
        if name == "SocketcanBus":
            sock = getattr(bus, "socket", None)
            if isinstance(sock, socket.socket):
                return SocketcanFrameReader(sock)
        elif name == "UdpMulticastBus":
            mc = getattr(bus, "_multicast", None)  # python-can 4.x internals
            sock = getattr(mc, "_socket", None)
            if isinstance(sock, socket.socket):
                fd = getattr(bus, "protocol", None) is can.CanProtocol.CAN_FD
                return UdpMulticastFrameReader(sock, getattr(mc, "max_buffer", 4096), fd)
    return BusFrameReader(bus)


class FrameWriter(ABC):
    """One small interface: ``send(arbitration_id, data)`` of an 11-bit data frame."""

    kind = "abstract"

    @abstractmethod
    def send(self, arbitration_id: int, data: bytes) -> None:
        """Put one frame on the bus (raises on a send failure)."""


class BusFrameWriter(FrameWriter):
    """Any python-can bus, through ``bus.send(can.Message(...))``."""

    kind = "python-can send"

    def __init__(self, bus: can.BusABC) -> None:
        self._send = bus.send

    def send(self, arbitration_id: int, data: bytes) -> None:
        self._send(can.Message(arbitration_id=arbitration_id, data=data,
                               is_extended_id=False))


class UdpMulticastFrameWriter(FrameWriter):
    """python-can's udp_multicast datagram (``pack_message`` of the same Message), sent
    on the bus's own socket to its group."""

    kind = "udp_multicast socket"

    def __init__(self, sock: socket.socket, destination: Any) -> None:
        import msgpack

        self._sendto = sock.sendto
        self._dest = destination
        self._packb = msgpack.packb

    def send(self, arbitration_id: int, data: bytes) -> None:
        if not 0 <= arbitration_id <= 0x7FF or len(data) > 8:
            raise ValueError(f"not an 11-bit CAN data frame: id {arbitration_id:#x}, "
                             f"{len(data)} bytes")
        blob = self._packb({
            "timestamp": 0.0, "arbitration_id": arbitration_id, "is_extended_id": False,
            "is_remote_frame": False, "is_error_frame": False, "channel": None,
            "dlc": len(data), "data": data, "is_fd": False, "bitrate_switch": False,
            "error_state_indicator": False}, use_bin_type=True)
        self._sendto(blob, self._dest)


def frame_writer(bus: can.BusABC, direct: bool = True) -> FrameWriter:
    """The fastest writer for this bus (``BusFrameWriter`` unless ``direct`` applies)."""
    if direct and type(bus).__name__ == "UdpMulticastBus":
        mc = getattr(bus, "_multicast", None)  # python-can 4.x internals
        sock = getattr(mc, "_socket", None)
        dest = getattr(mc, "_send_destination", None)
        if isinstance(sock, socket.socket) and dest is not None:
            return UdpMulticastFrameWriter(sock, dest)
    return BusFrameWriter(bus)
