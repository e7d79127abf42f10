"""The loop's telemetry stream: wire format, non-blocking publisher, real sockets."""

from __future__ import annotations

import inspect
import math
import os
import socket
import statistics
import struct
import time

import pytest

from tmrctl.firmware.devices.base import DeviceError
from tmrctl.firmware.io import telemetry as tm

TICK_VALUES = {name: 0.25 * (i + 1) for i, name in enumerate(tm.TICK_FIELDS)}
TICK_VALUES.update(supervisor=3, flags=0x8000_0001)


def recv_all(rx: tm.TelemetryReceiver, timeout: float = 0.3) -> list[tuple[int, int, dict]]:
    out = []
    while (dg := rx.recv(timeout)) is not None:
        out.extend(tm.decode_all(dg))
    return out


@pytest.fixture
def sock_path(tmp_path):
    return str(tmp_path / "telemetry.sock")


def test_publish_tick_signature_is_the_wire_layout():
    params = list(inspect.signature(tm.TelemetryPublisher.publish_tick).parameters)[1:]
    assert tuple(params) == tm.TICK_FIELDS
    assert tm.TICK_STRUCT.size == tm.HEADER.size + struct.calcsize(
        "<" + "".join(c for _, c in tm.TICK_LAYOUT)
    )
    assert set(tm.TICK_OPTIONAL) <= set(tm.TICK_FIELDS)


def test_publish_without_receiver_counts_drops_fast(sock_path):
    pub = tm.TelemetryPublisher(sock_path, batch_bytes=0)
    assert not pub.connected
    costs = []
    for i in range(2000):
        t0 = time.perf_counter()
        pub.publish_tick(**{**TICK_VALUES, "t": i * 0.002})
        costs.append(time.perf_counter() - t0)
    pub.publish_event(1.0, "fault", "x")
    pub.publish_raw(1.0, tm.RAW_CAN, b"\x00" * 8)
    pub.publish_timing(*range(len(tm.TIMING_FIELDS)))
    pub.close()
    assert pub.records == 2003
    assert pub.dropped == 2003 and pub.sent == 0 and pub.errors == 0
    assert statistics.median(costs) < 50e-6  # a few us expected; generous for the VM


def test_disabled_publisher_counts_drops():
    pub = tm.TelemetryPublisher()
    for _ in range(10):
        pub.publish_tick(**TICK_VALUES)
    pub.close()
    assert pub.dropped == 10 and pub.sent == 0


def test_round_trip_every_record_type(sock_path):
    with tm.TelemetryReceiver(sock_path) as rx, tm.TelemetryPublisher(sock_path) as pub:
        assert pub.connected
        pub.publish_tick(**TICK_VALUES)
        sim_free = {**TICK_VALUES}
        for name in tm.TICK_OPTIONAL:
            del sim_free[name]
        pub.publish_tick(**sim_free)
        timing = [1.5, 0.002, 1000, 7, *[float(i) for i in range(len(tm.TIMING_FIELDS) - 4)]]
        pub.publish_timing(*timing)
        pub.publish_raw(2.0, tm.RAW_CAN, b"\x11\x22\x33", aux=0x181)
        pub.publish_raw(2.1, tm.RAW_PLC, bytes(range(16)), tx=True, aux=42)
        pub.publish_raw(2.2, tm.RAW_NMEA, b"$GNGGA,,*00\r\n")
        pub.publish_raw(2.3, tm.RAW_PLC, b"\xab" * 2000)
        pub.publish_event(3.0, "supervisor", "operator request", "IDLE", "RUN", tm.WARNING)
        pub.publish_event(3.1, "fault", "é" * 400)  # 800 bytes: truncated on a char boundary
        got = recv_all(rx)
    assert pub.sent == 9 and pub.dropped == 0
    assert [r[1] for r in got] == list(range(9))  # sequence numbers
    types = [r[0] for r in got]
    assert types == [tm.TICK] * 2 + [tm.TIMING] + [tm.RAW] * 4 + [tm.EVENT] * 2

    tick = got[0][2]
    assert {k: tick[k] for k in tm.TICK_FIELDS} == TICK_VALUES
    assert tick["sender_dropped"] == 0
    bare = got[1][2]
    assert all(math.isnan(bare[k]) for k in tm.TICK_OPTIONAL)
    assert bare["x"] == TICK_VALUES["x"]

    assert [got[2][2][k] for k in tm.TIMING_FIELDS] == timing

    can, plc, nmea, big = (r[2] for r in got[3:7])
    assert (can["channel"], can["aux"], can["data"], can["flags"]) == (
        tm.RAW_CAN, 0x181, b"\x11\x22\x33", 0
    )  # fmt: skip
    assert plc["flags"] == tm.RAW_TX and plc["aux"] == 42 and plc["data"] == bytes(range(16))
    assert nmea["data"] == b"$GNGGA,,*00\r\n"
    assert big["flags"] & tm.RAW_TRUNCATED and big["data"] == b"\xab" * tm.RAW_MAX

    ev = got[7][2]
    assert (ev["t"], ev["level"], ev["kind"], ev["from"], ev["to"], ev["reason"]) == (
        3.0, tm.WARNING, "supervisor", "IDLE", "RUN", "operator request"
    )  # fmt: skip
    long = got[8][2]
    assert long["kind"] == "fault" and set(long["reason"]) == {"é"}
    assert len(("fault" + "\x1f\x1f\x1f" + long["reason"]).encode()) <= tm.EVENT_TEXT_MAX


def test_batching_puts_several_records_in_one_datagram(sock_path):
    with tm.TelemetryReceiver(sock_path) as rx:
        pub = tm.TelemetryPublisher(sock_path, batch_bytes=4096, max_delay_s=10.0)
        for i in range(40):
            pub.publish_tick(**{**TICK_VALUES, "t": float(i)})
        pub.close()
        datagrams = []
        while (dg := rx.recv(0.3)) is not None:
            datagrams.append(dg)
    assert all(len(d) <= 4096 for d in datagrams)
    assert len(datagrams) == pub.datagrams == math.ceil(40 / (4096 // tm.TICK_STRUCT.size))
    records = [r for d in datagrams for r in tm.decode_all(d)]
    assert [r[2]["t"] for r in records] == [float(i) for i in range(40)]


def test_max_delay_sends_a_partial_batch(sock_path):
    with tm.TelemetryReceiver(sock_path) as rx:
        pub = tm.TelemetryPublisher(sock_path, batch_bytes=8192, max_delay_s=0.01)
        pub.publish_tick(**TICK_VALUES)
        assert rx.recv(0.05) is None  # batched, not sent yet
        time.sleep(0.02)
        pub.publish_tick(**TICK_VALUES)  # the oldest record is now past max_delay_s
        dg = rx.recv(0.5)
        assert dg is not None and len(list(tm.decode_all(dg))) == 2
        pub.close()


def test_full_queue_drops_without_blocking_and_keeps_seq_contiguous(sock_path):
    with tm.TelemetryReceiver(sock_path, rcvbuf=64 * 1024) as rx:
        pub = tm.TelemetryPublisher(sock_path, batch_bytes=0)
        t0 = time.perf_counter()
        for i in range(3000):  # the receiver reads nothing meanwhile
            pub.publish_tick(**{**TICK_VALUES, "t": float(i)})
        elapsed = time.perf_counter() - t0
        got = recv_all(rx, timeout=0.2)
        pub.close()
    assert pub.dropped > 0 and pub.dropped + pub.sent == 3000
    assert len(got) == pub.sent
    assert [r[1] for r in got] == list(range(pub.sent))  # drops leave no hole in seq
    # each record tells how many had been dropped before it; never decreasing
    reported = [r[2]["sender_dropped"] for r in got]
    assert reported == sorted(reported) and reported[-1] <= pub.dropped
    assert elapsed < 2.0  # 3000 non-blocking sends (a blocking one would hang)


def test_publisher_connects_when_receiver_appears_and_after_restart(sock_path):
    pub = tm.TelemetryPublisher(sock_path, batch_bytes=0, reconnect_s=0.0)
    pub.publish_tick(**TICK_VALUES)
    assert pub.dropped == 1
    rx = tm.TelemetryReceiver(sock_path)
    pub.publish_tick(**TICK_VALUES)
    assert pub.connected and pub.sent == 1
    (rtype, seq, fields), = recv_all(rx)  # fmt: skip
    assert (rtype, seq, fields["sender_dropped"]) == (tm.TICK, 0, 1)
    rx.close()  # the recorder goes away ...
    pub.publish_tick(**TICK_VALUES)
    assert pub.dropped == 2 and not pub.connected
    rx = tm.TelemetryReceiver(sock_path)  # ... and comes back on the same path
    pub.publish_tick(**TICK_VALUES)
    (rtype, seq, fields), = recv_all(rx)  # fmt: skip
    assert (seq, fields["sender_dropped"]) == (1, 2)
    rx.close()
    pub.close()


def test_udp_forwarding():
    with tm.TelemetryReceiver(udp=("127.0.0.1", 0)) as rx:
        host, port = rx.address
        with tm.TelemetryPublisher(udp=(host, port)) as pub:
            assert pub.batch_bytes <= 1400
            for i in range(30):
                pub.publish_tick(**{**TICK_VALUES, "t": float(i)})
            pub.publish_raw(1.0, tm.RAW_NMEA, b"$X" * 600)  # a large record still fits
        got = recv_all(rx)
    assert [r[2]["t"] for r in got[:30]] == [float(i) for i in range(30)]
    assert got[30][2]["data"] == b"$X" * 512


def test_bad_arguments_are_counted_not_raised(sock_path):
    with tm.TelemetryReceiver(sock_path) as rx, tm.TelemetryPublisher(sock_path) as pub:
        pub.publish_tick(**{**TICK_VALUES, "x": None})
        pub.publish_tick(**{**TICK_VALUES, "supervisor": 999})  # does not fit a byte
        pub.publish_timing(1.0)  # too few numbers
        pub.publish_raw(1.0, tm.RAW_CAN, None)
        pub.publish_event(1.0, None)
        pub.publish_tick(**TICK_VALUES)
        pub.flush()
        got = recv_all(rx)
    assert pub.errors == 5 and pub.dropped == 5 and pub.sent == 1
    assert [(r[0], r[1]) for r in got] == [(tm.TICK, 0)]


def test_decode_rejects_garbage():
    pub_buf = bytearray(tm.TICK_STRUCT.size)
    values = [TICK_VALUES[k] for k in tm.TICK_FIELDS]
    size = tm.TICK_STRUCT.size
    tm.TICK_STRUCT.pack_into(pub_buf, 0, tm.MAGIC, tm.VERSION, tm.TICK, size, 5, 0, *values)
    assert tm.decode(bytes(pub_buf))[:2] == (tm.TICK, 5)
    cases = {
        "short": bytes(pub_buf[:10]),
        "magic": b"XXXX" + bytes(pub_buf[4:]),
        "version": bytes(pub_buf[:4]) + bytes([99]) + bytes(pub_buf[5:]),
        "type": bytes(pub_buf[:5]) + bytes([77]) + bytes(pub_buf[6:]),
        "cut": bytes(pub_buf[:-3]),
    }
    for what, data in cases.items():
        with pytest.raises(tm.DecodeError):
            tm.decode(data)
            pytest.fail(what)


def test_configuration_errors(tmp_path):
    with pytest.raises(DeviceError):
        tm.TelemetryPublisher(str(tmp_path / "a"), udp=("127.0.0.1", 9))
    with pytest.raises(DeviceError):
        tm.TelemetryPublisher(udp=("127.0.0.1", "port"))
    with pytest.raises(DeviceError):
        tm.TelemetryReceiver()
    plain = tmp_path / "not_a_socket"
    plain.write_text("keep me")
    with pytest.raises(DeviceError, match="cannot bind"):
        tm.TelemetryReceiver(str(plain))
    assert plain.read_text() == "keep me"


def test_stale_socket_file_is_replaced(sock_path):
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    stale.bind(sock_path)
    stale.close()  # a killed recorder leaves its socket file behind
    assert os.path.exists(sock_path)
    with tm.TelemetryReceiver(sock_path) as rx, tm.TelemetryPublisher(sock_path) as pub:
        pub.publish_tick(**TICK_VALUES)
        pub.flush()
        assert rx.recv(0.5) is not None
    assert not os.path.exists(sock_path)


def test_a_ticks_records_and_device_traffic_decode_as_published_across_batches(sock_path):
    """publish_step (TICK + INPUT from the step's records) and publish_device_traffic (RAW)
    give the records publish_tick / publish_raw give (and INPUT_LAYOUT), seq contiguous,
    also where a batch fills up in between."""
    from tmrctl.firmware.control.step import StepInput, StepOutput

    rx = tm.TelemetryReceiver(sock_path)
    pub = tm.TelemetryPublisher(sock_path, batch_bytes=1000, max_delay_s=10.0)
    inp, out = StepInput(), StepOutput()
    inp.dt, inp.theta_l, inp.fix, inp.fix_e, inp.gyro = 0.002, 1.5, True, 3.25, None
    out.est_x, out.e_y, out.T_l, out.running, out.T_ctl_r = 0.5, -0.01, 2.0, True, 7.0
    got = []
    for k in range(12):
        inp.t = out.t = k * 0.002
        pub.publish_step(inp.t, inp, out, 3, 2)
        pub.publish_device_traffic(inp.t, b"\x01" * 30, b"\x02" * 40,
                                   [(0x181, b"c" * 8), (0x281, b"s" * 8)])
        while (d := rx.recv(0)) is not None:
            got.extend(tm.decode_all(d))
    pub.flush()
    while (d := rx.recv(0.2)) is not None:
        got.extend(tm.decode_all(d))
    rx.close()
    assert pub.dropped == 0 and pub.records == 12 * 6 == len(got)
    assert [seq for _r, seq, _f in got] == list(range(len(got)))
    kinds = [r for r, _s, _f in got]
    assert kinds == [tm.TICK, tm.INPUT, tm.RAW, tm.RAW, tm.RAW, tm.RAW] * 12
    tick, inp_rec, cmd, st, c1, _c2 = (f for _r, _s, f in got[-6:])
    assert tick["t"] == 11 * 0.002 and tick["x"] == 0.5 and tick["e_y"] == -0.01
    assert tick["T_l"] == 2.0 and tick["supervisor"] == 3 and tick["flags"] == 2
    assert math.isnan(tick["x_true"]) and math.isnan(tick["x_d"])
    assert inp_rec["theta_l"] == 1.5 and inp_rec["fix"] == 1 and inp_rec["fix_e"] == 3.25
    assert math.isnan(inp_rec["gyro"]) and inp_rec["running"] == 1 and inp_rec["T_ctl_r"] == 7.0
    assert cmd["flags"] == tm.RAW_TX and cmd["data"] == b"\x01" * 30 and st["flags"] == 0
    assert c1["channel"] == tm.RAW_CAN and c1["aux"] == 0x181 and c1["data"] == b"c" * 8
