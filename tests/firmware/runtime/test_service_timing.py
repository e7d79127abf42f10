"""Loop-service timing against real peers.

- A short real-time run of ``tmrctl run`` (S7 peer in its own process, CAN card on
  udp_multicast, GNSS on a pty) must stay within a deadline-miss budget. Generous for a
  noisy shared VM; no maximum is asserted (the VM stalls about 1 % of 1 ms ticks).
- Exact reaction times with :class:`Service` built in-process from real adapters (S7
  client against a real S7 server, the CAN card reader on a virtual bus fed by the card
  emulator) and ``Service.tick`` driven by a fake clock ``now = t0 + k * period``:
  stale encoders and a lost PLC link must lead to a zero torque command within a few
  ticks.
"""

from __future__ import annotations

import math
import time

import pytest

from tests.rigs.service_rig import Rig
from tmrctl.hil.fakeclock import FakeClockService
from tmrctl.hil.peers.plc.s7 import PeerProcess, S7Peer

# ----------------------------------------------------------------- real-time budget


def test_real_time_run_stays_within_the_deadline_miss_budget(tmp_path):
    rig = Rig(tmp_path, plc_process=True)
    try:
        rig.start_service()
        rig.wait_state("DISARMED", timeout=15)
        assert rig.request("arm")["ok"]
        rig.wait_state("ARMED")
        # the share of missed deadlines in a 5 s window while armed. The VM stalls about
        # 1 % of 1 ms ticks on its own, and now and then for seconds or minutes together
        # (a CI run saw 35 % in one window): a window disturbed like that is measured
        # again, up to three windows, and the last must meet the budget (a loop that is
        # late all along fails every one)
        shares = []
        for _ in range(3):
            before = rig.request("status")["status"]["timing"]
            time.sleep(5.0)
            tm = rig.request("status")["status"]["timing"]
            ticks = tm["ticks"] - before["ticks"]
            skipped = tm["skipped"] - before["skipped"]
            missed = tm["overruns"] - before["overruns"] + skipped
            shares.append(missed / (ticks + skipped))
            if shares[-1] < 0.10:
                break
        assert ticks >= 0.8 * 5.0 * 500, tm  # the loop ran at its rate
        assert shares[-1] < 0.10, (shares, tm)  # deadline-miss budget
        assert tm["lateness_p50_us"] < 1000.0, tm  # median wake-up within half a period
        rc, _, err = rig.stop_service()
        assert rc == 0, err
    finally:
        rig.close()


# ------------------------------------------------------------ exact, fake clock


@pytest.fixture
def s7_peer():
    peer = S7Peer().start()
    yield peer
    peer.stop()


@pytest.mark.parametrize("stale_ticks", [1, 3])
def test_stale_encoders_zero_the_torque_within_the_stale_ticks(s7_peer, stale_ticks):
    m = FakeClockService(s7_peer.port, encoder_stale_ticks=stale_ticks)
    try:
        m.bring_up_running()
        last_fresh = m.k - 1  # the previous tick got the last frame
        m.frames_on = False
        zero_at = None
        for _ in range(50):
            k = m.k
            cmd = m.tick()
            if cmd.torque_l == 0.0 and cmd.torque_r == 0.0:
                zero_at = k
                break
        assert zero_at is not None, "torque never went to zero"
        n = zero_at - last_fresh
        # data that missed stale_ticks ticks is still accepted; a stop within 3 more
        assert stale_ticks <= n <= stale_ticks + 3, n
        assert not cmd.enable
        st = m.svc.sup.status()
        assert m.state() == "SAFE_STOP" and "encoder" in st["reason"], st
    finally:
        m.close()


@pytest.mark.parametrize("loss", ["killed", "hung"])
def test_plc_link_loss_zeroes_the_torque_within_3_ticks(loss):
    peer = PeerProcess()
    m = None
    try:
        m = FakeClockService(peer.port)
        m.bring_up_running()
        if loss == "killed":
            peer.kill()
        else:
            peer.pause()  # connection kept, no answers: I/O timeout
        cmds = []
        for _ in range(3):
            cmd = m.tick()
            cmds.append((cmd.torque_l, cmd.torque_r))
        assert (0.0, 0.0) in cmds, cmds
        assert not m.svc.plc.link_up
        # the supervisor goes to FAULT once no exchange worked for plc.link_grace
        grace_ticks = math.ceil(m.svc.link_grace / m.period) + 3
        for _ in range(grace_ticks):
            cmd = m.tick()
            assert cmd.torque_l == 0.0 and cmd.torque_r == 0.0
        assert m.state() == "FAULT", m.svc.sup.status()
    finally:
        if m is not None:
            m.close()
        peer.kill()


def test_a_ticks_wire_time_is_its_plc_round_trips_and_a_timeout_counts_as_wire():
    peer = PeerProcess()
    m = None
    try:
        m = FakeClockService(peer.port)
        m.bring_up_running(50)
        svc, plc = m.svc, m.svc.plc
        for _ in range(20):
            m.tick()
            r, u, w, wire = svc._last_costs
            assert wire == pytest.approx(plc.rtt_write_s + plc.rtt_read_s, abs=1e-9)
            assert 0.0 < wire < r + u + w
        peer.pause()  # no answers: the read waits its I/O timeout on the wire
        m.tick()
        r, u, w, wire = svc._last_costs
        assert not plc.link_up
        assert wire >= 0.9 * plc.timeout_s and wire < r + u + w
    finally:
        if m is not None:
            m.close()
        peer.kill()


def _stall(m: FakeClockService, stall_ticks: int, backlog_late: bool) -> None:
    """The loop is away for ``stall_ticks`` periods while the card keeps sampling; its
    frames are in the socket when the loop looks again, or (``backlog_late``, a VM stall
    that held the card's sender too) arrive one tick after the loop is back."""
    p = m.period
    backlog = []
    for _ in range(stall_ticks):
        m.k += 1
        backlog.append((m.k * p, m.plant.theta_l, m.plant.theta_r))
        m.plant.step(p, m.svc.plc.command.torque_l, m.svc.plc.command.torque_r)
    if not backlog_late:
        for t, a, b in backlog:
            m.emu.publish(t, a, b, None)
        backlog = []
    m.frames_on = not backlog_late
    m.tick()  # the first tick after the stall
    for t, a, b in backlog:
        m.emu.publish(t, a, b, None)
    m.frames_on = True


@pytest.mark.parametrize("backlog_late", [False, True])
def test_a_loop_stall_is_reported_as_a_loop_stall_not_as_stale_encoders(s7_peer, backlog_late):
    """The loop held for 15 ms (plus the tick it was due) while the card keeps sending:
    the encoders are judged by what arrived when the loop looked, the stall is a timing
    event of its own, and (shorter than safety.loop_stall_limit) the run goes on."""
    m = FakeClockService(s7_peer.port)  # encoder_stale_ticks 3: 7 ms
    try:
        m.bring_up_running()
        m.svc.sup.drain_events()
        n = round(0.015 / m.period)
        _stall(m, n, backlog_late)
        for _ in range(20):
            m.tick()
        assert m.state() == "RUNNING", m.svc.sup.status()
        assert m.svc.loop_stalls == 1
        assert m.svc.loop_stall_max_s == pytest.approx((n + 1) * m.period, abs=1e-6)
    finally:
        m.close()


def test_a_loop_stall_beyond_the_limit_cuts_the_torque_as_a_loop_stall(s7_peer):
    m = FakeClockService(s7_peer.port, loop_stall_limit=0.02)
    try:
        m.bring_up_running()
        _stall(m, round(0.03 / m.period) - 1, backlog_late=False)
        cmd = m.svc.plc.command
        assert m.state() == "SAFE_STOP" and cmd.torque_l == 0.0 and cmd.torque_r == 0.0
        reason = m.svc.sup.status()["reason"]
        assert reason.startswith("loop stall: tick 30.0 ms") and "encoder" not in reason
    finally:
        m.close()
