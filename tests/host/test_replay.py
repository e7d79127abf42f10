"""`tmrctl replay`: summary, metrics (the simulator's code), window, CSV, figures, re-run
and re-simulation on real simulator logs; damaged, foreign and other-version logs; the
recorder's --live Foxglove WebSocket view; the Foxglove layout file."""

from __future__ import annotations

import base64
import csv
import json
import math
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from tmrctl.firmware import config, metrics
from tmrctl.firmware.io import telemetry as tm
from tmrctl.host.analysis import evaluate, replay
from tmrctl.host.log import schemas
from tmrctl.host.log import sim_log as simlog
from tmrctl.host.log.mcap_log import McapLog, iter_messages
from tmrctl.host.log.scan import read_metadata

ROOT = Path(__file__).resolve().parents[2]


def sim_log(path: Path, *sets: str, duration: float = 3.0):
    """Run the simulator in-process and write its log as `tmrctl sim` does, on the batch
    engine (the object path's log is the same: tests/hil/test_batch_engine.py)."""
    cfg = config.load(overrides=[f"sim.duration={duration}", *sets])
    res, m = evaluate.run_one(cfg, "test", record_inputs=True, engine="batch")
    simlog.write(path, res.signals, res.cfg, res.info, m)
    return path, res, m


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for sensing in ("ideal", "rtk"):
        for ctrl in ("smc", "pid"):
            out[sensing, ctrl] = sim_log(d / f"{sensing}_{ctrl}.mcap", f"sim.sensing={sensing!r}",
                                         f"controller.type={ctrl!r}")
    return out


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tmrctl.host.cli", *args],
                          capture_output=True, text=True, timeout=120)


def replay_json(capsys, tmp_path, *args: str) -> tuple[int, dict, str]:
    js = tmp_path / "replay.json"
    code = replay.main([*args, "--json", str(js)])
    out = capsys.readouterr()
    return code, json.loads(js.read_text()) if js.exists() else {}, out.out + out.err


# ----------------------------------------------------------------- summary + metrics


def test_summary_and_metrics_equal_the_simulators(logs, capsys, tmp_path):
    path, res, m_sim = logs["rtk", "smc"]
    code, js, out = replay_json(capsys, tmp_path, str(path))
    assert code == 0, out
    s = js["summary"]
    assert s["topics"]["/tick"]["count"] == 1500 and s["topics"]["/input"]["count"] == 1500
    assert s["topics"]["/tick"]["rate_hz"] == pytest.approx(500.0)
    assert s["schema_version"] == schemas.SCHEMA_VERSION and s["truncated"] == []
    assert s["config"]["controller"]["type"] == "smc" and s["config"]["robot"]["m"] == 16.3
    assert s["ticks"]["time_gaps"] == 0 and s["ticks"]["missing_ticks"] == 0
    assert s["pose_source"] == "true"
    for key in ("e_max", "e_mean", "e_mse", "ss_rms", "ss_max", "obs_max", "obs_rms",
                "torque_tv", "torque_hp_rms", "sat_frac"):
        assert js["metrics"][key] == m_sim[key], key  # same code, same numbers
    assert "Maximum error (cm)" in out and "TRUE pose" in out
    assert "lateness" not in " ".join(js.get("figures", []))


def test_window_metrics_are_the_window_of_the_run(logs, capsys, tmp_path):
    path, res, _ = logs["ideal", "smc"]
    code, js, out = replay_json(capsys, tmp_path, str(path), "--from", "1", "--to", "2.5")
    assert code == 0, out
    t = res.signals["t"]
    sel = (t >= 1.0) & (t < 2.5)
    want = metrics.compute({k: v[sel] for k, v in res.signals.items()}, 10.0, 0.1, 0.05)
    assert js["metrics"]["ticks"] == int(sel.sum()) == 750
    for key, v in want.items():
        if v is None:  # e.g. the steady-state metrics of a window before t = 5 s
            assert js["metrics"][key] is None, key
        else:
            assert js["metrics"][key] == pytest.approx(v, rel=1e-12, abs=1e-15), key
    assert js["summary"]["first_s"] == pytest.approx(1.0)
    assert js["summary"]["topics"]["/pose"]["count"] == 75
    assert "wall_s" not in js["metrics"]  # the recorded computation time is the whole run's


def test_csv_export_of_chosen_topics(logs, capsys, tmp_path):
    path, res, _ = logs["rtk", "pid"]
    code, js, out = replay_json(capsys, tmp_path, str(path), "--csv", "/tick,/pose,/events",
                                "--out", str(tmp_path / "o"), "--to", "1")
    assert code == 0, out
    with open(tmp_path / "o" / "tick.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 500
    assert float(rows[10]["log_time_s"]) == pytest.approx(0.02)
    assert float(rows[10]["x_true"]) == res.signals["x_true"][10]  # exact: repr round trip
    assert float(rows[10]["T_l"]) == res.signals["T_l"][10]
    with open(tmp_path / "o" / "pose.csv") as f:
        head = next(csv.reader(f))
    assert "pose.position.x" in head and "pose.orientation.w" in head
    assert "no messages on /events" in out


def test_figures_skip_lateness_without_timing(logs, capsys, tmp_path):
    path, _, _ = logs["ideal", "pid"]
    code, js, out = replay_json(capsys, tmp_path, str(path), "--out", str(tmp_path / "f"))
    assert code == 0, out
    for png in ("trajectory", "tracking_xy", "slip", "wheel_speeds", "torques"):
        assert (tmp_path / "f" / f"{png}.png").stat().st_size > 10_000
    assert not (tmp_path / "f" / "lateness.png").exists()
    assert "no /timing in this log: loop lateness histogram skipped" in out


def robot_log(path: Path, n: int = 2500, t0: float = 1000.0) -> Path:
    """A log as the recorder writes it for the robot: no true pose or slip, /timing,
    /events with a fault, a supervisor state change, a lost telemetry record."""
    meta = {f"config.{s}": {k: json.dumps(v) for k, v in body.items()}
            for s, body in config.defaults().items()}
    with McapLog(path, metadata=meta) as log:
        seq = 0
        for i in range(n):
            t = t0 + i * 0.002
            if i == 1200:
                continue  # one tick lost
            seq += 1
            msg = {"t": t, "seq": seq, "supervisor": 3 if i >= 500 else 2, "flags": 0}
            for k in schemas.TICK["required"]:
                msg.setdefault(k, 0.0)
            msg.update(x=0.01 * i, y=0.0, x_d=0.01 * i + 0.02, y_d=0.01, T_l=1.0, T_r=-1.0,
                       w_l=5.0, w_r=5.0)
            if i < 500:  # armed, no trajectory yet: no reference
                msg.update(x_d=None, y_d=None, T_l=0.0, T_r=0.0)
            log.write("/tick", "tmrctl.Tick", t, msg)
            if i % 500 == 0:
                log.write("/timing", "tmrctl.Timing", t, {
                    "t": t, "period_s": 0.002, "ticks": i, "overruns": i // 1000,
                    **{k: 50.0 + i / 10 for k in tm.TIMING_FIELDS if k.endswith("_us")}})
        ev = {"t": t0 + 1.0, "level": 2, "kind": "state", "from": "ARMED", "to": "RUNNING",
              "reason": "start"}
        log.write("/events", "tmrctl.Event", t0 + 1.0, ev)
        log.write("/events", "tmrctl.Event", t0 + 4.0, {**ev, "t": t0 + 4.0, "level": 4,
                                                        "kind": "fault", "from": "RUNNING",
                                                        "to": "SAFE_STOP",
                                                        "reason": "encoder stale"})
    return path


def test_robot_log_uses_the_estimate_and_draws_the_lateness_histogram(capsys, tmp_path):
    path = robot_log(tmp_path / "robot.mcap")
    code, js, out = replay_json(capsys, tmp_path, str(path), "--out", str(tmp_path / "f"))
    assert code == 0, out
    s, m = js["summary"], js["metrics"]
    assert m["pose_source"] == "estimate" and "pose ESTIMATE" in out
    assert m["e_max"] == pytest.approx(math.hypot(0.02, 0.01))
    assert m["ticks"] == 1999 and "time counted from its start at t=1.000 s" in out
    assert m["ss_rms"] is None  # 4 s of trajectory: no steady state (t >= 5 s) yet
    assert m["obs_max"] is None and "no true slip" in out
    assert s["log_start_s"] == pytest.approx(1000.0) and s["first_s"] == 0.0
    assert s["ticks"]["time_gaps"] == 1 and s["ticks"]["missing_ticks"] == 1
    assert [c["to"] for c in s["supervisor_changes"]] == [2, 3]
    assert s["supervisor_changes"][1]["t"] == pytest.approx(1.0)
    assert [f["kind"] for f in s["faults"]] == ["fault"]
    assert "encoder stale" in out and s["timing"]["snapshots"] == 5
    assert (tmp_path / "f" / "lateness.png").stat().st_size > 10_000


def test_a_log_written_by_the_real_recorder(capsys, tmp_path):
    from tmrctl.host.recorder.record import Recorder

    meta = {f"config.{s}": {k: json.dumps(v) for k, v in body.items()}
            for s, body in config.defaults().items()}
    rec = Recorder(tmp_path / "rec.mcap", socket_path=str(tmp_path / "tm.sock"), metadata=meta)
    pub = tm.TelemetryPublisher(str(tmp_path / "tm.sock"))
    tick = {name: 0.0 for name in tm.TICK_FIELDS}
    tick.update({n: math.nan for n in tm.TICK_OPTIONAL}, supervisor=3, flags=0)
    pub.publish_event(50.0, "state", "start", "ARMED", "RUNNING")
    for i in range(1000):
        t = 50.0 + 0.002 * i
        pub.publish_tick(**{**tick, "t": t, "x": 0.5 * t, "x_d": 0.5 * t + 0.03,
                            "flags": 1 if i % 4 == 0 else 0})
        if i % 250 == 0:
            k = i // 250  # costs: read, update, write, wire, own p50/p99, total p50/p99
            pub.publish_timing(t, 0.002, i, 0, 80.0, 900.0, 2000.0, 150.0, 30.0, 100.0,
                             200.0 + k, 40.0 + k, 90.0, 280.0, 400.0)
        if i % 8 == 7:
            pub.flush()
            while (data := rec.receiver.recv(timeout=0.0)) is not None:
                rec.handle(data)
    pub.close()
    while (data := rec.receiver.recv(timeout=0.05)) is not None:
        rec.handle(data)
    rec.close()
    code, js, out = replay_json(capsys, tmp_path, str(rec.path), "--out", str(tmp_path / "f"))
    assert code == 0, out
    s, m = js["summary"], js["metrics"]
    assert s["topics"]["/tick"]["count"] == 1000 and s["recorder"]["received"] == 1005
    assert s["recorder"]["gaps"] == 0 and s["ticks"]["time_gaps"] == 0
    assert m["e_max"] == pytest.approx(0.03) and m["pose_source"] == "estimate"
    assert m["sat_frac"] == pytest.approx(0.25)
    assert s["events"][0]["to"] == "RUNNING" and s["timing"]["snapshots"] == 4
    assert s["timing"]["late_p99_us"]["max"] == 900.0
    assert s["timing"]["cost_own_p50_us"] == {"median": 41.5, "max": 43.0}
    assert s["timing"]["cost_wire_us"] == {"median": 201.5, "max": 203.0}
    assert (tmp_path / "f" / "lateness.png").exists()
    code = replay.main([str(rec.path)])
    text = capsys.readouterr().out
    assert code == 0 and "tick own work p50 42 us (worst snapshot 43 us)" in text, text


# ------------------------------------------------------------------------- re-run


@pytest.mark.parametrize("sensing", ["ideal", "rtk"])
@pytest.mark.parametrize("ctrl", ["smc", "pid"])
def test_rerun_reproduces_the_recorded_commands(logs, capsys, tmp_path, sensing, ctrl):
    path, _, _ = logs[sensing, ctrl]
    code, js, out = replay_json(capsys, tmp_path, str(path), "--rerun", "--quiet")
    assert code == 0, out
    rr = js["rerun"]
    assert rr["compared"] == rr["steps"] == 1500 and rr["unmatched"] == 0
    assert rr["max_abs_T_l"] <= 1e-9 and rr["max_abs_T_r"] <= 1e-9 and rr["matches"]
    assert "MATCH" in out


def test_rerun_fails_on_a_log_whose_commands_were_altered(logs, capsys, tmp_path):
    path, _, _ = logs["rtk", "smc"]
    bad = tmp_path / "altered.mcap"
    meta = read_metadata(path)
    meta = {k: v for k, v in meta.items() if k != "tmrctl.log"}
    with McapLog(bad, metadata=meta) as log:
        for topic, schema, t, msg in iter_messages(path):
            if topic == "/tick" and msg["seq"] == 700:
                msg["T_l"] += 1e-6
            log.write(topic, schema, t, msg)
    code, js, out = replay_json(capsys, tmp_path, str(bad), "--rerun", "--quiet")
    assert code == 1, out
    assert js["rerun"]["first_mismatch"]["t"] == pytest.approx(1.4)
    assert js["rerun"]["max_abs_T_l"] == pytest.approx(1e-6, rel=1e-3)
    assert "MISMATCH" in out


def test_rerun_with_set_reports_the_open_loop_difference(logs, capsys, tmp_path):
    path, _, _ = logs["ideal", "smc"]
    code, js, out = replay_json(capsys, tmp_path, str(path), "--rerun", "--set",
                                "controller.lambda1=1.0", "--out", str(tmp_path / "f"))
    assert code == 0, out
    assert js["rerun"]["max_abs_T_l"] > 0.01 and not js["rerun"]["matches"]
    assert "open loop" in out and "re-run (open loop)" in out
    assert (tmp_path / "f" / "rerun_torques.png").exists()


def test_rerun_errors_name_the_problem(logs, capsys, tmp_path):
    path, _, _ = logs["ideal", "smc"]
    code, _, out = replay_json(capsys, tmp_path, str(path), "--rerun", "--set",
                               "controller.lambda1=-4")
    assert code == 2 and "controller.lambda1" in out
    code, _, out = replay_json(capsys, tmp_path, str(robot_log(tmp_path / "r.mcap", 50)),
                               "--rerun")
    assert code == 2 and "no /input" in out
    code, _, out = replay_json(capsys, tmp_path, str(path), "--set", "controller.k_y=1")
    assert code == 2 and "--set needs --rerun or --resim" in out


def test_resim_reproduces_then_compares_changed_gains(logs, capsys, tmp_path):
    path, _, m_sim = logs["ideal", "smc"]
    code, js, out = replay_json(capsys, tmp_path, str(path), "--resim", "--quiet")
    assert code == 0, out
    assert js["resim"]["metrics"]["e_mean"] == m_sim["e_mean"]
    assert "reproduces the recorded figure8 run: reference path within 0.000 m" in out
    code, js, out = replay_json(capsys, tmp_path, str(path), "--resim", "--quiet", "--set",
                                "controller.type=pid")
    assert code == 0, out
    assert js["resim"]["metrics"]["e_mean"] != m_sim["e_mean"]
    assert "resim controller.type=pid" in out


# --------------------------------------------------------------------- robustness


def test_a_log_cut_off_is_read_up_to_its_last_chunk(logs, tmp_path):
    path, _, _ = logs["rtk", "smc"]
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(UserWarning):
        reference = sum(1 for m in iter_messages(cut, topics=["/tick"]))  # the project reader
    p = run_cli("replay", str(cut), "--json", str(tmp_path / "c.json"), "--rerun", "--quiet")
    assert p.returncode == 0, p.stderr
    assert "cut off" in p.stderr and "last complete chunk" in p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    js = json.loads((tmp_path / "c.json").read_text())
    assert 0 < js["metrics"]["ticks"] == reference < 1500
    assert js["summary"]["truncated"] and js["rerun"]["matches"]


def test_an_mcap_from_another_system_is_refused(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone else")
        sid = w.register_schema("sensor_msgs/msg/Imu", "jsonschema", b"{}")
        cid = w.register_channel("/imu/data", "json", sid)
        for i in range(50):
            w.add_message(cid, i * 10**7, b'{"ax": 0.1}', i * 10**7)
        w.finish()
    p = run_cli("replay", str(path))
    assert p.returncode == 2
    assert "not a tmrctl log" in p.stderr and "/imu/data (sensor_msgs/msg/Imu)" in p.stderr
    assert "Traceback" not in p.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PK\x03\x04 a zip file, say" * 20)
    p = run_cli("replay", str(junk))
    assert p.returncode == 2 and "not an MCAP file" in p.stderr and "Traceback" not in p.stderr


def versioned_log(path: Path, version: str | None) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="tmrctl")
        if version is not None:
            w.add_metadata("tmrctl.log", {"schema_version": version, "segment": "0"})
        sid = w.register_schema("tmrctl.Tick", "jsonschema", schemas.schema_bytes("tmrctl.Tick"))
        cid = w.register_channel("/tick", "json", sid)
        for i in range(20):
            msg = {k: 0.0 for k in schemas.TICK["required"]}
            msg.update(t=i * 0.002, supervisor=0, flags=0)
            w.add_message(cid, i * 2_000_000, json.dumps(msg).encode(), i * 2_000_000)
        w.finish()
    return path


@pytest.mark.parametrize("version, needle", [
    ("3", "schema version 3 is not supported (this tmrctl reads schema version 1, 2); it "
          "was written by a newer tmrctl"),
    ("0", "schema version 0 is not supported (this tmrctl reads schema version 1, 2); it "
          "was written by an older tmrctl"),
])
def test_other_schema_versions_are_refused_by_name(tmp_path, version, needle):
    p = run_cli("replay", str(versioned_log(tmp_path / f"v{version}.mcap", version)))
    assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr


def test_a_version_1_log_is_still_read(tmp_path, capsys):
    """Version 2 changed only tmrctl.Timing's cost fields: older logs replay as before."""
    code = replay.main([str(versioned_log(tmp_path / "v1.mcap", "1"))])
    out = capsys.readouterr().out
    assert code == 0 and "not supported" not in out


def test_a_log_without_a_version_is_read_with_a_note(tmp_path, capsys):
    code = replay.main([str(versioned_log(tmp_path / "nov.mcap", None))])
    out = capsys.readouterr().out
    assert code == 0 and "no schema version recorded" in out


# ----------------------------------------------------------------------- live view


class WsClient:
    """A minimal RFC 6455 client speaking the Foxglove WebSocket protocol (test peer)."""

    def __init__(self, port: int) -> None:
        self.s = socket.create_connection(("127.0.0.1", port), timeout=5)
        key = base64.b64encode(os.urandom(16)).decode()
        self.s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                        "Sec-WebSocket-Version: 13\r\n"
                        "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.s.recv(4096) or b"\r\n\r\n"
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        assert b" 101 " in head.split(b"\r\n")[0], head

    def _take(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.s.recv(65536)
            if not chunk:
                raise ConnectionError("server closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        b0, b1 = self._take(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._take(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._take(8))[0]
        return b0 & 0x0F, self._take(n)

    def send_json(self, obj: dict) -> None:
        data, mask = json.dumps(obj).encode(), os.urandom(4)
        assert len(data) < 126
        self.s.sendall(bytes([0x81, 0x80 | len(data)]) + mask
                       + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))


def test_record_live_serves_the_stream_to_foxglove(tmp_path):
    sock = str(tmp_path / "tm.sock")
    proc = subprocess.Popen([sys.executable, "-m", "tmrctl.host.recorder.record", "--socket", sock,
                             "--out", str(tmp_path), "--live", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("recording ")
        live = proc.stdout.readline()
        assert live.startswith("live: ws://127.0.0.1:"), live + proc.stderr.read()
        port = int(live.split()[1].rsplit(":", 1)[1])
        pub = tm.TelemetryPublisher(sock)
        tick = {name: 0.25 for name in tm.TICK_FIELDS}
        tick.update({n: math.nan for n in tm.TICK_OPTIONAL}, supervisor=3, flags=0)
        pub.publish_tick(**{**tick, "t": 5.0})  # the first tick advertises the channels
        pub.flush()
        ws = WsClient(port)
        channels: dict[str, dict] = {}
        deadline = time.monotonic() + 10
        while "/tick" not in channels and time.monotonic() < deadline:
            op, data = ws.recv()
            msg = json.loads(data) if op == 1 else {}
            if msg.get("op") == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        assert channels["/tick"]["schemaName"] == "tmrctl.Tick"
        assert channels["/pose"]["schemaName"] == "foxglove.PoseInFrame"
        ws.send_json({"op": "subscribe", "subscriptions": [
            {"id": 9, "channelId": channels["/tick"]["id"]}]})
        got = None
        for i in range(1, 400):
            pub.publish_tick(**{**tick, "t": 5.0 + 0.002 * i, "x": 1.5})
            pub.flush()
            ws.s.settimeout(0.01)
            try:
                op, data = ws.recv()
            except TimeoutError:
                continue
            if op == 2 and data[0] == 1:
                sub, log_time = struct.unpack_from("<IQ", data, 1)
                got = (sub, log_time, json.loads(data[13:]))
                break
        assert got is not None, "no /tick message over the WebSocket"
        assert got[0] == 9 and got[2]["x"] == 1.5 and got[1] == round(got[2]["t"] * 1e9)
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    assert "Traceback" not in err


# --------------------------------------------------------------------- Foxglove layout


def _panels(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def test_foxglove_layout_refers_to_what_the_logs_carry():
    layout = json.loads((ROOT / "docs" / "foxglove" / "tmrctl_layout.json").read_text())
    cfg = layout["configById"]
    panels = _panels(layout["layout"])
    for tab in cfg.get(panels[0], {}).get("tabs", []):
        panels += _panels(tab["layout"])
    assert set(panels) - {layout["layout"]} == set(cfg) - {layout["layout"]}
    topic_schema = {"/tick": "tmrctl.Tick", "/timing": "tmrctl.Timing",
                    "/events": "tmrctl.Event", "/log": "foxglove.Log",
                    "/pose": "foxglove.PoseInFrame", "/true_pose": "foxglove.PoseInFrame",
                    "/reference_pose": "foxglove.PoseInFrame", "/tf": "foxglove.FrameTransform"}
    paths = [p["value"] for c in cfg.values() for p in c.get("paths", [])]
    assert len(paths) > 20
    for p in paths:
        topic, field = p.split(".", 1)
        assert field in schemas.SCHEMAS[topic_schema[topic]]["properties"], p
    for topic in cfg["3D!tmrctl"]["topics"]:
        assert topic in topic_schema
    assert cfg["Log!log"]["topicToRender"] in topic_schema
    assert np.isfinite(cfg["3D!tmrctl"]["cameraState"]["distance"])
