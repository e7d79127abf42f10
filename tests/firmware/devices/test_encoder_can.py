"""Encoder counter card over CAN: reader, DBC and emulator on real python-can buses."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
import uuid

import can
import cantools
import pytest

from tmrctl.firmware.devices.base import DeviceError, Health, available, create
from tmrctl.firmware.devices.encoder.can_card import (
    DBC_PATH,
    LEFT_FAULT,
    LEFT_QUAD_ERROR,
    RIGHT_FAULT,
    EncoderCard,
    crc8_j1850,
    dbc_ids,
)
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator

CPR = 8192
Q = math.tau / CPR  # one count in radians


def theta_of(k: int) -> float:
    return math.tau * k / CPR


@pytest.fixture
def channel():
    return f"enc-{uuid.uuid4().hex[:12]}"


@pytest.fixture
def card(channel):
    c = create("encoder", "can_card", interface="virtual", channel=channel)
    c.configure()
    c.activate()
    yield c
    c.cleanup()


def make_emu(channel, **kw):
    return EncoderCardEmulator(interface="virtual", channel=channel, **kw)


@pytest.fixture
def emu(channel):
    e = make_emu(channel)
    yield e
    e.close()


def test_registered_and_ids_come_from_dbc():
    assert "can_card" in available("encoder")
    assert dbc_ids() == {"counts": 0x181, "status": 0x182, "gyro": 0x183}
    db = cantools.database.load_file(str(DBC_PATH))
    for msg in db.messages:
        assert msg.length == 8 and not msg.is_extended_frame
        assert msg.comment and all(s.comment for s in msg.signals)
        assert msg.cycle_time == 2


def test_crc8_check_value():
    assert crc8_j1850(b"123456789") == 0x4B


def test_counts_to_angles_exact(card, emu):
    t = 10.0
    for k in [0, 1, -1, 8192, -8191, 123_456, 10**6, -(10**6), 7]:
        t += 0.002
        emu.publish(t, theta_of(k), theta_of(-2 * k + 3))
        card.read(t)
        assert card.count_l == k and card.count_r == -2 * k + 3
        assert card.theta_l == theta_of(k)
        assert card.theta_r == theta_of(-2 * k + 3)
        assert card.card_time == pytest.approx(t, abs=1e-6)
        assert card.arrival == t
    assert card.samples == 9 and card.lost == 0 and card.duplicates == 0
    assert card.health is Health.OK


@pytest.mark.parametrize("offset", [2**31 - 50, 2**32 - 50])
def test_wrap_forward_and_backward_is_continuous(channel, card, offset):
    emu = make_emu(channel, counts_offset=(offset, offset), time_offset_us=2**32 - 20_000)
    try:
        path = list(range(0, 200, 7)) + list(range(200, -200, -13)) + list(range(-200, 10, 11))
        raws = []
        t = 0.0
        for k in path:
            emu.publish(t, theta_of(k), theta_of(-k))
            card.read(t)
            raws.append(card.raw_l)
            if k == path[0]:
                l0, r0, c0 = card.theta_l, card.theta_r, card.card_time
            assert card.theta_l - l0 == pytest.approx(theta_of(k), abs=1e-9)
            assert card.theta_r - r0 == pytest.approx(theta_of(-k), abs=1e-9)
            assert card.card_time - c0 == pytest.approx(t, abs=1e-6)
            t += 0.003
        # The raw counter really crossed the wrap, in both directions.
        wire = raws if offset < 2**32 - 2**30 else [r & 0xFFFFFFFF for r in raws]
        jumps = [b - a for a, b in zip(wire, wire[1:], strict=False) if abs(b - a) > 2**30]
        assert len(jumps) >= 2 and any(j > 0 for j in jumps) and any(j < 0 for j in jumps)
        assert t * 1e6 > 20_000  # and the card clock crossed 2**32
        assert card.samples == len(path)
    finally:
        emu.close()


def test_lost_cycles_and_half_cycles_are_counted(card, emu):
    t, k = 0.0, 0
    for i in range(30):
        if i == 10:
            emu.drop_next(3)  # whole cycles lost on the wire
        if i == 20:
            emu.drop_next(1, "counts")  # STATUS without its COUNTS
        if i == 25:
            emu.drop_next(1, "status")  # COUNTS without its STATUS
        t += 0.002
        k += 5
        emu.publish(t, theta_of(k), theta_of(k))
        card.read(t)
    assert card.lost == 3 + 1
    assert card.unpaired == 2
    assert card.samples == 30 - 3 - 2
    assert card.count_l == k and card.theta_r == theta_of(k)


def test_counts_of_another_cycle_are_rejected_by_the_crc(card, emu):
    """STATUS n and COUNTS n+1 lost: the COUNTS held (cycle n) must not pair with STATUS n+1."""
    t = 0.0
    for i in range(10):
        if i == 5:
            emu.drop_next(1, "status")
        if i == 6:
            emu.drop_next(1, "counts")
        t += 0.002
        emu.publish(t, theta_of(100 * i), 0.0)
        card.read(t)
        if i == 6:
            assert card.count_l == 400 and card.card_time == pytest.approx(t - 0.004)
    assert card.lost == 1 and card.unpaired == 1 and card.samples == 8
    assert card.count_l == 900


def test_seq_wraps_without_false_losses(card, emu):
    for i in range(600):
        emu.publish(i * 0.002, theta_of(i), 0.0)
        card.read(i * 0.002)
    assert card.samples == 600 and card.lost == 0 and card.duplicates == 0


@pytest.mark.parametrize("read_every_cycle", [True, False])
def test_duplicates_are_counted_and_add_no_motion(card, emu, read_every_cycle):
    t, k = 0.0, 0
    for i in range(20):
        if i == 5:
            emu.duplicate_next(4)
        t += 0.002
        k += 100
        emu.publish(t, theta_of(k), theta_of(-k), 0.01 * i)
        if read_every_cycle:
            card.read(t)
    card.read(t)  # 72 frames queued when reading only here: two drains
    card.read(t)
    assert card.duplicates == 4
    assert card.gyro_duplicates == 4
    assert card.lost == 0 and card.unpaired == 0
    assert card.samples == 20
    assert card.count_l == 2000 and card.count_r == -2000


def test_stale_degraded_then_lost_then_back(card, emu):
    card.read(0.5)
    assert card.health is Health.LOST and not card.fresh(0.5)  # nothing yet
    emu.publish(1.0, 0.1, 0.2)
    card.read(1.0)
    assert card.health is Health.OK and card.fresh(1.0)
    card.read(1.0 + card.stale_after_s + 0.005)
    assert card.health is Health.DEGRADED and not card.fresh(1.015)
    assert card.age(1.015) == pytest.approx(0.015)
    emu.silence = True  # the card keeps counting but nothing reaches the bus
    emu.publish(1.1, 0.3, 0.4)
    card.read(1.0 + card.lost_after_s + 0.01)
    assert card.health is Health.LOST
    emu.silence = False
    emu.publish(1.6, 0.5, 0.6)
    card.read(1.6)
    assert card.health is Health.OK and card.lost == 1
    assert card.theta_l == theta_of(round(0.5 / Q))
    emu.status = LEFT_FAULT
    emu.publish(1.602, 0.5, 0.6)
    card.read(1.602)
    assert card.health is Health.DEGRADED and card.status & LEFT_FAULT


def test_gyro_frames_rate_and_timestamp(channel, card):
    emu = make_emu(channel, time_offset_us=2**24 - 3_000)  # cross the 24-bit stamp wrap
    try:
        for i in range(10):
            t = i * 0.002
            if i == 6:
                emu.drop_next(2, "gyro")
            emu.publish(t, 0.0, 0.0, -0.5 + 0.123456 * i)
            card.read(t)
            if i < 6 or i >= 8:
                assert card.yaw_rate == pytest.approx(-0.5 + 0.123456 * i, abs=1e-6)
                assert card.gyro_time == card.card_time
                assert card.gyro_fresh(t)
        assert card.gyro_frames == 8 and card.gyro_lost == 2
        assert card.samples == 10
        assert not card.gyro_fresh(t + 1.0)
        # A gyro sample newer than the last encoder sample (its STATUS was lost) ...
        emu.drop_next(1, "status")
        emu.publish(t + 0.002, 0.0, 0.0, 0.3)
        card.read(t + 0.002)
        assert card.gyro_time - card.card_time == pytest.approx(0.002, abs=1e-9)
        # ... and one older than it (hand-made with cantools), both placed correctly.
        db = cantools.database.load_file(str(DBC_PATH))
        older = (card.card_time_us - 5_000) & 0xFFFFFF
        data = db.encode_message("GYRO", {"YawRate": -0.1, "GyroTimestamp": older * 1e-6,
                                          "GyroSeq": (card.gyro_seq + 1) & 0xFF})
        emu.bus.send(can.Message(arbitration_id=0x183, data=data, is_extended_id=False))
        card.read(t + 0.003)
        assert card.gyro_time - card.card_time == pytest.approx(-0.005, abs=1e-9)
        assert card.yaw_rate == pytest.approx(-0.1, abs=1e-6) and card.gyro_lost == 2
    finally:
        emu.close()


def test_card_reset_keeps_angles_continuous(card, emu):
    t = 0.0
    for k in range(0, 1000, 100):
        t += 0.002
        emu.publish(t, theta_of(k), theta_of(2 * k))
        card.read(t)
    emu.reset_card()
    t += 0.002
    emu.publish(t, theta_of(1000), theta_of(2000))  # counters restart at 0 here
    card.read(t)
    assert card.card_resets == 1
    assert card.count_l == 900 and card.count_r == 1800  # the restart is not motion
    for k in range(1100, 1500, 100):
        t += 0.002
        emu.publish(t, theta_of(k), theta_of(2 * k))
        card.read(t)
    assert card.count_l == 1300 and card.count_r == 2600
    assert card.card_resets == 1  # the flag stays up but only its edge counts
    assert card.card_time == pytest.approx(t, abs=1e-5)


def test_cantools_decodes_emulated_frames_like_the_reader(channel, card):
    db = cantools.database.load_file(str(DBC_PATH))
    sniffer = can.Bus(interface="virtual", channel=channel)
    emu = make_emu(channel, temperature_c=-7)
    try:
        for i, (kl, kr) in enumerate([(0, 0), (5, -5), (-70_000, 123_456), (2**30, -(2**30))]):
            t = 1.5 + 0.002 * i
            emu.status = (LEFT_QUAD_ERROR | RIGHT_FAULT) if i % 2 else 0
            emu.publish(t, theta_of(kl), theta_of(kr), 0.75 - 0.3 * i)
            card.read(t)
            got = {}
            while (m := sniffer.recv(0)) is not None:
                got[m.arbitration_id] = (db.decode_message(m.arbitration_id, m.data,
                                                           decode_choices=False), m.data)
            counts, counts_data = got[card.ids["counts"]]
            status, _ = got[card.ids["status"]]
            gyro, _ = got[card.ids["gyro"]]
            assert counts["CountLeft"] == card.raw_l == kl
            assert counts["CountRight"] == card.raw_r == kr
            assert math.tau * counts["CountLeft"] / CPR == card.theta_l
            assert math.tau * counts["CountRight"] / CPR == card.theta_r
            assert status["Timestamp"] == pytest.approx(card.card_time, rel=1e-12)
            assert status["Seq"] == card.seq == i
            assert status["LeftFault"] == bool(card.status & 0x01)
            assert status["RightFault"] == bool(card.status & 0x02)
            assert status["LeftQuadError"] == bool(card.status & 0x04)
            assert status["RightQuadError"] == bool(card.status & 0x08)
            assert status["TxOverflow"] == status["GyroFault"] == status["CardReset"] == 0
            assert status["CountsCrc"] == crc8_j1850(counts_data)
            assert status["CardTemperature"] == card.temperature_c == -7
            assert gyro["YawRate"] == pytest.approx(card.yaw_rate, rel=1e-12, abs=1e-12)
            assert gyro["GyroTimestamp"] == pytest.approx(card.gyro_time, rel=1e-12)
            assert gyro["GyroSeq"] == card.gyro_seq == i
        assert card.samples == 4 and card.quad_errors == 2

        # The other way: frames encoded by cantools from physical values read back.
        counts = db.encode_message("ENCODER_COUNTS", {"CountLeft": -3, "CountRight": 40_000})
        status = db.encode_message("ENCODER_STATUS", {
            "Timestamp": 1.51, "Seq": 4, "LeftFault": 0, "RightFault": 0,
            "LeftQuadError": 0, "RightQuadError": 0, "TxOverflow": 0, "GyroFault": 0,
            "CardReset": 0, "CountsCrc": crc8_j1850(counts), "CardTemperature": 21,
        })
        for fid, data in ((0x181, counts), (0x182, status)):
            sniffer.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        card.read(2.0)
        assert card.samples == 5 and card.unpaired == 0
        assert card.raw_l == -3 and card.raw_r == 40_000
        assert card.card_time == pytest.approx(1.51, abs=1e-9)
        assert card.temperature_c == 21
    finally:
        emu.close()
        sniffer.shutdown()


def test_foreign_and_malformed_frames_are_counted(channel, card, emu):
    other = can.Bus(interface="virtual", channel=channel)
    try:
        other.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=True))
        other.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
        other.send(can.Message(arbitration_id=0x182, data=bytes(5), is_extended_id=False))
        emu.publish(0.0, 1.0, 1.0)
        card.read(0.0)
        assert card.foreign_frames == 2 and card.bad_frames == 1
        assert card.samples == 1 and card.health is Health.OK
    finally:
        other.shutdown()


def test_drain_is_bounded_per_read(channel, emu):
    card = EncoderCard(interface="virtual", channel=channel, max_frames_per_read=4)
    card.configure()
    try:
        for i in range(5):
            emu.publish(i * 0.002, theta_of(i), 0.0)
        card.read(0.01)
        assert card.frames == 4 and card.drain_limited == 1 and card.samples == 2
        card.read(0.011)
        card.read(0.012)
        assert card.samples == 5 and card.count_l == 4
    finally:
        card.cleanup()


def test_bus_error_does_not_raise_and_reopens_with_backoff(card, emu):
    emu.publish(0.0, 0.0, 0.0)
    card.read(0.0)
    assert card.health is Health.OK
    card.bus.shutdown()  # the interface dies under the reader
    card.read(0.001)
    assert card.health is Health.LOST and card.bus_errors == 1 and card.last_error
    card.read(0.002)  # still within the backoff: no reopen attempt yet
    assert card.reopens == 0 and card.health is Health.LOST
    card.read(0.001 + card.reopen_backoff_s + 0.001)
    assert card.reopens == 1
    emu.publish(0.1, theta_of(42), 0.0)
    card.read(0.1)
    assert card.health is Health.OK and card.count_l == 42 and card.bus_errors == 1


def test_bad_interface_and_parameters_give_clear_errors():
    with pytest.raises(DeviceError, match=r"'no_such_can'.*'chan7'"):
        EncoderCard(interface="no_such_can", channel="chan7").configure()
    with pytest.raises(DeviceError, match=r"'socketcan' channel 'tmrcan9'"):
        EncoderCard(interface="socketcan", channel="tmrcan9").configure()  # no CAN here
    with pytest.raises(DeviceError, match="counts_per_rev"):
        create("encoder", "can_card", interface="virtual", channel="x", counts_per_rev=0)
    with pytest.raises(DeviceError, match="distinct"):
        EncoderCard(interface="virtual", channel="x", ids={"counts": 0x182})
    with pytest.raises(DeviceError, match="stale_after_s"):
        EncoderCard(interface="virtual", channel="x", stale_after_s=0.0)


def test_periodic_publisher_follows_time(channel, card, emu):
    t0 = time.monotonic()  # card time starts near 0: the 32-bit us counter wraps at 71.6 min
    pub = emu.run_periodic(500.0, lambda t: (1.5 * t, -0.5 * t, 0.2),
                           clock=lambda: time.monotonic() - t0)
    try:
        deadline = time.monotonic() + 5.0
        while card.samples < 100 and time.monotonic() < deadline:
            card.read(time.monotonic())
            time.sleep(0.001)
    finally:
        pub.stop()
    card.read(time.monotonic())
    assert card.samples >= 100 and pub.errors == 0
    assert card.theta_l == pytest.approx(1.5 * card.card_time, abs=Q)
    assert card.theta_r == pytest.approx(-0.5 * card.card_time, abs=Q)
    assert card.yaw_rate == pytest.approx(0.2, abs=1e-6)


def test_udp_multicast_across_processes():
    port = 20_000 + (os.getpid() * 7 + int(time.time())) % 20_000
    group = "239.74.163.2"
    card = EncoderCard(interface="udp_multicast", channel=group, bus_kwargs={"port": port})
    card.configure()
    card.activate()
    speed_l, speed_r = 2.0, -1.0
    proc = subprocess.Popen(
        [sys.executable, "-m", "tmrctl.hil.peers.encoder.can_card", "--interface", "udp_multicast",
         "--channel", group, "--port", str(port), "--rate", "500", "--duration", "1.5",
         "--speed-left", str(speed_l), "--speed-right", str(speed_r), "--gyro", "0.25",
         "--counts-offset", str(2**32 - 3000)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        first = None
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and proc.poll() is None:
            card.read(time.monotonic())
            if first is None and card.samples:
                first = (card.theta_l, card.theta_r, card.card_time, card.raw_l)
            time.sleep(0.001)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
        card.cleanup()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert first is not None, "no frame crossed the process boundary"
    assert card.samples >= 200
    assert card.lost + card.samples <= summary["cycles"] + 1
    assert card.duplicates == 0 and card.unpaired <= 2
    # Counts were computed from time on the other side: theta = speed * card time.
    assert card.theta_l - first[0] == pytest.approx(speed_l * (card.card_time - first[2]),
                                                    abs=3 * Q)
    assert card.theta_r - first[1] == pytest.approx(speed_r * (card.card_time - first[2]),
                                                    abs=3 * Q)
    assert first[3] < 0 < card.raw_l  # the left counter wrapped through 2**32 on the way
    assert card.yaw_rate == pytest.approx(0.25, abs=1e-6)


def test_take_sample_gives_the_card_clock_step_since_the_sample_the_loop_took(card, emu):
    """The speed trackers differentiate by the card's own clock: a tick that finds no new
    sample gets 0 (hold), a tick that finds two gets both cycles' step, whatever the
    tick's own time; reads within one tick (the lockstep barrier) do not split it."""
    assert math.isnan(card.take_sample())  # nothing yet
    emu.publish(1.0, 0.0, 0.0)
    card.read(5.0)
    assert math.isnan(card.take_sample())  # a first sample has no step
    assert card.take_sample() == 0.0
    emu.publish(1.002, Q, Q)
    card.read(5.0021)
    card.read(5.0022)  # another read in the same tick brings nothing: the step stays
    assert card.take_sample() == pytest.approx(0.002, abs=1e-9)
    card.read(5.004)  # the frame comes just after this tick
    assert card.take_sample() == 0.0
    emu.publish(1.004, 2 * Q, 2 * Q)
    emu.publish(1.0061, 3 * Q, 3 * Q)
    card.read(5.006)  # two cycles in one tick
    assert card.take_sample() == pytest.approx(0.0041, abs=1e-9)
    assert card.theta_l == theta_of(3)
    emu.publish(1.0081, 4 * Q, 4 * Q)
    card.read(5.008)
    assert card.take_sample() == 0.002  # the integer-us step: exactly the nominal period
