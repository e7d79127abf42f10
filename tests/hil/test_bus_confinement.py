"""The udp_multicast stand-in bus stays on this machine (issue 11, finding 2).

A network namespace and a veth pair, both created by the test, play the LAN: a host
with address 10.213.N.2 sends forged COUNTS+STATUS datagrams, to the group and unicast
to the bus's port. Nothing leaves the machine (the veth's other end is ours). The
service's reader must get none of them, while a socket joined like python-can's on that
interface does (so the datagrams did arrive: the test could fail).
"""

from __future__ import annotations

import os
import select
import shutil
import socket
import subprocess
import sys
import time

import can
import pytest

from tmrctl.firmware.devices.encoder.can_card import EncoderCard
from tmrctl.firmware.devices.encoder.frames import BAD_FRAME, open_bus
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator

GROUP = "239.74.163.21"

SENDER = r"""
import socket, sys
from can import Message
from can.interfaces.udp_multicast.utils import pack_message
group, port, src, dst = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(src))
for i in range(20):
    forged = pack_message(Message(arbitration_id=0x181, is_extended_id=False,
                                  data=(10**9 + i).to_bytes(4, "little") * 2))
    s.sendto(forged, (group, port))   # to the group, through the veth
    s.sendto(forged, (dst, port))     # unicast to the robot's address on that link
print("sent")
"""


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def foreign_host():
    """(netns name, our address on the veth, the foreign host's address)."""
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("needs root and iproute2 to create a network namespace")
    n = os.getpid() % 250 + 1
    ns, ours, theirs = f"tmrlan{os.getpid()}", f"tmrv{os.getpid()}a", f"tmrv{os.getpid()}b"
    made = _ip("netns", "add", ns)
    if made.returncode != 0:
        pytest.skip(f"`ip netns add` is not permitted here: {made.stderr.strip()}")
    try:
        a, b = f"10.213.{n}.1", f"10.213.{n}.2"
        for cmd in (("link", "add", ours, "type", "veth", "peer", "name", theirs, "netns", ns),
                    ("addr", "add", f"{a}/30", "dev", ours), ("link", "set", ours, "up"),
                    ("-n", ns, "addr", "add", f"{b}/30", "dev", theirs),
                    ("-n", ns, "link", "set", theirs, "up")):
            r = _ip(*cmd)
            assert r.returncode == 0, f"ip {' '.join(cmd)}: {r.stderr}"
        yield ns, a, b
    finally:
        _ip("link", "del", ours)
        _ip("netns", "del", ns)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lan_listener(port: int, iface_addr: str) -> socket.socket:
    """What python-can does (bind ("", port), join the group) on the veth's interface."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind(("", port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 socket.inet_aton(GROUP) + socket.inet_aton(iface_addr))
    return s


def _drain_socket(s: socket.socket, want: int, timeout: float) -> list[tuple[bytes, tuple]]:
    got: list[tuple[bytes, tuple]] = []
    end = time.monotonic() + timeout
    while len(got) < want and time.monotonic() < end:
        if select.select([s], [], [], 0.05)[0]:
            got.append(s.recvfrom(4096))
    return got


def test_datagrams_from_another_host_never_reach_the_service(foreign_host):
    ns, ours, theirs = foreign_host
    port = _free_udp_port()
    card = EncoderCard(interface="udp_multicast", channel=GROUP, bus_kwargs={"port": port})
    card.configure()
    card.activate()
    stock = can.Bus(interface="udp_multicast", channel=GROUP, port=port, fd=False,
                    hop_limit=0)  # python-can as it opens the bus, for comparison
    lan = _lan_listener(port, ours)
    emu = EncoderCardEmulator(interface="udp_multicast", channel=GROUP,
                              bus_kwargs={"port": port})
    try:
        sent = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", SENDER,
                               GROUP, str(port), theirs, ours],
                              capture_output=True, text=True, timeout=30)
        assert sent.returncode == 0 and "sent" in sent.stdout, sent.stderr
        heard = _drain_socket(lan, 40, 1.0)
        stock_heard = 0
        while stock.recv(0.05) is not None:
            stock_heard += 1
        # The datagrams did arrive here from the foreign host: each socket bound like
        # python-can's took the 20 sent to the group, and one of the two (SO_REUSEPORT
        # balances unicast) each of the 20 sent to our address (the finding).
        assert {src for _, (src, _) in heard} == {theirs}
        assert len(heard) >= 20 and stock_heard >= 20 and len(heard) + stock_heard == 60
        # The service's reader takes nothing of it, but still hears the card on lo.
        emu.publish(0.0, 0.0, 0.0)
        frames = []
        end = time.monotonic() + 3.0
        while len(frames) < 2 and time.monotonic() < end:
            f = card.reader.recv()
            if f is None:
                time.sleep(0.005)
            else:
                frames.append(f)
        time.sleep(0.1)
        while (f := card.reader.recv()) is not None:
            frames.append(f)
        assert [fid for fid, _ in frames] == [0x181, 0x182]
        assert all(fid != BAD_FRAME for fid, _ in frames)
        assert all(data != (10**9).to_bytes(4, "little") * 2 for _, data in frames)
    finally:
        emu.close()
        lan.close()
        stock.shutdown()
        card.cleanup()


def test_confined_socket_options():
    """Joined on lo, sending through lo with TTL 0, bound to the group (not 0.0.0.0)."""
    port = _free_udp_port()
    bus = open_bus("udp_multicast", GROUP, {"port": port})
    try:
        s = bus._multicast._socket
        assert s.getsockname() == (GROUP, port)
        assert s.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        assert s.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
        assert socket.inet_ntoa(s.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) \
            == "127.0.0.1"
        # loopback multicast still works with TTL 0: a second member hears python-can's send
        other = open_bus("udp_multicast", GROUP, {"port": port})
        try:
            bus.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
            msg = other.recv(2.0)
            assert msg is not None and msg.arbitration_id == 0x181
        finally:
            other.shutdown()
    finally:
        bus.shutdown()
