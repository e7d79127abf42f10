"""ModbusPlc against a real pymodbus server running the PLC program (ModbusPeer)."""

import statistics
import time

import pytest

from tests.rigs.plc_rig import PERIOD, arm, reset, speed_drive, tick, tick_until
from tmrctl.firmware.devices.base import DeviceError, Health, create
from tmrctl.firmware.devices.plc.blocks import PlcFault
from tmrctl.firmware.devices.plc.modbus import ModbusPlc
from tmrctl.hil.peers.plc.modbus import ModbusPeer
from tmrctl.hil.peers.plc.program import PlcProgram
from tmrctl.hil.peers.plc.s7 import PeerProcess


@pytest.fixture
def peer():
    prog = PlcProgram(watchdog_s=0.05, torque_limit_nm=10.0)
    prog.dc_bus_v = 48.0
    with ModbusPeer(prog, drive=speed_drive) as p:
        yield p


@pytest.fixture(params=[False, True], ids=["fc16+fc3", "fc23"])
def plc(request, peer):
    a = ModbusPlc("127.0.0.1", port=peer.port, fc23=request.param)
    a.configure()
    a.activate()
    yield a
    a.cleanup()


def test_registry_and_bad_config():
    a = create("plc", "modbus", host="127.0.0.1", port=1502)
    assert isinstance(a, ModbusPlc) and a.health == Health.LOST
    for kw, word in [({"port": 70000}, "port"), ({"hr_status": 4}, "overlaps"),
                     ({"hr_command": -1}, "hr_command"), ({"device_id": 300}, "device_id"),
                     ({"fc23": "yes"}, "fc23"), ({"timeout_s": 0}, "timeout_s")]:
        with pytest.raises(DeviceError, match=word):
            ModbusPlc(**({"host": "127.0.0.1", "port": 1502} | kw))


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
    assert prog.torque_out_l == 4.0 and prog.torque_out_r == -3.5 and not prog.brake_engaged
    st = plc.status
    assert st.enabled and not st.brake_engaged and st.fault_code == PlcFault.NONE
    assert (st.torque_l, st.torque_r, st.speed_l, st.speed_r) == (4.0, -3.5, 2.0, -1.75)
    assert st.dc_bus_v == 48.0
    assert plc.plc_alive and plc.seq_lag <= plc.max_seq_lag
    assert plc.errors <= 0.05 * plc.writes and plc.writes >= 250
    p50 = statistics.median(rtts)
    mode = "FC23" if plc.fc23 else "FC16+FC3"
    print(f"\nModbus {mode} exchange p50 {p50 * 1e6:.0f} us, "
          f"p90 {statistics.quantiles(rtts, n=10)[-1] * 1e6:.0f} us")
    assert p50 < plc.timeout_s


def test_watchdog_trips_in_peer_when_writes_stop(plc, peer):
    wd = peer.program.watchdog_s
    arm(plc, torque_l=2.0)
    elapsed = []
    for _ in range(8):
        if len(elapsed) >= 3:
            break
        tick(plc, 20)
        assert tick_until(plc, lambda: peer.program.torque_out_l == 2.0, 1.0)
        n = plc.writes
        plc.write(time.monotonic())
        t_last = time.monotonic()
        valid = plc.writes == n + 1
        end = t_last + 3 * wd
        while time.monotonic() < end:
            plc.read(time.monotonic())
            time.sleep(PERIOD)
        assert peer.program.torque_out_l == 0.0 and peer.program.brake_engaged
        if valid:
            elapsed.append(peer.program.trip_t - t_last)
        if not plc.fc23:  # with FC23 the status only arrives with a write
            assert plc.status.watchdog_tripped
            assert plc.status.fault_code == PlcFault.WATCHDOG
        reset(plc)
        assert tick_until(plc, lambda: plc.status.enabled, 1.0)
    print(f"\nModbus watchdog: last write -> zero torque "
          f"{[round(e * 1e3, 1) for e in elapsed]} ms")
    assert len(elapsed) >= 2
    assert min(elapsed) >= wd - 0.003
    # the asyncio cycle runs at ~1-2 ms: allow two of those plus margin
    assert statistics.median(elapsed) <= wd + 2 * 0.002 + 0.005


def test_estop_seen_by_adapter(plc, peer):
    arm(plc, torque_l=3.0)
    peer.estop = True
    assert tick_until(plc, lambda: plc.status.estop_active, 1.0)
    tick(plc, 3)
    st = plc.status
    assert not st.enabled and st.brake_engaged and st.fault_code == PlcFault.ESTOP
    assert peer.program.torque_out_l == 0.0
    peer.estop = False
    reset(plc)
    assert tick_until(plc, lambda: plc.status.enabled, 1.0)
    assert peer.program.torque_out_l == 3.0


def test_slow_peer_times_out_within_timeout_and_recovers(plc, peer):
    arm(plc)
    peer.slow_s = 0.03
    durations, healths = [], []
    for _ in range(100):
        tick(plc, 1, durations)
        healths.append(plc.health)
    assert plc.errors >= 1 and Health.LOST in healths
    assert statistics.median(durations) < 2 * plc.timeout_s
    assert sum(d > 0.02 for d in durations) / len(durations) < 0.05
    peer.slow_s = 0.0
    assert tick_until(plc, lambda: plc.health == Health.OK, 4.0), plc.last_error
    assert plc.reconnects >= 1


def test_plc_process_killed_then_restarted_on_same_port():
    peer = PeerProcess("modbus")
    port = peer.port
    a = ModbusPlc("127.0.0.1", port=port)
    a.configure()
    a.activate()
    try:
        arm(a, torque_l=1.0)
        tick(a, 30)
        peer.kill()
        tick(a)
        assert a.health == Health.LOST and not a.link_up and a.errors >= 1
        durations = []
        tick(a, 150, durations)
        assert a.health == Health.LOST
        assert statistics.median(durations) < 0.001
        assert sum(d > 0.02 for d in durations) / len(durations) < 0.05
        peer = PeerProcess("modbus", port)
        assert peer.port == port
        t0 = time.monotonic()
        assert tick_until(a, lambda: a.link_up and a.reads > 0, 5.0), a.last_error
        print(f"\nModbus reconnect {time.monotonic() - t0:.2f} s after the restart")
        assert a.reconnects >= 1
        arm(a, torque_l=1.0)
        assert tick_until(a, lambda: a.health == Health.OK, 1.0)
    finally:
        a.cleanup()
        peer.kill()
