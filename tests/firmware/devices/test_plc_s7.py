"""S7Plc against a real snap7 server running the PLC program (S7Peer)."""

import math
import os
import socket
import statistics
import subprocess
import sys
import time

import pytest

from tests.rigs.plc_rig import PERIOD, arm, reset, speed_drive, tick, tick_until
from tmrctl.firmware.devices.base import DeviceError, Health, create
from tmrctl.firmware.devices.plc.blocks import STATUS_SIZE, PlcFault
from tmrctl.firmware.devices.plc.s7 import S7Plc
from tmrctl.hil.peers.plc.program import PlcProgram
from tmrctl.hil.peers.plc.s7 import PeerProcess, S7Peer


@pytest.fixture
def peer():
    prog = PlcProgram(watchdog_s=0.05, torque_limit_nm=10.0)
    prog.dc_bus_v = 48.0
    with S7Peer(prog, drive=speed_drive) as p:
        yield p


@pytest.fixture(params=[False, True], ids=["two-jobs", "pipelined"])
def plc(peer, request):
    a = S7Plc("127.0.0.1", port=peer.port, pipeline=request.param)
    a.configure()
    a.activate()
    yield a
    a.cleanup()


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# ------------------------------------------------------------------ config


def test_registry_and_bad_config():
    a = create("plc", "s7", host="127.0.0.1", port=1102)
    assert isinstance(a, S7Plc) and a.health == Health.LOST
    for kw, word in [({"port": 0}, "port"), ({"host": ""}, "host"),
                     ({"timeout_s": -1}, "timeout_s"), ({"timeout_s": math.nan}, "timeout_s"),
                     ({"rack": 9}, "rack"), ({"db_status": 100}, "DB100"),
                     ({"backoff_initial_s": 3.0}, "backoff"), ({"max_seq_lag": -1}, "lag")]:
        args = {"host": "127.0.0.1", "port": 1102} | kw
        with pytest.raises(DeviceError, match=word):
            S7Plc(**args)


def test_no_peer_never_blocks_and_never_raises():
    a = S7Plc("127.0.0.1", port=free_port())
    a.configure()
    a.activate()
    durations = []
    try:
        tick(a, 150, durations)
        assert a.health == Health.LOST and not a.link_up
        assert a.connect_failures >= 2  # backoff: 0.05, 0.1 ...
        assert a.connect_failures <= 8
        assert statistics.median(durations) < 0.0002
        assert "connect" in a.last_error
    finally:
        a.cleanup()


def test_wrong_db_number_never_links_and_says_why(peer):
    a = S7Plc("127.0.0.1", port=peer.port, db_command=200)
    a.configure()
    a.activate()
    try:
        tick(a, 100)
        assert not a.link_up and a.health == Health.LOST and a.connects == 0
        assert a.connect_failures >= 1 and "connect s7://" in a.last_error
    finally:
        a.cleanup()


# ------------------------------------------------------------------ exchange


def test_torques_arrive_status_reads_back_and_p50(plc, peer):
    arm(plc, torque_l=4.0, torque_r=-3.5)
    rtts = []
    for _ in range(300):
        tick(plc)
        rtts.append(plc.rtt_s)
    # a VM stall > watchdog_s may legitimately trip the PLC under heavy load: re-arm
    arm(plc, torque_l=4.0, torque_r=-3.5)
    tick(plc, 10)
    assert tick_until(plc, lambda: plc.health == Health.OK, 1.0)
    prog = peer.program
    assert prog.torque_out_l == 4.0 and prog.torque_out_r == -3.5
    assert not prog.brake_engaged and prog.drive_enable
    st = plc.status
    assert st.enabled and st.drive_ready and not st.brake_engaged and not st.fault
    assert st.fault_code == PlcFault.NONE
    assert (st.torque_l, st.torque_r) == (4.0, -3.5)
    assert (st.speed_l, st.speed_r) == (2.0, -1.75)
    assert st.dc_bus_v == 48.0
    assert plc.health == Health.OK and plc.plc_alive
    assert plc.seq_lag <= plc.max_seq_lag
    # a 4 ms timeout can fire on a loaded VM: allow a rare drop, nothing more
    assert plc.errors <= 0.05 * plc.writes and plc.reconnects <= plc.errors
    assert plc.writes >= 250 and plc.reads >= 250
    end = time.monotonic() + 0.1
    while prog.command.seq != plc.command.seq and time.monotonic() < end:
        time.sleep(0.001)
    assert prog.command.seq == plc.command.seq  # the last write reaches the program
    assert plc.status_age(time.monotonic()) < 0.05
    p50 = statistics.median(rtts)
    print(f"\nS7 write+read exchange p50 {p50 * 1e6:.0f} us, "
          f"p90 {statistics.quantiles(rtts, n=10)[-1] * 1e6:.0f} us")
    assert p50 < plc.timeout_s


def test_clamp_and_out_of_range_values(plc, peer):
    arm(plc, torque_l=25.0, torque_r=1e39)  # 1e39 is not a REAL: sent as +inf
    tick(plc, 10)
    assert peer.program.torque_out_l == 10.0 and peer.program.torque_out_r == 10.0
    assert plc.status.torque_limited
    plc.command.torque_l = "bad"
    n = plc.command_errors
    tick(plc, 3)  # never raises
    assert plc.command_errors > n


def test_watchdog_trips_in_peer_when_writes_stop(plc, peer):
    wd = peer.program.watchdog_s
    arm(plc, torque_l=2.0)
    elapsed = []
    for _ in range(10):
        if len(elapsed) >= 5:
            break
        tick(plc, 20)
        assert tick_until(plc, lambda: peer.program.torque_out_l == 2.0, 1.0)
        n = plc.writes
        plc.write(time.monotonic())
        t_last = time.monotonic()
        valid = plc.writes == n + 1  # a loaded VM may time out this very write
        # keep reading only, as a loop whose write path died would
        end = t_last + 3 * wd
        while time.monotonic() < end:
            plc.read(time.monotonic())
            time.sleep(PERIOD)
        assert peer.program.torque_out_l == 0.0 and peer.program.brake_engaged
        if valid:
            elapsed.append(peer.program.trip_t - t_last)
        assert plc.status.watchdog_tripped and plc.status.fault_code == PlcFault.WATCHDOG
        assert not plc.status.enabled and plc.status.brake_engaged
        # recover: moving counter + reset edge
        reset(plc)
        assert tick_until(plc, lambda: plc.status.enabled, 1.0)
    print(f"\nS7 watchdog: last write -> zero torque {[round(e * 1e3, 1) for e in elapsed]} ms "
          f"(watchdog {wd * 1e3:.0f} ms)")
    assert len(elapsed) >= 3
    assert min(elapsed) >= wd - 0.003
    assert statistics.median(elapsed) <= wd + 2 * 0.001 + 0.005


def test_estop_seen_by_adapter(plc, peer):
    arm(plc, torque_l=3.0)
    peer.estop = True
    assert tick_until(plc, lambda: plc.status.estop_active, 1.0)
    tick(plc, 3)
    st = plc.status
    assert not st.enabled and st.brake_engaged and st.fault and st.fault_code == PlcFault.ESTOP
    assert peer.program.torque_out_l == 0.0
    peer.estop = False
    tick(plc, 10)
    assert plc.status.fault_code == PlcFault.ESTOP and not plc.status.estop_active
    reset(plc)
    assert tick_until(plc, lambda: plc.status.enabled, 1.0)
    assert peer.program.torque_out_l == 3.0


def test_stale_plc_life_counter_degrades(plc, peer):
    arm(plc)
    assert tick_until(plc, lambda: plc.health == Health.OK, 1.0)
    peer.frozen = True
    assert tick_until(plc, lambda: plc.health == Health.DEGRADED, 1.0)
    assert plc.seq_lag > plc.max_seq_lag  # the seq echo stops first (10 writes)
    # then the life counter (link up, data stale: DEGRADED, not LOST)
    assert tick_until(plc, lambda: not plc.plc_alive and plc.health == Health.DEGRADED, 1.0)
    peer.frozen = False
    assert tick_until(plc, lambda: plc.health == Health.OK, 1.0)


def test_slow_peer_times_out_within_timeout_and_recovers(plc, peer):
    arm(plc)
    peer.slow_s = 0.03
    durations = []
    healths = []
    for _ in range(100):
        tick(plc, 1, durations)
        healths.append(plc.health)
    assert plc.errors >= 1 and Health.LOST in healths
    assert "Timeout" in plc.last_error or "timeout" in plc.last_error
    # every call returns in about the timeout or at once (no link)
    assert statistics.median(durations) < 2 * plc.timeout_s
    over = sum(d > 0.02 for d in durations) / len(durations)
    assert over < 0.05
    peer.slow_s = 0.0
    assert tick_until(plc, lambda: plc.health == Health.OK, 4.0), plc.last_error
    assert plc.reconnects >= 1


def test_deactivate_leaves_plc_safe(plc, peer):
    arm(plc, torque_l=3.0)
    tick(plc, 5)
    plc.deactivate()
    end = time.monotonic() + 0.2
    while peer.program.command.enable and time.monotonic() < end:
        time.sleep(0.001)
    assert not peer.program.command.enable  # only the safe command clears it
    time.sleep(0.005)
    assert peer.program.torque_out_l == 0.0 and peer.program.brake_engaged
    assert not plc.link_up and plc.health == Health.LOST


# ------------------------------------------------------------------ PLC restart


def test_plc_process_killed_then_restarted_on_same_port():
    peer = PeerProcess("s7")
    port = peer.port
    a = S7Plc("127.0.0.1", port=port)
    a.configure()
    a.activate()
    try:
        arm(a, torque_l=1.0)
        tick(a, 50)
        assert a.health == Health.OK
        peer.kill()
        tick(a)  # the next tick sees it
        assert a.health == Health.LOST and not a.link_up and a.errors >= 1
        durations = []
        tick(a, 150, durations)
        assert a.health == Health.LOST
        assert statistics.median(durations) < 0.001
        assert sum(d > 0.02 for d in durations) / len(durations) < 0.05
        peer = PeerProcess("s7", port)
        assert peer.port == port
        t0 = time.monotonic()
        assert tick_until(a, lambda: a.link_up and a.reads > 0, 5.0), a.last_error
        print(f"\nS7 reconnect {time.monotonic() - t0:.2f} s after the restart")
        assert a.reconnects >= 1
        # the restarted PLC is in its power-up state: watchdog tripped until a reset
        tick(a, 5)
        assert a.status.watchdog_tripped
        arm(a, torque_l=1.0)
        assert tick_until(a, lambda: a.health == Health.OK, 1.0)
    finally:
        a.cleanup()
        peer.kill()


# ------------------------------------------------------------------ the per-tick jobs


@pytest.fixture
def jobs(peer):
    import snap7

    from tmrctl.firmware.devices.plc.s7 import S7Jobs

    peer.frozen = True  # no scans: the STATUS block holds still while we compare
    c = snap7.Client()
    c.connect("127.0.0.1", 0, 1, peer.port)
    c.connection.socket.settimeout(0.5)
    yield lambda db_c=100, db_s=101: S7Jobs(c, db_c, db_s), c
    c.disconnect()


def test_jobs_move_the_same_bytes_as_snap7(jobs, peer):
    make, client = jobs
    j = make()
    data = bytearray(range(16))
    j.write_command(data)
    assert client.db_read(100, 0, 16) == data
    st = bytes(j.read_status())
    assert st == bytes(client.db_read(101, 0, STATUS_SIZE)) and len(st) == STATUS_SIZE
    r0 = j.ref
    j.write_command(data)
    j.read_status()
    assert j.ref == (r0 + 2) & 0xFFFF


def test_jobs_missing_db_is_an_item_error(jobs):
    make, _ = jobs
    with pytest.raises(DeviceError, match="S7 (item )?error"):
        make(db_s=77).read_status()


@pytest.mark.parametrize("reply, match", [
    (b"", "closed"),
    (b"HTTP/1.1 400 Bad\r\n\r\n", "TPKT"),
    (b"\x03\x00\x00\x05\x00", "bytes"),
    ("ref", "PDU"),
    ("class", "error class"),
    ("rc", "item error 0x05"),
])
def test_jobs_refuse_a_bad_reply(jobs, reply, match):
    """Replies that are not the answer to this job raise (the adapter drops the link)."""
    make, _ = jobs
    j = make()
    ours, theirs = socket.socketpair()
    ours.settimeout(0.5)
    j.sock = ours
    ref = (j.ref + 1) & 0xFFFF
    good = bytearray.fromhex("0300001602f0803203000000000002000100000501ff")
    good[11:13] = ref.to_bytes(2, "big")
    if reply == "ref":
        reply = bytes(good[:11]) + ((ref + 5) & 0xFFFF).to_bytes(2, "big") + bytes(good[13:])
    elif reply == "class":
        reply = bytes(good[:17]) + b"\x81\x04" + bytes(good[19:])
    elif reply == "rc":
        reply = bytes(good[:-1]) + b"\x05"
    theirs.sendall(reply)
    if not reply:
        theirs.shutdown(socket.SHUT_WR)  # the PLC closes its side
    try:
        with pytest.raises((DeviceError, ConnectionError), match=match):
            j.write_command(bytes(16))
        assert len(theirs.recv(100)) == 51  # the request went out whole
    finally:
        ours.close()
        theirs.close()


def test_jobs_time_out(jobs):
    make, _ = jobs
    j = make()
    ours, theirs = socket.socketpair()
    ours.settimeout(0.01)
    j.sock = ours
    t0 = time.perf_counter()
    with pytest.raises(TimeoutError):
        j.read_status()
    assert time.perf_counter() - t0 < 0.2
    ours.close()
    theirs.close()


def test_pipelined_write_carries_the_status(peer):
    """pipeline=True: write() sends both jobs at once; the next read() asks nothing."""
    a = S7Plc("127.0.0.1", port=peer.port, pipeline=True)
    a.configure()
    a.activate()
    try:
        assert tick_until(a, lambda: a.link_up and a.reads > 3), a.last_error
        peer.program.dc_bus_v = 47.5
        time.sleep(0.01)  # a scan publishes it
        n = peer.requests
        a.write(time.monotonic())
        assert peer.requests == n + 2  # COMMAND write + STATUS read
        a.read(time.monotonic())
        assert peer.requests == n + 2 and a.rtt_read_s == 0.0
        assert a.status.dc_bus_v == 47.5 and a.health == Health.OK
        a.read(time.monotonic())  # no write in between: a read job of its own
        assert peer.requests == n + 3
    finally:
        a.cleanup()


def test_jobs_pipelined_exchange_is_one_send(jobs, peer):
    make, client = jobs
    j = make()
    st = bytes(j.exchange(bytes(range(16))))  # against the real server, checked by snap7
    ours, theirs = socket.socketpair()
    ours.settimeout(0.5)
    theirs.settimeout(0.5)
    try:
        assert client.db_read(100, 0, 16) == bytes(range(16))
        assert st == bytes(client.db_read(101, 0, STATUS_SIZE))
        j.sock = ours
        with pytest.raises(TimeoutError):  # nobody answers: both requests went out at once
            j.exchange(bytes(16))
        sent = theirs.recv(200)
        assert len(sent) == 51 + 31 and sent[:1] == sent[51:52] == b"\x03"
    finally:
        ours.close()
        theirs.close()


def _replies_for(j, status: bytes) -> tuple[bytes, bytes]:
    """The PLC's replies to the next exchange (write ack, read ack with ``status``)."""
    rw, rr = (j.ref + 1) & 0xFFFF, (j.ref + 2) & 0xFFFF
    w = bytearray.fromhex("0300001602f0803203000000000002000100000501ff")
    w[11:13] = rw.to_bytes(2, "big")
    body = bytes.fromhex("32030000") + rr.to_bytes(2, "big") + bytes.fromhex(
        "0002") + (4 + len(status)).to_bytes(2, "big") + bytes.fromhex("00000401ff04") + (
        8 * len(status)).to_bytes(2, "big") + status
    r = bytes([3, 0]) + (len(body) + 7).to_bytes(2, "big") + b"\x02\xf0\x80" + body
    return bytes(w), r


@pytest.mark.parametrize("how", ["one segment", "byte by byte"])
def test_jobs_take_replies_however_they_arrive(jobs, how):
    import threading

    make, _ = jobs
    j = make()
    ours, theirs = socket.socketpair()
    ours.settimeout(0.5)
    j.sock = ours
    try:
        for k in range(3):
            status = bytes((k * 7 + i) & 0xFF for i in range(STATUS_SIZE))
            w, r = _replies_for(j, status)
            if how == "one segment":
                theirs.sendall(w + r)
            else:
                def trickle(data: bytes = w + r) -> None:
                    for b in data:
                        theirs.send(bytes([b]))
                        time.sleep(0.0002)
                threading.Thread(target=trickle, daemon=True).start()
            assert bytes(j.exchange(bytes(16))) == status
            assert j._have == 0  # nothing of this exchange left over
            theirs.recv(200)
    finally:
        ours.close()
        theirs.close()


def _may_use_fifo() -> bool:
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return os.geteuid() == 0 or soft >= 10


def test_plc_process_answers_from_fifo_threads_when_asked():
    peer = PeerProcess("s7", rt_priority=10)
    a = S7Plc("127.0.0.1", port=peer.port)
    a.configure()
    a.activate()
    try:
        assert tick_until(a, lambda: a.link_up and a.reads > 0, 5.0), a.last_error
        tids = [int(t) for t in os.listdir(f"/proc/{peer.proc.pid}/task")]
        policies = {os.sched_getscheduler(t) for t in tids}
        if _may_use_fifo():  # the thread that serves our connection runs SCHED_FIFO
            assert os.SCHED_FIFO in policies, policies
        else:  # not allowed here: it still serves, as an ordinary thread
            assert policies == {os.SCHED_OTHER} and a.health != Health.LOST
    finally:
        a.cleanup()
        peer.kill()


def test_the_modbus_peer_refuses_an_rt_priority_it_cannot_apply():
    p = subprocess.run([sys.executable, "-m", "tmrctl.hil.peers.plc.modbus",
                        "--rt-priority", "10"], capture_output=True, text=True, timeout=30)
    assert p.returncode != 0 and "--rt-priority is not supported" in p.stderr
