"""The encoder card refuses implausible frames on any bus (issue 11, finding 2).

Forged COUNTS+STATUS pairs carry a valid CRC (anyone can compute it): the card's
plausibility rules, not the CRC, keep them from moving the pose.
"""

from __future__ import annotations

import math
import uuid

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tmrctl.firmware.devices.base import Health
from tmrctl.firmware.devices.encoder.can_card import (
    BAD_REASONS,
    BUDGET_S,
    COUNTS_FRAME,
    STATUS_FRAME,
    EncoderCard,
    crc8_j1850,
)
from tmrctl.firmware.devices.encoder.frames import BAD_FRAME
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator

CPR = 8192
VMAX = 25.0  # rad/s, robot.wheel_speed_max
MARGIN = 2.0
COUNTS_PER_S = VMAX * MARGIN * CPR / math.tau


def theta_of(k: int) -> float:
    return math.tau * k / CPR


def pair(ts_us: int, seq: int, left: int, right: int, status: int = 0) -> list[tuple[int, bytes]]:
    """A COUNTS+STATUS cycle as a forger would build it: valid CRC."""
    counts = COUNTS_FRAME.pack(left, right)
    return [(0x181, counts),
            (0x182, STATUS_FRAME.pack(ts_us & 0xFFFFFFFF, seq & 0xFF, status,
                                      crc8_j1850(counts), 30))]


@pytest.fixture
def rig():
    channel = f"plaus-{uuid.uuid4().hex[:12]}"
    card = EncoderCard(interface="virtual", channel=channel, max_wheel_speed=VMAX,
                       speed_margin=MARGIN)
    card.configure()
    card.activate()
    emu = EncoderCardEmulator(interface="virtual", channel=channel)
    forger = can.Bus(interface="virtual", channel=channel)
    yield card, emu, forger
    forger.shutdown()
    emu.close()
    card.cleanup()


def forge(bus: can.BusABC, frames: list[tuple[int, bytes]]) -> None:
    for fid, data in frames:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def drive(card, emu, t0: float, n: int, speed_counts_per_s: float = 1000.0) -> float:
    t = t0
    for _ in range(n):
        t += 0.002
        k = round(speed_counts_per_s * t)
        emu.publish(t, theta_of(k), theta_of(k))
        card.read(t)
    return t


def test_count_step_beyond_the_physical_limit_is_refused(rig):
    card, emu, forger = rig
    t = drive(card, emu, 0.0, 10)
    before = (card.count_l, card.count_r, card.card_time_us, card.samples)
    # next cycle's clock, counts 56 km of track further on
    forge(forger, pair(round((t + 0.002) * 1e6), emu.seq, 10**9, 10**9))
    card.read(t + 0.002)
    assert (card.count_l, card.count_r, card.card_time_us, card.samples) == before
    assert card.bad_by_reason["speed"] == 1 and card.bad_frames == 1
    # a step just inside the limit is taken (the rule is not "refuse everything")
    step = int(COUNTS_PER_S * 0.004) - 1
    forge(forger, pair(round((t + 0.004) * 1e6), emu.seq + 1, card.raw_l + step,
                       card.raw_r - step))
    card.read(t + 0.004)
    assert card.count_l == before[0] + step and card.count_r == before[1] - step


def test_forged_timestamp_cannot_buy_time_for_a_jump(rig):
    card, emu, forger = rig
    t = drive(card, emu, 0.0, 10)
    # 1000 s later on the card's clock makes 10^7 counts "plausible" over the card's
    # step; but only 2 ms passed here
    forge(forger, pair(round((t + 1000.0) * 1e6), emu.seq, 10**7, 10**7))
    card.read(t + 0.002)
    assert card.bad_by_reason["speed"] == 1 and abs(card.count_l) < 10**4


def test_timestamp_going_backwards_is_refused_but_a_card_reset_is_not(rig):
    card, emu, forger = rig
    t = drive(card, emu, 0.0, 10)
    forge(forger, pair(round((t - 0.5) * 1e6), emu.seq, card.raw_l, card.raw_r))
    card.read(t + 0.001)
    assert card.bad_by_reason["time_backwards"] == 1 and card.card_resets == 0
    emu.reset_card()  # the real restart: clock back to 0, with the CardReset edge
    drive(card, emu, t, 5)
    assert card.card_resets == 1 and card.bad_by_reason["time_backwards"] == 1


def test_malformed_payloads_are_bad_frames_by_reason(rig):
    card, emu, forger = rig
    forge(forger, [(0x181, bytes(7)), (0x182, bytes(3)), (0x183, b"")])
    card._on_frame(BAD_FRAME, b"\xc1junk", 0.0)
    card.read(0.0)
    assert card.bad_by_reason["malformed"] == 4 and card.bad_frames == 4


def test_a_burst_of_bad_frames_degrades_then_recovers(rig):
    card, emu, forger = rig
    t = drive(card, emu, 0.0, 10)
    assert card.health is Health.OK
    forge(forger, [(0x181, bytes(3))] * card.bad_burst)
    t = drive(card, emu, t, 1)
    assert card.health is Health.DEGRADED and card.bad_bursts == 1
    assert card.fresh(t)  # valid data still flows: DEGRADED, not stale
    t = drive(card, emu, t, int(card.bad_window_s / 0.002) + 2)
    assert card.health is Health.OK


def test_forged_stream_at_full_rate_cannot_move_the_pose_by_kilometres(rig):
    """The attack of the finding: forged cycles beside the real ones for 3 s."""
    card, emu, forger = rig
    t, truth = 0.0, 0
    for i in range(1500):
        t += 0.002
        truth = round(1000.0 * t)
        emu.publish(t, theta_of(truth), theta_of(truth))
        forge(forger, pair(round(t * 1e6) + 1000 * i, emu.seq + 7, 10**6 * i, -(10**6) * i))
        card.read(t)
    bound = COUNTS_PER_S * t + 2 * 1500  # no faster than the limit, over the whole run
    assert abs(card.count_l - truth) <= bound and abs(card.count_r - truth) <= bound
    radius = 0.1  # m; any sprocket of this robot: the error stays in metres, not km
    assert abs(card.count_l - truth) / CPR * math.tau * radius < 200.0
    assert card.bad_frames > 1000


def test_after_lost_after_s_of_refusals_the_card_resyncs_without_motion(rig):
    card, emu, forger = rig
    t = drive(card, emu, 0.0, 10)
    count = card.count_l
    # a card that restarted with its counters elsewhere and no reset flag seen
    emu.offset_l = emu.offset_r = 5 * 10**8
    emu.time_offset_us = -(10**8)
    t = drive(card, emu, t, int(card.lost_after_s / 0.002) + 5)
    assert card.resyncs == 1
    assert abs(card.count_l - count) < 2000  # the re-anchoring added no jump
    t = drive(card, emu, t, int(card.bad_window_s / 0.002) + 2)  # past the burst's window
    assert card.health is Health.OK and card.resyncs == 1


# ------------------------------------------------------------------ properties
_frames = st.lists(
    st.one_of(
        st.tuples(st.sampled_from([0x181, 0x182, 0x183, 0x7FF, BAD_FRAME]),
                  st.binary(max_size=9)),
        st.builds(lambda ts, seq, l, r, f: pair(ts, seq, l, r, f),
                  st.integers(0, 2**32 - 1), st.integers(0, 255),
                  st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1),
                  st.sampled_from([0, 0x40, 0x01])),
    ),
    max_size=25,
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_frames, st.lists(st.floats(0.0, 0.05), min_size=1, max_size=40))
def test_property_no_frame_sequence_breaks_the_rules(frames, gaps):
    card = EncoderCard(interface="virtual", channel="unused", max_wheel_speed=VMAX,
                       speed_margin=MARGIN)
    now = 1.0
    prev = None
    for i, item in enumerate(frames):
        now += gaps[i % len(gaps)]
        for fid, data in (item if isinstance(item, list) else [item]):
            card._on_frame(fid, data, now)  # never raises, whatever the bytes
        state = (card.samples, card.count_l, card.count_r, card.card_time_us, now,
                 card.resyncs + card.card_resets)
        if prev is not None and prev[0] >= 1 and state[0] > prev[0] and state[5] == prev[5]:
            # an accepted step: within the speed limit over the card-clock step and over
            # host time (plus the budget), and the card clock never goes back
            dt_us = state[3] - prev[3]
            assert dt_us >= 0
            k = state[0] - prev[0]
            lim = COUNTS_PER_S * 1e-6 * dt_us + 2 * k
            host = COUNTS_PER_S * ((state[4] - prev[4]) + BUDGET_S) + 2 * k
            for j in (1, 2):
                assert abs(state[j] - prev[j]) <= min(lim, host)
        if prev is None or state[0] > prev[0] or state[5] != prev[5]:
            prev = state
    assert card.bad_frames == sum(card.bad_by_reason.values())
    assert set(card.bad_by_reason) == set(BAD_REASONS)


_values = st.one_of(st.none(), st.booleans(), st.integers(-(2**40), 2**40),
                    st.floats(allow_nan=True), st.binary(max_size=80),
                    st.text(max_size=10), st.lists(st.integers(-5, 300), max_size=70))
_fields = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "data",
           "is_fd", "timestamp", "dlc")


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(_fields), _values, max_size=8) | _values)
def test_property_datagram_decoder_never_takes_nonsense_as_a_frame(obj):
    import socket

    import msgpack

    from tmrctl.firmware.devices.encoder.frames import UdpMulticastFrameReader

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    reader = UdpMulticastFrameReader(b)
    try:
        a.send(msgpack.packb(obj, use_bin_type=True))
        got = reader.recv()
        if got is None:  # only an FD frame is skipped, as python-can does
            assert isinstance(obj, dict) and obj.get("is_fd")
            return
        fid, data = got
        assert type(data) is bytes
        if fid != BAD_FRAME:
            raw = obj["data"]
            assert isinstance(raw, (bytes, list)) and len(data) <= 64
            assert data == bytes(raw)  # an int N is never N zero bytes
    finally:
        reader.close()
        a.close()


def test_integer_data_is_a_bad_frame_not_n_zero_bytes():
    import socket

    import msgpack

    from tmrctl.firmware.devices.encoder.frames import UdpMulticastFrameReader

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    reader = UdpMulticastFrameReader(b)
    try:
        d = {"arbitration_id": 0x181, "is_extended_id": False, "is_remote_frame": False,
             "is_error_frame": False, "is_fd": False}
        a.send(msgpack.packb(d | {"data": 8}))
        a.send(msgpack.packb(d | {"data": b"\x01" * 8}))
        assert reader.recv()[0] == BAD_FRAME
        assert reader.recv() == (0x181, b"\x01" * 8)
    finally:
        reader.close()
        a.close()


def test_a_datagram_flood_neither_starves_the_reader_nor_makes_data_stale():
    """Junk on the (loopback) group beside the card: each tick reads at most its budget
    of frames, the card's newest cycle is taken in the tick it came, and the data stays
    fresh (the supervisor's SAFE_STOP is on stale data)."""
    import socket

    from tmrctl.firmware.devices.encoder.frames import open_bus

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    group = "239.74.163.23"
    card = EncoderCard(interface="udp_multicast", channel=group, bus_kwargs={"port": port},
                       max_wheel_speed=VMAX)
    card.configure()
    card.activate()
    emu = EncoderCardEmulator(interface="udp_multicast", channel=group,
                              bus_kwargs={"port": port})
    junk_bus = open_bus("udp_multicast", group, {"port": port})
    junk = junk_bus._multicast  # python-can's raw datagram sender
    try:
        t, fresh = 10.0, 0
        for i in range(300):
            t += 0.002
            for _ in range(20):
                junk.send(b"\xc1flood")
            emu.publish(t, theta_of(i), theta_of(i))
            before = card.frames + card.bad_frames + card.foreign_frames
            deadline = card.samples + 1
            for _ in range(20):  # the datagrams are in flight on lo for a few us
                card.read(t)
                if card.samples >= deadline:
                    break
            assert card.frames + card.bad_frames + card.foreign_frames - before \
                <= 20 * card.max_frames_per_read
            fresh += card.fresh(t) and card.count_l == i
        assert fresh >= 290 and card.bad_by_reason["malformed"] >= 5000
        # a flood larger than the budget: each read stops at the budget
        for _ in range(3 * card.max_frames_per_read):
            junk.send(b"\xc1flood")
        import time
        time.sleep(0.05)
        before = card.bad_frames
        card.read(t)
        assert card.bad_frames - before == card.max_frames_per_read and card.drain_limited
    finally:
        junk_bus.shutdown()
        emu.close()
        card.cleanup()


def test_frames_queued_while_the_loop_stalled_are_taken(rig):
    """Cycles that queued while the loop did not run (start-up, a stall) arrive in one
    read at full speed: within the host-time budget, they are all taken."""
    card, emu, forger = rig
    speed = 0.9 * VMAX * CPR / math.tau  # counts/s, near the physical limit
    for i in range(250):  # 0.5 s of cycles, all read at one host time
        emu.publish(i * 0.002, theta_of(round(speed * i * 0.002)), 0.0)
    for _ in range(12):
        card.read(0.5)
    assert card.samples == 250 and card.bad_frames == 0
    # the budget is spent: a forged step at once beyond it is refused
    forge(forger, pair(round(0.5 * 1e6) + 50_000, emu.seq, card.raw_l + 40_000, 0))
    card.read(0.5)
    assert card.bad_by_reason["speed"] == 1


def test_a_burst_of_implausible_frames_stops_the_robot_like_stale_data():
    """Forged count jumps while driving: each refused, the burst distrusts the card, and
    the supervisor stops the robot (SAFE_STOP naming the burst), as for stale data."""
    from tmrctl.hil.fakeclock import FakeClockService
    from tmrctl.hil.peers.plc.s7 import S7Peer

    peer = S7Peer().start()
    m = FakeClockService(peer.port)
    try:
        m.bring_up_running()
        k = m.emu.counts_per_rev
        ticks = 0
        while ticks < 12:
            ticks += 1
            # a forger's sample (a sprocket turn ahead: far beyond the robot's speed) just
            # before each genuine one, so the genuine data never goes stale
            now = m.t0 + m.k * m.period
            m.emu.offset_l += k
            m.emu.publish(now - m.t0 - 1e-4, m.plant.theta_l, m.plant.theta_r, None)
            m.emu.offset_l -= k
            cmd = m.tick()
            if m.state() != "RUNNING":
                break
        assert m.state() == "SAFE_STOP", m.svc.sup.status()
        assert "burst of implausible frames" in m.svc.sup.status()["reason"]
        assert cmd.torque_l == 0.0 and cmd.torque_r == 0.0
        assert m.svc.enc.bad_by_reason["speed"] >= 8 and ticks < 12
    finally:
        m.close()
        peer.stop()
