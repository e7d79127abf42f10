"""sd_notify against a real AF_UNIX datagram socket (path and abstract namespace)."""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import threading
import time
import uuid

import pytest

from tmrctl.firmware.runtime.sdnotify import SdNotifier


@pytest.fixture
def path_receiver():
    """A datagram socket bound to a short path (sun_path is limited to 108 bytes)."""
    d = tempfile.mkdtemp(prefix="sdn", dir="/tmp")
    path = os.path.join(d, "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(1.0)
    yield sock, path
    sock.close()
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def abstract_receiver():
    name = f"tmrctl-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(1.0)
    yield sock, "@" + name
    sock.close()


def drain(sock: socket.socket) -> list[str]:
    """Every datagram already queued."""
    out = []
    sock.settimeout(0.05)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except (TimeoutError, BlockingIOError):
        pass
    sock.settimeout(1.0)
    return out


def test_ready_status_stopping_on_path_socket(path_receiver):
    sock, path = path_receiver
    env = {"NOTIFY_SOCKET": path}
    n = SdNotifier(env)
    assert n.enabled and not n.watchdog_enabled
    assert n.ready()
    assert sock.recv(4096) == b"READY=1"
    assert n.ready(status="running at 500 Hz")
    assert sock.recv(4096) == b"READY=1\nSTATUS=running at 500 Hz"
    assert n.status("PLC lost\nreconnecting")
    assert sock.recv(4096) == b"STATUS=PLC lost reconnecting"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    assert n.watchdog() is False  # no WATCHDOG_USEC: no pings
    assert drain(sock) == []
    assert n.sent == 4 and n.errors == 0
    n.close()
    n.close()
    assert n.ready() is False


def test_abstract_namespace_address(abstract_receiver):
    sock, name = abstract_receiver
    assert name.startswith("@")
    n = SdNotifier({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "2000000"})
    assert n.address.startswith("\0")
    assert n.ready("up")
    assert sock.recv(4096) == b"READY=1\nSTATUS=up"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"


def test_watchdog_rate_limited_to_half_interval(path_receiver):
    sock, path = path_receiver
    now = [50.0]
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    n = SdNotifier(env, clock=lambda: now[0])
    assert n.watchdog_enabled and n.watchdog_interval_s == pytest.approx(0.5)
    sent_at = []
    for i in range(0, 2000):  # 2 s in 1 ms steps
        now[0] = 50.0 + i * 0.001
        if n.watchdog():
            sent_at.append(round(now[0] - 50.0, 6))
    assert sent_at == [0.0, 0.5, 1.0, 1.5]
    assert drain(sock) == ["WATCHDOG=1"] * 4


def test_watchdog_real_clock_and_cheap(path_receiver):
    sock, path = path_receiver
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})  # ping every 0.1 s
    t_end = time.monotonic() + 0.35
    calls = 0
    while time.monotonic() < t_end:
        n.watchdog()
        calls += 1
    got = drain(sock)
    assert 3 <= len(got) <= 5 and set(got) == {"WATCHDOG=1"}
    # not due: a clock read and a float compare; generous bound on the mean cost
    t_a = time.perf_counter()
    for _ in range(100000):
        n.watchdog()
    per_call = (time.perf_counter() - t_a) / 100000
    assert per_call < 5e-6, per_call


def test_watchdog_for_another_pid_or_bad_value_is_off(path_receiver):
    sock, path = path_receiver
    other = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert not other.watchdog_enabled and other.watchdog() is False
    bad = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "soon"})
    assert not bad.watchdog_enabled and bad.problems
    assert drain(sock) == []


def test_noop_without_notify_socket():
    n = SdNotifier({})
    assert not n.enabled
    assert n.ready("x") is False and n.status("x") is False
    assert n.watchdog() is False and n.stopping() is False
    assert n.sent == 0 and n.errors == 0
    bad = SdNotifier({"NOTIFY_SOCKET": "relative/path"})
    assert not bad.enabled and bad.problems and bad.ready() is False


def test_unset_environment_hides_socket_from_children(path_receiver):
    _, path = path_receiver
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "OTHER": "1"}
    n = SdNotifier(env, unset_environment=True)
    assert env == {"OTHER": "1"} and n.enabled and n.watchdog_enabled


def test_errors_counted_never_raised():
    d = tempfile.mkdtemp(prefix="sdn", dir="/tmp")
    try:
        n = SdNotifier({"NOTIFY_SOCKET": os.path.join(d, "nobody-listens")})
        assert n.enabled
        assert n.ready() is False and n.status("x") is False
        assert n.errors == 2 and "FileNotFoundError" in n.last_error
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_full_receiver_queue_does_not_block(path_receiver):
    sock, path = path_receiver
    n = SdNotifier({"NOTIFY_SOCKET": path})
    done = threading.Event()

    def flood():
        for i in range(5000):
            n.status(f"tick {i}")
        done.set()

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    assert done.wait(5.0), "status() blocked on a full socket"
    assert n.sent >= 1 and n.errors >= 1 and n.sent + n.errors == 5000
    assert "BlockingIOError" in n.last_error
