"""Storage faults (issue 11, finding 11): the recorder on a small disk the test mounts
itself, an injected ENOSPC, dashcam retention, and the service and the demo reporting a
stopped recorder."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tmrctl.firmware.io import telemetry as tm
from tmrctl.host.log import mcap_log as mcaplog
from tmrctl.host.log.mcap_log import McapLog, iter_messages
from tmrctl.host.log.scan import MAGIC, TruncatedLogWarning, read_metadata
from tmrctl.host.recorder.storage import MIB, StorageGuard, free_bytes

TICK = {name: 0.5 + 0.01 * i for i, name in enumerate(tm.TICK_FIELDS)}
TICK.update(supervisor=2, flags=1)
TICK.update({name: math.nan for name in tm.TICK_OPTIONAL})


@contextlib.contextmanager
def small_fs(size: str = "3m"):
    """A tmpfs of ``size`` mounted for the test (root); unmounted after."""
    d = tempfile.mkdtemp(prefix="tmrctl-small-")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", d],
                       capture_output=True, text=True)
    if r.returncode != 0:
        os.rmdir(d)
        pytest.fail(f"cannot mount a tmpfs (needs root): {r.stderr.strip()}; the injected "
                    "ENOSPC test covers the writer, not this")
    try:
        yield Path(d)
    finally:
        subprocess.run(["umount", "-l", d], check=False)
        os.rmdir(d)


def has_summary(path: Path) -> bool:
    with open(path, "rb") as f:
        return make_reader(f).get_summary() is not None


def feed_until_exit(proc: subprocess.Popen, sock: str, limit_s: float = 60.0) -> int:
    """Publish ticks (with varied values, so that they compress badly) until the
    recorder exits; returns the ticks published."""
    pub = tm.TelemetryPublisher(sock, batch_bytes=60000, max_delay_s=0.05)
    n = 0
    deadline = time.monotonic() + limit_s
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            for _ in range(200):
                v = (n * 2654435761 % 1000003) / 1000003.0
                pub.publish_tick(**{**TICK, "t": 1.0 + n * 0.002, "x": v, "y": v * 7.3,
                                    "e_x": v * 1e-3, "T_l": v - 0.5})
                n += 1
            pub.flush()
            time.sleep(0.005)
    finally:
        pub.close()
    return n


def start_recorder(out: Path, sock: str, *extra: str) -> tuple[subprocess.Popen, int]:
    r, w = os.pipe()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tmrctl.host.recorder.record", "--socket", sock, "--out", str(out),
         "--flush-s", "0.2", "--status-fd", str(w), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, pass_fds=(w,))
    os.close(w)
    line = proc.stdout.readline()
    assert line.startswith("recording "), line + proc.stderr.read()
    return proc, r


def status_lines(fd: int) -> list[dict]:
    with os.fdopen(fd, "rb") as f:
        return [json.loads(x) for x in f.read().splitlines() if x.strip()]


def test_recorder_keeps_min_free_and_closes_with_its_summary(tmp_path):
    with small_fs() as disk:
        sock = str(tmp_path / "tel.sock")
        proc, fd = start_recorder(disk / "logs", sock, "--min-free-mb", "1")
        fed = feed_until_exit(proc, sock)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 1, err
        assert "disk nearly full" in err and "with its summary" in err
        assert "Traceback" not in err
        said = status_lines(fd)
        assert said[0]["state"] == "recording"
        assert said[-1]["state"] == "stopped" and "disk nearly full" in said[-1]["reason"]
        assert said[-1]["summary"] is True
        # it stopped before the floor was crossed by much: 1 MiB floor, 1 s check
        assert free_bytes(disk) > 0.5 * MIB
        (log,) = sorted((disk / "logs").glob("*.mcap"))
        assert has_summary(log)
        md = read_metadata(log)["tmrctl.recorder.summary"]
        assert "disk nearly full" in md["stopped_by"]
        ticks = sum(1 for m in iter_messages(log, topics=["/tick"]))
        assert 1000 < ticks <= fed
        # `tmrctl replay` reads it as any finished log
        r = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "replay", str(log)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "Traceback" not in r.stderr
        assert not (disk / "logs" / ".tmrctl-reserve").exists()


def test_recorder_on_a_disk_that_fills_anyway_uses_its_reserve_for_the_summary(tmp_path):
    with small_fs() as disk:
        sock = str(tmp_path / "tel.sock")
        proc, fd = start_recorder(disk / "logs", sock, "--min-free-mb", "0")
        feed_until_exit(proc, sock)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 1 and "Traceback" not in err, err
        said = status_lines(fd)[-1]
        assert said["state"] == "stopped" and "No space left" in said["reason"], said
        assert said["summary"] is True
        (log,) = sorted((disk / "logs").glob("*.mcap"))
        assert has_summary(log)
        assert "No space left" in read_metadata(log)["tmrctl.recorder.summary"]["stopped_by"]
        assert sum(1 for _ in iter_messages(log, topics=["/tick"])) > 1000


def test_recorder_refuses_to_start_below_the_floor(tmp_path):
    with small_fs("1m") as disk:
        r = subprocess.run([sys.executable, "-m", "tmrctl.host.recorder.record", "--socket",
                            str(tmp_path / "s.sock"), "--out", str(disk), "--min-free-mb",
                            "2"], capture_output=True, text=True, timeout=30)
        assert r.returncode != 0 and "disk nearly full" in r.stderr
        assert "Traceback" not in r.stderr
        assert not list(disk.glob("*.mcap"))


def test_injected_enospc_keeps_the_writer_consistent(tmp_path, monkeypatch):
    """No filesystem of our own: os.write refuses, then space comes back."""
    log = McapLog(tmp_path / "x.mcap", flush_interval_s=1e9)
    real_write = os.write
    full = {"on": False}

    def write(fd, data):
        if full["on"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(mcaplog.os, "write", write)
    for i in range(2000):
        log.write("/tick", "tmrctl.Tick", i * 0.002, {"seq": i, "t": i * 0.002})
    log.flush()
    full["on"] = True
    with pytest.raises(OSError):
        for i in range(2000, 60000):  # fills the stage past its push size
            log.write("/tick", "tmrctl.Tick", i * 0.002, {"seq": i, "t": i * 0.002})
    with pytest.raises(OSError):
        log.close()
    assert not log.closed and log.bytes_staged > 0
    full["on"] = False  # space freed: the second close finishes the file
    log.close()
    assert log.closed and has_summary(tmp_path / "x.mcap")
    seqs = [m["seq"] for _, _, _, m in iter_messages(tmp_path / "x.mcap")]
    assert seqs == list(range(len(seqs))) and len(seqs) > 2000


def test_abandon_leaves_a_log_readable_up_to_its_last_chunk(tmp_path, monkeypatch):
    log = McapLog(tmp_path / "y.mcap", flush_interval_s=1e9)
    for i in range(500):
        log.write("/tick", "tmrctl.Tick", i * 0.002, {"seq": i, "t": i * 0.002})
    log.flush()
    monkeypatch.setattr(mcaplog.os, "write",
                        lambda fd, d: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(OSError):
        log.close()
    log.abandon()
    assert log.closed
    with pytest.warns(TruncatedLogWarning):
        seqs = [m["seq"] for _, _, _, m in iter_messages(tmp_path / "y.mcap")]
    assert seqs == list(range(500))


def test_keep_mb_rotates_and_deletes_the_oldest_segments(tmp_path):
    sock = str(tmp_path / "tel.sock")
    out = tmp_path / "logs"
    out.mkdir()
    old = out / "tmrctl_20000101-000000.mcap"  # an earlier run's log: oldest of all
    old.write_bytes(MAGIC + bytes(300_000))
    os.utime(old, (1, 1))
    keep = 0.5
    proc, fd = start_recorder(out, sock, "--keep-mb", str(keep), "--min-free-mb", "0")
    pub = tm.TelemetryPublisher(sock, batch_bytes=60000, max_delay_s=0.05)
    n = 0
    sizes = []
    seen: dict[str, int] = {}  # each file's largest size: what was written in all
    t_end = time.monotonic() + 90.0
    while time.monotonic() < t_end and sum(seen.values()) < 4 * keep * MIB:
        for _ in range(200):
            v = (n * 2654435761 % 1000003) / 1000003.0
            pub.publish_tick(**{**TICK, "t": 1.0 + n * 0.002, "x": v, "y": v * 3.1})
            n += 1
        pub.flush()
        time.sleep(0.01)
        total = 0
        for p in out.glob("*.mcap"):
            with contextlib.suppress(OSError):
                size = p.stat().st_size
                total += size
                seen[p.name] = max(size, seen.get(p.name, 0))
        sizes.append(total)
    pub.close()
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    os.close(fd)
    logs = sorted(out.glob("*.mcap"))
    assert not old.exists()  # the oldest went first
    total = sum(p.stat().st_size for p in logs)
    assert sum(seen.values()) > 3 * keep * MIB  # several times the budget was written
    # bounded: the budget plus the segment being written (a quarter of it) and a second
    assert total <= 1.3 * keep * MIB and max(sizes) <= 1.6 * keep * MIB, (total, max(sizes))
    newest = logs[-1]
    assert has_summary(newest)
    assert int(read_metadata(newest)["tmrctl.recorder.summary"]["retention_deleted"]) >= 2


def test_storage_guard_never_deletes_the_segment_being_written(tmp_path):
    cur = tmp_path / "tmrctl_x.mcap"
    cur.write_bytes(bytes(10_000))
    other = tmp_path / "notes.mcap"  # not a tmrctl log: not ours to delete
    other.write_bytes(bytes(10_000))
    g = StorageGuard(tmp_path, 0, keep_bytes=1000)
    assert g.enforce([cur]) == ""
    assert cur.exists() and other.exists() and g.deleted == []


# ------------------------------------------------------------ the service's view


@pytest.fixture
def rig(tmp_path):
    from tests.rigs.service_rig import Rig

    r = Rig(tmp_path)
    yield r
    r.close()


def _recv_until(rx, pred, timeout: float = 10.0) -> list[bytes]:
    got: list[bytes] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not any(pred(g) for g in got):
        try:
            got.append(rx.recv(4096))
        except TimeoutError:
            break
    return got


def test_service_reports_a_recorder_stopped_by_a_full_disk(rig, tmp_path):
    import socket

    with small_fs() as disk:
        text = rig.cfg_path.read_text().replace(f'log_dir = "{tmp_path / "logs"}"',
                                                f'log_dir = "{disk}"')
        rig.cfg_path.write_text(text + "\n[record]\nmin_free_mb = 2.2\n")
        path = str(tmp_path / "notify.sock")
        rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        rx.bind(path)
        rx.settimeout(1.0)
        rig.start_service(env={"NOTIFY_SOCKET": path})
        st = rig.wait_state("DISARMED")
        assert st["recorder"]["recording"] is True
        # idle, the service logs ~100 kB/s: 0.8 MiB above the floor goes in seconds
        got = _recv_until(rx, lambda g: b"RECORDER STOPPED" in g, timeout=40.0)
        line = next(g for g in got if b"RECORDER STOPPED" in g).decode()
        assert "disk nearly full" in line
        st = rig.request("status")["status"]
        assert st["recorder"]["recording"] is False
        assert "disk nearly full" in st["recorder"]["reason"]
        assert st["recorder"]["summary_written"] is True
        ticks = st["timing"]["ticks"]
        r = rig.request("arm")
        assert not r["ok"] and "nothing records" in r["error"] and "disk nearly full" in r["error"]
        time.sleep(0.5)  # the loop goes on
        assert rig.request("status")["status"]["timing"]["ticks"] > ticks + 100
        code, _, err = rig.stop_service()
        assert code == 0 and "Traceback" not in err
        assert "recorder stopped: disk nearly full" in err  # the journal
        (log,) = sorted(disk.glob("*.mcap"))
        assert has_summary(log)
        rx.close()


def test_service_reports_a_killed_recorder_and_refuses_to_arm(rig, tmp_path):
    import signal

    rig.cfg_path.write_text(rig.cfg_path.read_text()
                            + f'summary_file = "{tmp_path / "summary.json"}"\n')
    rig.start_service()
    rig.wait_state("DISARMED")
    pid = int(subprocess.run(["pgrep", "-f", f"tmrctl.host.recorder.record --socket {tmp_path}"],
                             capture_output=True, text=True).stdout.split()[0])
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        st = rig.request("status")["status"]
        if not st["recorder"]["recording"]:
            break
        time.sleep(0.05)
    assert st["recorder"]["reason"] == "recorder stopped: killed by SIGKILL"
    r = rig.request("arm")
    assert not r["ok"] and "killed by SIGKILL" in r["error"]
    code, _, err = rig.stop_service()
    assert code == 0
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert any("recorder stopped: killed by SIGKILL" in e["reason"] for e in summ["events"])
    assert summ["recorder"]["recording"] is False


def test_require_recording_false_lets_a_run_start_without_a_log(tmp_path):
    from tests.rigs.service_rig import Rig

    rig = Rig(tmp_path, extra="record = false\nrequire_recording = false\n")
    try:
        rig.start_service()
        st = rig.wait_state("DISARMED")
        assert st["recorder"] == {"recording": False, "reason": "service.record is false"}
        # on a loaded machine the in-test emulators may still be catching up (a device not
        # yet healthy refuses arm for a moment); a recording requirement would refuse it
        # every time
        for _ in range(40):
            r = rig.request("arm")
            if r["ok"]:
                break
            time.sleep(0.1)
        assert r["ok"], r
    finally:
        rig.close()


def test_disarmed_the_raw_traffic_is_decimated_and_armed_it_is_not(rig, tmp_path):
    rig.start_service()
    rig.wait_state("DISARMED")
    time.sleep(2.0)
    assert rig.request("arm")["ok"]
    rig.wait_state("ARMED")
    time.sleep(2.0)
    code, _, err = rig.stop_service()
    assert code == 0, err
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    states, plc = {}, {}
    for topic, _, t, m in iter_messages(logs, topics=["/tick", "/raw/plc"]):
        if topic == "/tick":
            states[round(t, 4)] = m["supervisor"]
        else:
            plc[round(t, 4)] = plc.get(round(t, 4), 0) + 1
    from tmrctl.firmware.io.telemetry import STATE_CODE
    from tmrctl.firmware.safety.supervisor import State

    def share(disarmed: bool):
        ticks = [t for t, s in states.items() if (s == STATE_CODE[State.DISARMED]) == disarmed]
        return sum(plc.get(t, 0) for t in ticks) / 2 / len(ticks), len(ticks)

    disarmed, n_d = share(True)
    other, n_o = share(False)  # STARTING, ARMED (or FAULT, should the loaded PLC lag)
    assert n_d > 300 and n_o > 300
    assert abs(disarmed - 0.1) < 0.02  # every 10th tick (record.idle_raw_decimation)
    assert other == 1.0  # every tick


def test_demo_on_a_full_disk_reports_the_stopped_recorder_and_keeps_driving(tmp_path):
    with small_fs() as disk:
        out = disk / "demo"
        r = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "demo", "--lockstep",
                            "--out", str(out), "--no-figures", "--duration", "20",
                            "--set", "record.min_free_mb=1"],
                           capture_output=True, text=True, timeout=300)
        text = r.stdout + r.stderr
        assert "Traceback" not in text and r.returncode == 0, text
        assert "RUN INVALID: recorder stopped: disk nearly full" in r.stdout
        m = json.loads((out / "metrics.json").read_text())
        assert m["valid"] is False and "recorder stopped" in m["invalid_reason"]
        # the loop drove the whole lap after the recorder stopped
        assert any("trajectory done" in e["reason"] for e in m["events"])
        stop = next(e for e in m["events"] if "recorder stopped" in e["reason"])
        assert 1.0 < stop["t"] < 19.0
        (log,) = sorted((out / "logs").glob("*.mcap"))
        assert has_summary(log)
        rp = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "replay", str(log)],
                            capture_output=True, text=True, timeout=120)
        assert rp.returncode == 0 and "Traceback" not in rp.stderr, rp.stderr


def test_demo_with_an_empty_service_summary_reports_a_finding(tmp_path):
    from tmrctl.firmware import config
    from tmrctl.host.demo import DemoFindings, evaluate

    (tmp_path / "logs").mkdir()
    summ = tmp_path / "service_summary.json"
    summ.write_text("")
    with pytest.raises(DemoFindings) as e:
        evaluate(config.load(), tmp_path, tmp_path / "truth.npz", summ)
    assert any("empty or cut short" in f for f in e.value.findings)
    assert any("truth" in f for f in e.value.findings)


def test_service_reports_a_hung_recorder_and_its_recovery(rig, tmp_path):
    import signal

    rig.start_service()
    rig.wait_state("DISARMED")
    pid = int(subprocess.run(["pgrep", "-f", f"tmrctl.host.recorder.record --socket {tmp_path}"],
                             capture_output=True, text=True).stdout.split()[0])
    os.kill(pid, signal.SIGSTOP)  # alive, but nothing it receives is taken off the socket
    try:
        deadline = time.monotonic() + 15
        st = {}
        while time.monotonic() < deadline:
            st = rig.request("status")["status"]
            if not st["recorder"]["recording"]:
                break
            time.sleep(0.1)
        assert "no telemetry reached it for 3 s" in st["recorder"]["reason"], st["recorder"]
        r = rig.request("arm")
        assert not r["ok"] and "no telemetry reached it" in r["error"]
    finally:
        os.kill(pid, signal.SIGCONT)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not st["recorder"]["recording"]:
        st = rig.request("status")["status"]
        time.sleep(0.1)
    assert st["recorder"]["recording"] is True  # it receives again: a run may start
    assert rig.request("arm")["ok"]
    code, _, err = rig.stop_service()
    assert code == 0
    assert "recorder receives again" in err
