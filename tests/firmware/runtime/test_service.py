"""The loop service (`tmrctl run`) against real protocol peers on loopback."""

import os
import re
import signal
import socket
import stat
import subprocess
import sys
import time

import pytest

from tests.rigs.service_rig import Rig
from tmrctl.host.log.mcap_log import iter_messages


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def wait_pose(rig, x, y, timeout=8.0):
    """Until the service's estimate is near (x, y): a jump is first rejected, then, when
    GNSS keeps saying so for a second, taken."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        px, py, _ = rig.request("status")["status"]["pose"]
        if abs(px - x) < 0.1 and abs(py - y) < 0.1:
            return
        time.sleep(0.1)
    raise AssertionError(f"pose never reached ({x}, {y})")


def test_comes_up_disarmed_arms_and_refuses_bad_starts(rig):
    rig.start_service()
    st = rig.wait_state("DISARMED")
    assert st["devices"]["plc"] == "OK" and st["devices"]["encoder"] == "OK"
    r = rig.request("start", trajectory="figure8")
    assert not r["ok"] and "not armed" in r["error"]
    assert rig.request("arm")["ok"]
    rig.wait_state("ARMED")
    assert rig.plc_command().enable  # armed: drive enabled, torque zero
    rig.gnss_pos = (4.0, 3.0)  # far from the figure-8's start at the origin
    wait_pose(rig, 4.0, 3.0)
    r = rig.request("start", trajectory="figure8")
    assert not r["ok"] and "from the start of figure8" in r["error"]
    r = rig.request("start", trajectory="/nonexistent.csv")
    assert not r["ok"] and "nonexistent.csv" in r["error"]
    rig.gnss_pos = (0.0, 0.0)
    wait_pose(rig, 0.0, 0.0)
    r = rig.request("start", trajectory="figure8")
    assert r["ok"], r
    st = rig.wait_state("RUNNING")
    assert st["trajectory"] == "figure8"
    assert rig.request("stop")["ok"]
    rc, _, err = rig.stop_service()
    assert rc == 0, err


def test_stale_encoders_stop_the_robot(rig):
    rig.start_service()
    rig.wait_state("DISARMED")
    assert rig.request("arm")["ok"]
    rig.wait_state("ARMED")
    rig.enc_silent = True
    st = rig.wait_state("SAFE_STOP", timeout=3)
    assert "encoder" in st["supervisor"]["reason"]
    cmd = rig.plc_command()
    assert not cmd.enable and cmd.torque_l == 0.0 and cmd.torque_r == 0.0
    rig.enc_silent = False
    time.sleep(0.3)
    assert rig.request("status")["status"]["supervisor"]["state"] == "SAFE_STOP"  # latched
    assert rig.stop_service()[0] == 0


def test_estop_from_the_plc_is_a_safe_stop(rig):
    rig.start_service()
    rig.wait_state("DISARMED")
    assert rig.request("arm")["ok"]
    rig.wait_state("ARMED")
    rig.peer.estop = True
    st = rig.wait_state("SAFE_STOP", timeout=3)
    assert "stop" in st["supervisor"]["reason"].lower()
    assert not rig.plc_command().enable
    assert rig.stop_service()[0] == 0


def test_sigterm_closes_the_log_and_exits_0(rig):
    rig.start_service()
    rig.wait_state("DISARMED")
    rig.request("arm")
    rig.wait_state("ARMED")
    time.sleep(1.5)
    rc, _, err = rig.stop_service(signal.SIGTERM)
    assert rc == 0, err
    logs = list((rig.tmp / "logs").glob("*.mcap"))
    assert len(logs) == 1
    topics: dict[str, int] = {}
    states = []
    for topic, _schema, _t, msg in iter_messages(logs[0]):
        topics[topic] = topics.get(topic, 0) + 1
        if topic == "/events":
            states.append(msg.get("to"))
    assert topics["/tick"] > 500  # over a second at 500 Hz
    assert topics.get("/timing", 0) >= 3
    assert "DISARMED" in states and "ARMED" in states
    assert rig.plc_command().enable is False  # left safe


def test_garbage_on_the_control_socket_does_not_hurt(rig):
    rig.start_service()
    rig.wait_state("DISARMED")
    for payload in (b"{not json\n", b"\x00\xff" * 3000 + b"\n", b'{"cmd": "fly"}\n', b"[]\n"):
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(2)
            s.connect(rig.ctl)
            s.sendall(payload)
            try:
                reply = s.recv(4096)
            except (ConnectionResetError, TimeoutError):
                reply = b""
            assert b'"ok": false' in reply or b'"ok":false' in reply or reply == b""
    st = rig.request("status")["status"]
    assert st["supervisor"]["state"] == "DISARMED"
    assert rig.stop_service()[0] == 0


def test_sd_notify_ready_watchdog_stopping(rig, tmp_path):
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    rx.settimeout(10)
    rig.start_service(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"})
    got = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any(b"WATCHDOG=1" in g for g in got):
        got.append(rx.recv(4096))
    assert any(b"READY=1" in g for g in got)
    assert any(b"WATCHDOG=1" in g for g in got)
    # the periodic STATUS names the tick's own work and its PLC wire time apart
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any(b"tick work p50" in g for g in got):
        got.append(rx.recv(4096))
    line = next(g for g in got if b"tick work p50" in g).decode()
    assert re.search(r"STATUS=\w+; plc OK, encoder OK, gnss OK; overruns \d+; lateness p50 "
                     r"\d+ us; tick work p50 \d+ us \+ PLC wire \d+ us", line), line
    rig.stop_service()
    rx.settimeout(0.5)
    try:
        while True:
            got.append(rx.recv(4096))
    except TimeoutError:
        pass
    assert any(b"STOPPING=1" in g for g in got)
    rx.close()


def test_plc_killed_fault_then_reconnect_stays_fault_until_reset(tmp_path):
    r = Rig(tmp_path, plc_process=True)
    try:
        r.start_service()
        r.wait_state("DISARMED", timeout=15)
        assert r.request("arm")["ok"]
        r.wait_state("ARMED")
        r.kill_plc()
        st = r.wait_state("FAULT", timeout=3)
        assert "PLC" in st["supervisor"]["reason"]
        r.start_plc_process()  # the PLC comes back on the same port
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            st = r.request("status")["status"]
            if st["devices"]["plc"] == "OK":
                break
            time.sleep(0.1)
        assert st["devices"]["plc"] == "OK"
        assert st["supervisor"]["state"] == "FAULT"  # still stopped: needs a reset
        refused = r.request("arm")
        assert not refused["ok"] and "reset" in refused["error"]
        assert r.request("reset")["ok"]
        r.wait_state("DISARMED")
        assert r.request("arm")["ok"]
        r.wait_state("ARMED")
        assert r.stop_service()[0] == 0
    finally:
        r.close()


def test_bad_config_is_refused_with_every_problem(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('[plc]\ninterface = "profinet"\nport = 0\n[robot]\nm = nan\n')
    for cmd in (["run", "--config", str(f)], ["config", "check", str(f)]):
        p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", *cmd],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 2
        assert "plc.interface" in p.stderr and "plc.port" in p.stderr and "robot.m" in p.stderr
        assert "Traceback" not in p.stderr
    good = tmp_path / "good.toml"
    good.write_text("[controller]\ninner_rate = 1000.0\n")
    p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "config", "check", str(good)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0 and "valid" in p.stdout
    keys = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "config", "keys"],
                          capture_output=True, text=True, timeout=30)
    assert keys.returncode == 0 and "[safety]" in keys.stdout
    assert "encoder_stale_ticks = 3" in keys.stdout


def test_watchdog_pinged_throughout_a_latched_safe_stop(rig, tmp_path):
    """The watchdog is the loop's health, not the robot's state: a latched SAFE_STOP keeps
    its pings (systemd would otherwise restart the service and lose the latch)."""
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    rig.start_service(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"})
    rig.wait_state("DISARMED")
    assert rig.request("arm")["ok"]
    rig.wait_state("ARMED")
    rig.enc_silent = True  # the card falls silent: SAFE_STOP, latched
    st = rig.wait_state("SAFE_STOP")
    assert "encoder data stale" in st["supervisor"]["reason"]
    rig.enc_silent = False
    rx.setblocking(False)
    try:
        while True:
            rx.recv(4096)  # what came before the stop
    except BlockingIOError:
        pass
    rx.settimeout(0.5)
    pings, t_end = 0, time.monotonic() + 2.0
    while time.monotonic() < t_end:
        try:
            pings += rx.recv(4096).count(b"WATCHDOG=1")
        except TimeoutError:
            pass
    # one ping every WATCHDOG_USEC / 2 = 0.2 s: about 10 in 2 s (none before the fix)
    assert pings >= 5, pings
    assert rig.request("status")["status"]["supervisor"]["state"] == "SAFE_STOP"  # latched
    assert rig.stop_service()[0] == 0
    rx.close()


def test_refused_commands_are_logged_with_their_reason_and_no_temp_file_is_left(rig):
    tmpdir = rig.tmp / "tmpdir"
    tmpdir.mkdir()
    rig.start_service(env={"TMPDIR": str(tmpdir)})
    rig.wait_state("DISARMED")
    r = rig.request("start", trajectory="circle")
    assert not r["ok"] and "not armed (state DISARMED)" in r["error"]
    st = rig.request("status")["status"]
    t = st["timing"]
    assert {"overrun_share", "skipped_share", "missed_share"} <= set(t)
    assert t["overrun_share"] == pytest.approx(t["overruns"] / t["ticks"], abs=0.01)
    time.sleep(0.3)
    rc, _, err = rig.stop_service(signal.SIGTERM)
    assert rc == 0, err
    assert "refused start: start refused: not armed (state DISARMED)" in err  # the journal
    logs = list((rig.tmp / "logs").glob("*.mcap"))
    events = [msg for log in logs for topic, _s, _t, msg in iter_messages(log)
              if topic == "/events"]
    refused = [e for e in events if e.get("kind") == "refused"]
    assert refused and "not armed" in refused[0]["reason"], events
    assert list(tmpdir.iterdir()) == []  # the recorder's metadata file is gone


def _tmrctl(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tmrctl.host.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _ticks(paths) -> list[float]:
    return [m["t"] for _topic, _s, _t, m in iter_messages(sorted(paths), topics=["/tick"])]


def test_live_recorder_attaches_without_taking_the_services_socket(rig):
    rig.start_service()
    rig.wait_state("DISARMED")
    sock = str(rig.tmp / "tel.sock")
    live = _tmrctl("record", "--socket", sock, "--live", "0", "--out",
                   str(rig.tmp / "live"), "--duration", "2")
    out, err = live.communicate(timeout=30)
    assert live.returncode == 0, out + err
    assert "attached as a second subscriber" in out
    assert stat.S_ISSOCK(os.stat(sock).st_mode)  # the service's socket is still there
    live_ticks = _ticks((rig.tmp / "live").glob("*.mcap"))
    assert len(live_ticks) > 500  # about 2 s at 500 Hz
    time.sleep(0.5)
    rc, _, err = rig.stop_service()
    assert rc == 0, err
    own = _ticks((rig.tmp / "logs").glob("*.mcap"))
    assert own[-1] > live_ticks[-1] + 0.3  # the service's log went on after the live view
    assert set(live_ticks) <= set(own)


def test_telemetry_udp_forwards_as_well_with_the_config(tmp_path):
    from tmrctl.hil.bench import free_udp_port
    from tmrctl.host.log.scan import read_metadata

    port = free_udp_port()
    remote = _tmrctl("record", "--udp", f"127.0.0.1:{port}", "--out", str(tmp_path / "udp"))
    time.sleep(1.0)
    r = Rig(tmp_path, extra=f'telemetry_udp = "127.0.0.1:{port}"')
    try:
        r.start_service()
        r.wait_state("DISARMED")
        time.sleep(1.5)
        rc, _, err = r.stop_service()
        assert rc == 0, err
    finally:
        r.close()
        remote.send_signal(signal.SIGTERM)
        remote.communicate(timeout=20)
    local = list((tmp_path / "logs").glob("*.mcap"))
    forwarded = list((tmp_path / "udp").glob("*.mcap"))
    assert local and forwarded
    assert len(_ticks(local)) > 500 and len(_ticks(forwarded)) > 500
    meta = read_metadata(forwarded[0])
    assert "config.robot" in meta and "config.service" in meta
