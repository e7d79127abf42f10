"""The recorder: a real `tmrctl record` process fed by a real publisher."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter

import pytest
from mcap.reader import make_reader

from tmrctl.firmware.io import telemetry as tm
from tmrctl.host.log import schemas
from tmrctl.host.log.mcap_log import iter_messages, segment_paths
from tmrctl.host.log.scan import TruncatedLogWarning, read_metadata
from tmrctl.host.recorder import record

TICK = {name: 0.5 + 0.01 * i for i, name in enumerate(tm.TICK_FIELDS)}
TICK.update(supervisor=2, flags=1)
TICK.update({name: math.nan for name in tm.TICK_OPTIONAL})  # a real robot: no true slip/pose


def tick(i: int, **over: float) -> dict:
    return {**TICK, "t": 100.0 + i * 0.002, "x": 0.001 * i, **over}


class RecorderProcess:
    """`python -m tmrctl.host.recorder.record ...` with its first output line parsed."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.host.recorder.record", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = self.proc.stdout.readline()  # "recording <where> -> <file>"
        assert line.startswith("recording "), line + self.proc.stderr.read()
        where, _, out = line.strip()[len("recording ") :].partition(" -> ")
        self.where = where
        self.path = out

    def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str]:
        self.proc.send_signal(sig)
        out, err = self.proc.communicate(timeout=15)
        return self.proc.returncode, out + err


def summary(path) -> dict[str, int]:
    md = read_metadata(path)["tmrctl.recorder.summary"]
    return {k: int(v) for k, v in md.items() if v.lstrip("-").isdigit()}


def test_recorder_process_records_a_fast_stream_and_accounts_for_drops(tmp_path):
    sock = str(tmp_path / "tm.sock")
    meta = tmp_path / "run.json"
    meta.write_text(
        json.dumps({"robot": {"mass_kg": 16.3}, "terrain": {"name": "sand"}, "seed": 7})
    )
    rec = RecorderProcess("--socket", sock, "--out", str(tmp_path / "out"), "--metadata", str(meta))
    n = 5000
    pub = tm.TelemetryPublisher(sock)
    for i in range(n):  # as fast as the publisher goes: the recorder cannot keep up
        pub.publish_tick(**tick(i))
        if i % 500 == 0:
            pub.publish_raw(100.0 + i * 0.002, tm.RAW_CAN, b"\x01\x02\x03", aux=0x181)
    pub.publish_timing(110.0, 0.002, n, 3, *[1.0] * 11)
    pub.publish_event(110.0, "supervisor", "test over", "RUN", "IDLE", tm.WARNING)
    pub.close()
    code, output = rec.stop(signal.SIGTERM)
    assert code == 0, output

    with open(rec.path, "rb") as f:  # complete: summary and footer present
        assert make_reader(f).get_summary().statistics.message_count > 0
    s = summary(rec.path)
    assert s["received"] == pub.sent  # a Unix socket loses nothing in transit ...
    assert s["gaps"] == 0 and s["bad"] == 0
    assert s["received"] + pub.dropped + s["gaps"] == pub.records  # ... and drops are exact
    assert s["sender_dropped"] <= pub.dropped
    assert s["received"] > 0

    msgs = list(iter_messages(rec.path))
    topics = Counter(m[0] for m in msgs)
    assert topics["/tick"] == s["by_type.tick"] == topics["/pose"] == topics["/reference_pose"]
    assert topics["/raw/can"] == s["by_type.raw"]
    assert topics["/recorder"] == 1
    seqs = [m[3]["seq"] for m in msgs if m[0] == "/tick"]
    assert seqs == sorted(seqs)
    for topic, schema, _t, msg in msgs:
        assert schemas.validate(schema, msg) == [], (topic, msg)
    final = next(m[3] for m in msgs if m[0] == "/recorder")
    assert final["received"] == s["received"]

    md = read_metadata(rec.path)
    assert md["robot"] == {"mass_kg": "16.3"} and md["terrain"] == {"name": "sand"}
    assert md["config"] == {"seed": "7"}
    assert md["tmrctl.recorder"]["telemetry_version"] == str(tm.VERSION)


def test_paced_stream_is_recorded_completely_with_every_topic(tmp_path):
    sock = str(tmp_path / "tm.sock")
    rec = RecorderProcess("--socket", sock, "--out", str(tmp_path))
    pub = tm.TelemetryPublisher(sock)
    n = 1000
    next_t = time.perf_counter()
    for i in range(n):  # 2 kHz, four times the loop's rate
        while time.perf_counter() < next_t:
            pass
        next_t += 0.0005
        t = 100.0 + i * 0.002
        sim = {"s_l": 0.1, "s_r": 0.2, "x_true": 1.0, "y_true": 2.0, "phi_true": 0.3}
        pub.publish_tick(**tick(i, **(sim if i % 2 else {})))
        if i % 100 == 0:
            pub.publish_raw(t, tm.RAW_PLC, bytes(range(16)), tx=True, aux=7)
            pub.publish_raw(t, tm.RAW_NMEA, b"$GNGGA,120000.00,,,,,0,,,,,,,,*00\r\n")
            pub.publish_raw(t, tm.RAW_CAN, b"\xaa\xbb", aux=0x201)
    pub.publish_event(103.0, "supervisor", "done", "RUN", "IDLE")
    pub.publish_timing(103.0, 0.002, n, 0, *[2.0] * 11)
    pub.close()
    code, output = rec.stop(signal.SIGINT)
    assert code == 0, output
    assert pub.dropped == 0  # batching keeps the Unix socket's 11-datagram queue from filling
    msgs = list(iter_messages(rec.path))
    topics = Counter(m[0] for m in msgs)
    assert topics["/tick"] == n and topics["/true_pose"] == n // 2
    assert topics["/raw/plc"] == topics["/raw/nmea"] == topics["/raw/can"] == n // 100
    assert topics["/events"] == topics["/log"] == topics["/timing"] == 1
    ticks = [m[3] for m in msgs if m[0] == "/tick"]
    pairs = zip(ticks[:-1], ticks[1:], strict=True)
    assert all(a["seq"] < b["seq"] and a["t"] < b["t"] for a, b in pairs)
    assert "s_l" not in ticks[0] and ticks[1]["s_l"] == 0.1
    nmea = next(m[3] for m in msgs if m[0] == "/raw/nmea")
    assert nmea["sentence"] == "$GNGGA,120000.00,,,,,0,,,,,,,,*00"
    plc = next(m[3] for m in msgs if m[0] == "/raw/plc")
    assert plc["data"] == bytes(range(16)).hex() and plc["direction"] == "tx"
    log = next(m[3] for m in msgs if m[0] == "/log")
    assert log["message"] == "supervisor RUN -> IDLE: done" and log["level"] == tm.INFO
    pose = next(m for m in msgs if m[0] == "/pose")
    assert pose[3]["timestamp"] == schemas.foxglove_time(pose[2])
    assert summary(rec.path)["gaps"] == 0


def test_sigkilled_recorder_leaves_a_log_readable_up_to_the_last_flush(tmp_path):
    sock = str(tmp_path / "tm.sock")
    rec = RecorderProcess("--socket", sock, "--out", str(tmp_path), "--flush-s", "0.2")
    pub = tm.TelemetryPublisher(sock)
    first = 400
    for i in range(first):
        pub.publish_tick(**tick(i))
        time.sleep(0.001)
    pub.flush()
    time.sleep(1.2)  # idle for several flush intervals: the recorder flushes everything
    for i in range(first, first + 2000):  # then keep it busy while it is killed
        pub.publish_tick(**tick(i))
        if i == first + 1000:
            rec.proc.send_signal(signal.SIGKILL)
    pub.close()
    rec.proc.wait(10)
    assert rec.proc.returncode == -signal.SIGKILL
    with pytest.warns(TruncatedLogWarning):
        seqs = [m[3]["seq"] for m in iter_messages(rec.path, topics=["/tick"])]
    assert len(seqs) >= first  # everything before the idle period's flush
    assert seqs == list(range(len(seqs)))  # a clean prefix
    with pytest.warns(TruncatedLogWarning):
        assert "tmrctl.recorder" in read_metadata(rec.path)


def test_udp_recorder_with_rotation(tmp_path):
    rec = RecorderProcess(
        "--udp", "127.0.0.1:0", "--out", str(tmp_path / "x.mcap"), "--rotate-mb", "0.05"
    )
    assert rec.where.startswith("udp 127.0.0.1:")
    port = int(rec.where.rsplit(":", 1)[1])
    pub = tm.TelemetryPublisher(udp=("127.0.0.1", port))
    n = 2000
    for i in range(n):
        pub.publish_tick(**tick(i))
        if i % 50 == 0:
            time.sleep(0.005)
    pub.close()
    time.sleep(0.3)
    code, output = rec.stop(signal.SIGTERM)
    assert code == 0, output
    files = segment_paths(rec.path)
    assert len(files) >= 3 and files[0].name == "x.mcap"
    for p in files:  # every segment a complete MCAP with the metadata repeated
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None
        assert "tmrctl.recorder" in read_metadata(p)
    s = summary(files[-1])
    seqs = [m[3]["seq"] for m in iter_messages(files, topics=["/tick"])]
    assert len(seqs) == s["received"] == s["by_type.tick"]
    # UDP: the publisher cannot see losses; they show up as gaps at the recorder
    assert s["received"] + s["gaps"] + pub.dropped == pub.records
    assert seqs == sorted(seqs)


def test_sequence_accounting_in_process(tmp_path):
    sock = str(tmp_path / "tm.sock")
    rx = tm.TelemetryReceiver(sock)
    pub = tm.TelemetryPublisher(sock, batch_bytes=0)
    datagrams = []
    for i in range(20):  # one at a time: a Unix socket queues only ~11 datagrams
        pub.publish_tick(**tick(i))
        datagrams.append(rx.recv(0.5))
    rx.close()
    rec = record.Recorder(tmp_path / "acc.mcap")
    for k, dg in enumerate(datagrams):
        if k not in (3, 4, 10):  # lost in transit
            rec.handle(dg)
    rec.handle(b"garbage that is not a record")
    rec.handle(datagrams[19][:-5])  # cut short
    # the publisher restarts: its seq starts at 0 again
    rx = tm.TelemetryReceiver(sock)
    pub2 = tm.TelemetryPublisher(sock, batch_bytes=0)
    pub2.publish_tick(**tick(0))
    pub2.publish_tick(**tick(1, t=math.nan))  # unwritable: counted as bad
    rec.handle(rx.recv(0.5))
    rec.handle(rx.recv(0.5))
    rx.close()
    s = rec.stats()
    assert s["received"] == 17 + 2 and s["gaps"] == 3 and s["restarts"] == 1
    assert s["bad"] == 3
    rec.close()
    rec.close()  # idempotent
    ticks = list(iter_messages(tmp_path / "acc.mcap", topics=["/tick"]))
    assert len(ticks) == 18
    assert summary(tmp_path / "acc.mcap")["gaps"] == 3


def test_bad_command_lines(tmp_path, capsys):
    with pytest.raises(SystemExit):
        record.main(["--out", str(tmp_path)])  # no source
    with pytest.raises(SystemExit):
        record.main(["--udp", "nowhere", "--out", str(tmp_path)])
    plain = tmp_path / "file"
    plain.write_text("x")
    assert record.main(["--socket", str(plain), "--out", str(tmp_path)]) == 2
    assert "cannot bind" in capsys.readouterr().err
    bad_meta = tmp_path / "meta.json"
    bad_meta.write_text("[1, 2]")
    args = ["--socket", str(tmp_path / "s"), "--out", str(tmp_path), "--metadata", str(bad_meta)]
    assert record.main(args) == 2
    assert os.path.exists(plain)
