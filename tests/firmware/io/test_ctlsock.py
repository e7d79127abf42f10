"""Control socket: a real Unix-domain socket in tmp_path, served by polling."""

from __future__ import annotations

import contextlib
import json
import os
import random
import socket
import stat
import statistics
import threading
import time

import pytest

from tmrctl.firmware.cli import ctl as ctl_client
from tmrctl.firmware.devices.base import DeviceError
from tmrctl.firmware.devices.gnss.quality import Quality
from tmrctl.firmware.io.control_socket import ControlSocketServer
from tmrctl.firmware.safety.supervisor import Supervisor, SupervisorInputs


def make_supervisor() -> Supervisor:
    sup = Supervisor()
    inp = SupervisorInputs()
    inp.inner_period_s = 0.002
    inp.encoder_age_s = 0.0
    inp.plc_link_up = True
    inp.plc_drive_ready = True
    inp.gnss_quality = Quality.FIXED
    inp.gnss_age_s = 0.05
    sup.step(0.0, inp)
    return sup


def service_handler(sup: Supervisor, log: list | None = None):
    """What the loop service does: map socket commands onto the supervisor."""

    def handler(cmd: str, args: dict) -> dict:
        if log is not None:
            log.append((cmd, args))
        if cmd == "status":
            return {"status": sup.status()}
        if cmd == "start" and args["trajectory"] not in ("figure8", "circle", "line"):
            if not os.path.isfile(args["trajectory"]):
                return {"ok": False, "error": f"no trajectory {args['trajectory']!r}"}
        ok, msg = getattr(sup, cmd)()
        return {"ok": ok, "message": msg} if ok else {"ok": False, "error": msg}

    return handler


@pytest.fixture
def sock_path(tmp_path):
    return str(tmp_path / "ctl.sock")


@contextlib.contextmanager
def serving(server: ControlSocketServer):
    """The control loop: poll the server every 0.5 ms in one thread."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            server.poll()
            time.sleep(0.0005)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        yield server
    finally:
        stop.set()
        th.join(2.0)


def connect(path: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(path)
    s.setblocking(False)
    return s


def read_lines(server, s: socket.socket, n: int, timeout: float = 2.0):
    """Poll the server (from this thread) until n reply lines or EOF arrive on s."""
    buf = b""
    eof = False
    deadline = time.monotonic() + timeout
    while buf.count(b"\n") < n and time.monotonic() < deadline:
        server.poll()
        try:
            chunk = s.recv(65536)
        except BlockingIOError:
            time.sleep(0.0005)
            continue
        except ConnectionResetError:
            eof = True
            break
        if not chunk:
            eof = True
            break
        buf += chunk
    return [json.loads(x) for x in buf.split(b"\n") if x], eof


def wait_eof(server, s: socket.socket, timeout: float = 2.0) -> bytes:
    """Poll until the server closes s; returns what was read before EOF."""
    buf = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        server.poll()
        try:
            chunk = s.recv(65536)
        except BlockingIOError:
            time.sleep(0.0005)
            continue
        except ConnectionResetError:
            return buf
        if not chunk:
            return buf
        buf += chunk
    raise AssertionError(f"server did not close the connection; got {buf[:200]!r}")


def test_status_arm_start_round_trip(sock_path):
    sup = make_supervisor()
    with ControlSocketServer(sock_path, handler=service_handler(sup)) as srv, serving(srv):
        reply = ctl_client.request(sock_path, "status")
        assert reply["ok"] is True and isinstance(reply["id"], int)
        assert reply["status"]["state"] == "DISARMED"
        refused = ctl_client.request(sock_path, "start", trajectory="figure8")
        assert refused["ok"] is False and "not armed" in refused["error"]
        assert ctl_client.request(sock_path, "arm") == {
            "ok": True,
            "id": refused["id"] + 1,
            "message": "armed",
        }
        assert ctl_client.request(sock_path, "status")["status"]["state"] == "ARMED"
        missing = ctl_client.request(sock_path, "start")
        assert missing["ok"] is False and "missing field 'trajectory'" in missing["error"]
        assert ctl_client.request(sock_path, "start", trajectory="figure8")["ok"] is True
        assert sup.state.name == "RUNNING"
        assert ctl_client.request(sock_path, "stop")["message"] == "stopping"
        assert ctl_client.request(sock_path, "disarm")["ok"] is True
    assert srv.stats()["requests"] == 8


def test_socket_file_mode(sock_path, tmp_path):
    old = os.umask(0o022)
    try:
        with ControlSocketServer(sock_path, handler=lambda c, a: {}) as srv:
            st = os.stat(sock_path)
            assert stat.S_ISSOCK(st.st_mode)
            assert stat.S_IMODE(st.st_mode) == 0o660
            assert srv.path == sock_path
        other = str(tmp_path / "private.sock")
        with ControlSocketServer(other, 0o600, handler=lambda c, a: {}):
            assert stat.S_IMODE(os.stat(other).st_mode) == 0o600
    finally:
        os.umask(old)


@pytest.mark.parametrize(
    ("line", "expect"),
    [
        (b'{"cmd": "status"', "malformed JSON"),
        (b"not json at all", "malformed JSON"),
        (b'["status"]', "must be a JSON object, got list"),
        (b"42", "must be a JSON object, got int"),
        (b'{"id": 5}', "missing field 'cmd'"),
        (b'{"cmd": 3, "id": 5}', "field 'cmd' must be a string"),
        (b'{"cmd": "fly", "id": 5}', "unknown cmd 'fly'"),
        (b'{"cmd": "status", "verbose": true, "id": 5}', "'verbose' is unknown field"),
        (b'{"cmd": "arm", "trajectory": "line", "id": 5}', "only valid for start"),
        (b'{"cmd": "start", "id": 5}', "missing field 'trajectory'"),
        (b'{"cmd": "start", "trajectory": 8, "id": 5}', "'trajectory' must be a string"),
        (b'{"cmd": "start", "trajectory": "", "id": 5}', "'trajectory' must be 1.."),
        (b'{"cmd": "start", "trajectory": "rel/x.csv", "id": 5}', "absolute path"),
        (b'{"cmd": "status", "v": 2, "id": 5}', "unsupported protocol version 2"),
        (b"\xff\xfe\x00garbage", "not valid UTF-8"),
    ],
)
def test_bad_requests_get_error_replies(sock_path, line, expect):
    calls = []
    with ControlSocketServer(sock_path, handler=service_handler(make_supervisor(), calls)) as srv:
        s = connect(sock_path)
        s.sendall(line + b"\n" + b'{"cmd": "status", "id": "after"}\n')
        (bad, good), eof = read_lines(srv, s, 2)
        assert bad["ok"] is False and expect in bad["error"], bad
        if b'"id": 5' in line:
            assert bad["id"] == 5
        assert good["ok"] is True and good["id"] == "after"  # the connection still works
        assert calls == [("status", {})]  # the handler never saw the bad request
        s.close()


def test_binary_garbage_and_blank_lines(sock_path):
    rng = random.Random(1)
    with ControlSocketServer(sock_path, handler=lambda c, a: {"status": {}}) as srv:
        s = connect(sock_path)
        garbage = bytes(b for b in rng.randbytes(3000) if b != 0x0A)
        s.sendall(garbage + b"\n\r\n\n" + b'{"cmd":"status"}\r\n')
        replies, eof = read_lines(srv, s, 2)
        assert len(replies) == 2 and not eof
        assert replies[0]["ok"] is False
        assert "UTF-8" in replies[0]["error"] or "JSON" in replies[0]["error"]
        assert replies[1]["ok"] is True
        s.close()


def test_handler_exception_and_bad_return_become_error_replies(sock_path):
    def handler(cmd, args):
        if cmd == "arm":
            raise RuntimeError("boom")
        if cmd == "disarm":
            return ["not", "a", "dict"]
        if cmd == "stop":
            return {"ok": False, "message": "nothing to stop"}
        return {"status": {"x": float("nan"), "y": 1.5}}

    with ControlSocketServer(sock_path, handler=handler) as srv:
        s = connect(sock_path)
        s.sendall(b'{"cmd":"arm"}\n{"cmd":"disarm"}\n{"cmd":"stop"}\n{"cmd":"status"}\n')
        (a, d, st, ok), _ = read_lines(srv, s, 4)
        assert a["ok"] is False and "internal error in 'arm': RuntimeError: boom" in a["error"]
        assert d["ok"] is False and "returned list" in d["error"]
        assert st == {"ok": False, "id": None, "message": "nothing to stop",
                      "error": "nothing to stop"}
        assert ok == {"ok": True, "id": None, "status": {"x": None, "y": 1.5}}
        assert srv.handler_errors == 2
        s.close()


def test_oversize_line_gets_error_and_is_disconnected(sock_path):
    with ControlSocketServer(sock_path, handler=lambda c, a: {}) as srv:
        s = connect(sock_path)
        s.sendall(b"x" * 5000)
        data = wait_eof(srv, s)
        reply = json.loads(data.split(b"\n")[0])
        assert reply["ok"] is False and "longer than 4096 bytes" in reply["error"]
        # a long line that does contain a newline, arriving in one piece
        s2 = connect(sock_path)
        s2.sendall(b'{"cmd":"status","id":"' + b"y" * 4200 + b'"}\n')
        data = wait_eof(srv, s2)
        assert "longer than 4096" in json.loads(data.split(b"\n")[0])["error"]
        assert srv.dropped_oversize == 2 and srv.client_count == 0
        # exactly max_line bytes is fine
        s3 = connect(sock_path)
        body = b'{"cmd":"status","id":"'
        line = body + b"z" * (4096 - len(body) - 2) + b'"}'
        assert len(line) == 4096
        s3.sendall(line + b"\n")
        (reply,), eof = read_lines(srv, s3, 1)
        assert reply["ok"] is True and not eof
        for x in (s, s2, s3):
            x.close()


def test_silent_client_is_dropped_after_idle_timeout(sock_path):
    with ControlSocketServer(sock_path, handler=lambda c, a: {}, idle_timeout_s=0.3) as srv:
        silent = connect(sock_path)
        good = connect(sock_path)
        t0 = time.monotonic()
        good.sendall(b'{"cmd":"status"}\n')
        (reply,), _ = read_lines(srv, good, 1)
        assert reply["ok"] is True
        data = wait_eof(srv, silent, timeout=3.0)
        assert time.monotonic() - t0 >= 0.3
        assert b"idle" in data
        assert srv.dropped_idle >= 1
        silent.close()
        good.close()


def _poll_until_no_clients(srv, accepted):
    deadline = time.monotonic() + 2.0
    while (srv.client_count or srv.accepted < accepted) and time.monotonic() < deadline:
        srv.poll()
        time.sleep(0.001)
    assert srv.client_count == 0


def test_client_disconnecting_mid_line_is_dropped(sock_path):
    calls = []
    with ControlSocketServer(sock_path, handler=lambda c, a: calls.append(c) or {}) as srv:
        s = connect(sock_path)
        s.sendall(b'{"cmd": "arm", "id')
        s.close()
        _poll_until_no_clients(srv, 1)
        assert srv.dropped_partial == 1
        assert calls == []
        # a complete line then half a line, gone before the reply
        s = connect(sock_path)
        s.sendall(b'{"cmd": "status"}\n{"cmd": "ar')
        s.close()
        _poll_until_no_clients(srv, 2)
        assert calls == ["status"]  # the complete line was served, the half one not
        assert srv.dropped_partial + srv.dropped_broken == 2
        good = connect(sock_path)
        good.sendall(b'{"cmd": "status"}\n')
        (reply,), _ = read_lines(srv, good, 1)
        assert reply["ok"] is True
        good.close()


def test_half_closed_client_gets_its_reply(sock_path):
    with ControlSocketServer(sock_path, handler=lambda c, a: {"message": c}) as srv:
        s = connect(sock_path)
        s.sendall(b'{"cmd":"stop","id":1}\n{"cmd":"arm","id":2}\n')
        s.shutdown(socket.SHUT_WR)
        data = wait_eof(srv, s)
        replies = [json.loads(x) for x in data.splitlines()]
        assert [r["message"] for r in replies] == ["stop", "arm"]
        s.close()


def test_poll_stays_fast_under_abuse_and_good_client_still_served(sock_path):
    rng = random.Random(7)
    with ControlSocketServer(
        sock_path, handler=lambda c, a: {"status": {"n": 1}}, idle_timeout_s=60.0
    ) as srv:
        silent = connect(sock_path)  # noqa: F841 - connects and sends nothing
        garbage = connect(sock_path)
        flood = connect(sock_path)  # sends many good requests and never reads
        trickle = connect(sock_path)  # sends one byte at a time
        oversize = [connect(sock_path) for _ in range(3)]
        srv.poll()
        costs = []
        for k in range(3000):
            if k % 3 == 0:
                with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionError):
                    garbage.send(bytes(rng.randrange(256) for _ in range(64)))
            if k % 2 == 0:
                with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionError):
                    flood.send(b'{"cmd":"status"}\n' * 20)
            with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionError):
                trickle.send(b"{"[:1] if k % 100 else b"\n")
            if k < 3:
                oversize[k].send(b"a" * 6000)
            t0 = time.perf_counter()
            srv.poll()
            costs.append(time.perf_counter() - t0)
        median = statistics.median(costs)
        assert median < 200e-6, f"median poll cost {median * 1e6:.0f} us"
        assert srv.requests > 100
        assert srv.dropped_oversize == 3
        good = connect(sock_path)
        good.sendall(b'{"cmd":"status","id":"good"}\n')
        (reply,), _ = read_lines(srv, good, 1)
        assert reply == {"ok": True, "id": "good", "status": {"n": 1}}
        print(f"median poll {median * 1e6:.1f} us, stats {srv.stats()}")


def test_idle_poll_is_cheap(sock_path):
    with ControlSocketServer(sock_path, handler=lambda c, a: {}) as srv:
        clients = [connect(sock_path) for _ in range(4)]
        srv.poll()
        costs = []
        for _ in range(2000):
            t0 = time.perf_counter()
            srv.poll()
            costs.append(time.perf_counter() - t0)
        assert statistics.median(costs) < 50e-6
        for c in clients:
            c.close()


def test_client_limit_evicts_the_longest_idle_client(sock_path):
    with ControlSocketServer(sock_path, handler=lambda c, a: {}, max_clients=8) as srv:
        kept = [connect(sock_path) for _ in range(8)]
        for _ in range(20):
            srv.poll()
        assert srv.client_count == 8
        for c in kept[1:]:  # all but the first have completed a request since
            c.sendall(b'{"cmd":"status"}\n')
            (reply,), _ = read_lines(srv, c, 1)
            assert reply["ok"] is True
        extra = connect(sock_path)
        extra.sendall(b'{"cmd":"status"}\n')
        (reply,), _ = read_lines(srv, extra, 1)
        assert reply["ok"] is True  # the new connection is answered, not refused
        data = wait_eof(srv, kept[0])  # the one idle the longest made room
        assert "evicted" in json.loads(data.splitlines()[0])["error"]
        assert srv.evicted == 1 and srv.rejected_clients == 0 and srv.client_count == 8
        for c in kept[1:]:  # the others still work
            c.sendall(b'{"cmd":"status"}\n')
            (reply,), _ = read_lines(srv, c, 1)
            assert reply["ok"] is True
        for c in [*kept, extra]:
            c.close()


def test_a_dripping_client_cannot_hold_its_line_open(sock_path):
    """One byte at a time does not reset the deadline of a complete line."""
    with ControlSocketServer(sock_path, handler=lambda c, a: {}, line_timeout_s=0.4,
                             idle_timeout_s=30.0) as srv:
        drip = connect(sock_path)
        t0 = time.monotonic()
        buf = b""
        while time.monotonic() - t0 < 3.0:
            with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionError):
                drip.send(b" ")
            srv.poll()
            try:
                chunk = drip.recv(4096)
            except BlockingIOError:
                time.sleep(0.02)
                continue
            except ConnectionResetError:
                break
            if not chunk:
                break
            buf += chunk
        assert 0.4 <= time.monotonic() - t0 < 2.0
        assert b"not completed within 0.4 s" in buf and srv.dropped_line_timeout == 1
        drip.close()


def test_slow_and_silent_clients_cannot_lock_the_operator_out(sock_path):
    """Finding 5: eight slow-drip and eight silent connections; stop and status from a
    new client are answered promptly, every time."""
    sup = make_supervisor()
    with ControlSocketServer(sock_path, handler=service_handler(sup)) as srv, serving(srv):
        stop_drip = threading.Event()
        drips = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(8)]
        for d in drips:
            d.connect(sock_path)

        def dripper():
            while not stop_drip.wait(0.05):
                for d in drips:
                    with contextlib.suppress(OSError):
                        d.send(b"{")

        th = threading.Thread(target=dripper, daemon=True)
        th.start()
        silent = []
        for _ in range(8):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(sock_path)
            silent.append(s)
        try:
            time.sleep(0.3)
            took, errors = [], []
            for i in range(12):
                t0 = time.monotonic()
                try:
                    reply = ctl_client.request(sock_path, "stop" if i % 2 else "status",
                                               timeout=2.0)
                except ctl_client.ControlProtocolError as exc:
                    errors.append(str(exc))
                    continue
                took.append(time.monotonic() - t0)
                assert "too many clients" not in reply.get("error", "")
                assert "status" in reply or "message" in reply or "error" in reply
            assert not errors, errors
            prompt = sum(x < 0.25 for x in took)
            assert prompt >= 10, f"answer times {took}"
            assert srv.evicted >= 8 and srv.rejected_clients == 0
        finally:
            stop_drip.set()
            th.join(2.0)
            for s in [*drips, *silent]:
                s.close()


def test_socket_file_removed_on_close_and_stale_file_replaced(sock_path, tmp_path):
    # a stale socket file: bound, then its owner died without unlinking
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(sock_path)
    dead.close()
    assert stat.S_ISSOCK(os.lstat(sock_path).st_mode)
    srv = ControlSocketServer(sock_path, handler=lambda c, a: {})
    s = connect(sock_path)
    s.sendall(b'{"cmd":"status"}\n')
    (reply,), _ = read_lines(srv, s, 1)
    assert reply["ok"] is True
    # a second server on the same live path is refused
    with pytest.raises(DeviceError, match="another server is listening"):
        ControlSocketServer(sock_path, handler=lambda c, a: {})
    srv.close()
    assert not os.path.exists(sock_path)
    assert wait_eof(srv, s) == b""  # clients were closed too
    srv.close()  # twice is fine
    assert srv.poll() == 0


def test_refuses_to_remove_a_regular_file(tmp_path):
    path = tmp_path / "ctl.sock"
    path.write_text("precious")
    with pytest.raises(DeviceError, match="not a socket"):
        ControlSocketServer(str(path), handler=lambda c, a: {})
    assert path.read_text() == "precious"
    with pytest.raises(DeviceError, match="longer than"):
        ControlSocketServer("/tmp/" + "x" * 200, handler=lambda c, a: {})
    with pytest.raises(DeviceError, match="cannot bind"):
        ControlSocketServer(str(tmp_path / "missing" / "ctl.sock"), handler=lambda c, a: {})
    with pytest.raises(DeviceError, match="mode"):
        ControlSocketServer(str(tmp_path / "m.sock"), 0o1777, handler=lambda c, a: {})


def test_ctl_main_exit_codes_and_output(sock_path, tmp_path, capsys):
    sup = make_supervisor()
    log = []
    with ControlSocketServer(sock_path, handler=service_handler(sup, log)) as srv, serving(srv):
        assert ctl_client.main(["--socket", sock_path, "status"]) == 0
        out = capsys.readouterr().out
        assert "state:" in out and "DISARMED" in out
        assert ctl_client.main(["--socket", sock_path, "start", "--trajectory", "line"]) == 1
        err = capsys.readouterr().err
        assert "start refused" in err and "not armed" in err
        assert ctl_client.main(["--socket", sock_path, "arm"]) == 0
        assert "armed" in capsys.readouterr().out
        csv = tmp_path / "path.csv"
        csv.write_text("t,x,y\n0,0,0\n")
        cwd = os.getcwd()
        os.chdir(tmp_path)
        try:
            argv = ["--socket", sock_path, "start", "--trajectory", "path.csv"]
            assert ctl_client.main(argv) == 0
        finally:
            os.chdir(cwd)
        assert capsys.readouterr().out == "start: running\n"
        assert log[-1] == ("start", {"trajectory": str(csv)})  # sent as an absolute path
        assert ctl_client.main(["--socket", sock_path, "--json", "stop"]) == 0
        assert json.loads(capsys.readouterr().out)["message"] == "stopping"
    assert ctl_client.main(["--socket", sock_path, "status"]) == 2
    err = capsys.readouterr().err
    assert "no control socket at" in err and "Traceback" not in err


def test_ctl_main_without_server_and_usage(tmp_path, capsys):
    missing = str(tmp_path / "nobody.sock")
    assert ctl_client.main(["--socket", missing, "arm"]) == 2
    err = capsys.readouterr().err
    assert f"no control socket at {missing}" in err and "Traceback" not in err
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(missing)
    dead.close()
    assert ctl_client.main(["--socket", missing, "status"]) == 2
    assert "connection refused" in capsys.readouterr().err
    with pytest.raises(ctl_client.ControlConnectionError):
        ctl_client.request(missing, "status")
    assert ctl_client.main(["--socket", missing, "start"]) == 2  # --trajectory is required
    assert "--trajectory" in capsys.readouterr().err


def test_request_times_out_when_nobody_polls(sock_path):
    with ControlSocketServer(sock_path, handler=lambda c, a: {}):
        t0 = time.monotonic()
        with pytest.raises(ctl_client.ControlProtocolError, match="no reply"):
            ctl_client.request(sock_path, "status", timeout=0.2)
        assert time.monotonic() - t0 < 1.5
