"""The PLC program (PlcProgram) in simulated time, and its SCL source's layout."""

import math
import re
from pathlib import Path

import pytest

from tmrctl.firmware.devices.plc.blocks import (
    COMMAND_FIELDS,
    COMMAND_SIZE,
    STATUS_FIELDS,
    STATUS_SIZE,
    PlcCommand,
    PlcFault,
    PlcStatus,
    modbus_register_map,
    pack_command,
    pack_status,
    unpack_command_into,
    unpack_status_into,
)
from tmrctl.hil.peers.plc.program import PlcProgram, clamp_torque

SCL = Path(__file__).resolve().parents[2] / "docs" / "plc" / "tmrctl_plc.scl"


class Pc:
    """A PC writing the command block: life counter and seq +1 per write."""

    def __init__(self, prog: PlcProgram):
        self.prog = prog
        self.cmd = PlcCommand()

    def write(self, **kw):
        for k, v in kw.items():
            setattr(self.cmd, k, v)
        self.cmd.pc_life = (self.cmd.pc_life + 1) & 0xFFFF
        self.cmd.seq += 1
        self.prog.command = self.cmd


def run(prog, pc, t0, t1, scan, write_every=None, **kw):
    """Scan from t0 to t1; the PC writes every write_every seconds (None: never)."""
    t = t0
    next_w = t0
    while t < t1 - 1e-12:
        if write_every is not None and t >= next_w - 1e-12:
            pc.write(**kw)
            next_w += write_every
        prog.scan(t)
        t += scan
    return t


def started(scan=0.001, **kw):
    """A program running with enable, brake release and a reset done."""
    prog = PlcProgram(**kw)
    pc = Pc(prog)
    t = run(prog, pc, 0.0, 0.01, scan, 0.002, enable=True, brake_release=True,
            reset_faults=False)
    pc.write(reset_faults=True)
    prog.scan(t)
    t += scan
    pc.write(reset_faults=False, torque_l=4.0, torque_r=-3.0)
    prog.scan(t)
    t += scan
    return prog, pc, t


def test_power_up_is_tripped_until_reset():
    prog = PlcProgram()
    pc = Pc(prog)
    run(prog, pc, 0.0, 0.02, 0.001, 0.002, enable=True, torque_l=5.0, brake_release=True)
    assert prog.watchdog_tripped
    assert prog.torque_out_l == 0.0 and prog.brake_engaged and not prog.drive_enable
    assert prog.status.fault_code == PlcFault.WATCHDOG
    assert prog.status.watchdog_tripped and prog.status.fault


def test_reset_then_torque_and_brake_release():
    prog, pc, t = started()
    st = prog.status
    assert not prog.watchdog_tripped
    assert prog.drive_enable and st.enabled and not st.brake_engaged
    assert prog.torque_out_l == 4.0 and prog.torque_out_r == -3.0
    assert st.fault_code == PlcFault.NONE and not st.fault
    assert st.seq_echo == pc.cmd.seq
    pc.write(brake_release=False)
    prog.scan(t)
    assert prog.brake_engaged and prog.status.brake_engaged
    pc.write(enable=False)
    prog.scan(t + 0.001)
    assert prog.torque_out_l == 0.0 and not prog.status.enabled


@pytest.mark.parametrize("scan,write_every,wd", [(0.001, 0.002, 0.05), (0.002, 0.002, 0.05),
                                                 (0.001, 0.002, 0.02), (0.003, 0.001, 0.03)])
def test_watchdog_trips_within_watchdog_plus_one_scan(scan, write_every, wd):
    prog, pc, t = started(scan=scan, watchdog_s=wd)
    t = run(prog, pc, t, t + 0.05, scan, write_every, torque_l=4.0)
    assert prog.torque_out_l == 4.0 and not prog.watchdog_tripped
    # the PC stops writing; keep scanning
    last_change = prog.life_change_t
    zero_at = None
    while t < last_change + 3 * wd:
        prog.scan(t)
        if zero_at is None and prog.torque_out_l == 0.0:
            zero_at = t
        t += scan
    assert zero_at is not None
    assert prog.trip_t == zero_at
    assert wd - 1e-9 <= zero_at - last_change <= wd + scan + 1e-9
    assert prog.brake_engaged and prog.status.watchdog_tripped
    assert prog.status.fault_code == PlcFault.WATCHDOG


def test_watchdog_does_not_trip_while_life_counter_moves():
    prog, pc, t = started(watchdog_s=0.01)
    run(prog, pc, t, t + 1.0, 0.001, 0.009, torque_l=1.0)
    assert not prog.watchdog_tripped and prog.torque_out_l == 1.0


def test_watchdog_latches_and_reset_needs_moving_counter_and_edge():
    prog, pc, t = started()
    t = run(prog, pc, t, t + 0.2, 0.001, None)  # PC silent: trips
    assert prog.watchdog_tripped
    # reset held high with a frozen life counter: no effect
    pc.cmd.reset_faults = True
    t = run(prog, pc, t, t + 0.02, 0.001, None)
    assert prog.watchdog_tripped
    # life counter moves again but reset stays high: no new edge -> still tripped
    t = run(prog, pc, t, t + 0.05, 0.001, 0.002, reset_faults=True)
    assert prog.watchdog_tripped and prog.torque_out_l == 0.0
    # a new rising edge with a moving counter clears it
    t = run(prog, pc, t, t + 0.01, 0.001, 0.002, reset_faults=False)
    t = run(prog, pc, t, t + 0.01, 0.001, 0.002, reset_faults=True)
    assert not prog.watchdog_tripped
    assert prog.torque_out_l == 4.0


def test_reset_with_stale_counter_is_refused():
    prog, pc, t = started(watchdog_s=0.02)
    t = run(prog, pc, t, t + 0.1, 0.001, None)
    assert prog.watchdog_tripped
    pc.cmd.reset_faults = True  # set without a write: pc_life does not move
    prog.scan(t)
    assert prog.watchdog_tripped


def test_estop_zero_torque_brake_and_latch():
    prog, pc, t = started()
    prog.estop = True
    pc.write()
    st = prog.scan(t)
    assert prog.torque_out_l == 0.0 and prog.torque_out_r == 0.0 and prog.brake_engaged
    assert st.estop_active and st.fault and st.fault_code == PlcFault.ESTOP
    assert not st.enabled
    # reset while pressed: stays latched
    t = run(prog, pc, t + 0.001, t + 0.01, 0.001, 0.002, reset_faults=True)
    assert prog.status.fault_code == PlcFault.ESTOP and prog.torque_out_l == 0.0
    # released: still latched (no flag "active", but fault) until a new reset edge
    prog.estop = False
    t = run(prog, pc, t, t + 0.01, 0.001, 0.002, reset_faults=False)
    assert not prog.status.estop_active and prog.status.fault_code == PlcFault.ESTOP
    assert prog.torque_out_l == 0.0
    t = run(prog, pc, t, t + 0.01, 0.001, 0.002, reset_faults=True)
    assert prog.status.fault_code == PlcFault.NONE and prog.torque_out_l == 4.0


def test_drive_fault_and_not_ready():
    prog, pc, t = started()
    prog.drive_ready = False
    pc.write()
    prog.scan(t)
    assert prog.torque_out_l == 0.0 and not prog.status.drive_ready
    assert prog.status.fault_code == PlcFault.NONE  # not ready is no fault
    prog.drive_ready = True
    prog.drive_fault = True
    pc.write()
    prog.scan(t + 0.001)
    prog.drive_fault = False
    pc.write()
    prog.scan(t + 0.002)
    assert prog.status.fault_code == PlcFault.DRIVE and prog.torque_out_l == 0.0
    run(prog, pc, t + 0.003, t + 0.01, 0.001, 0.002, reset_faults=True)
    assert prog.status.fault_code == PlcFault.NONE and prog.torque_out_l == 4.0


@pytest.mark.parametrize("x,lim,want,limited,invalid", [
    (3.0, 10.0, 3.0, False, False), (10.0, 10.0, 10.0, False, False),
    (25.0, 10.0, 10.0, True, False), (-25.0, 10.0, -10.0, True, False),
    (math.inf, 10.0, 10.0, True, False), (-math.inf, 5.0, -5.0, True, False),
    (math.nan, 10.0, 0.0, False, True), (1.0, 0.0, 0.0, True, False),
])
def test_clamp(x, lim, want, limited, invalid):
    assert clamp_torque(x, lim) == (want, limited, invalid)


def test_clamp_in_program_flags_and_nan():
    prog, pc, t = started(torque_limit_nm=6.0)
    pc.write(torque_l=25.0, torque_r=-7.0)
    st = prog.scan(t)
    assert prog.torque_out_l == 6.0 and prog.torque_out_r == -6.0 and st.torque_limited
    pc.write(torque_l=math.nan, torque_r=2.0)
    st = prog.scan(t + 0.001)
    assert prog.torque_out_l == 0.0 and prog.torque_out_r == 2.0
    assert st.fault_code == PlcFault.BAD_SETPOINT and st.fault and st.enabled
    pc.write(torque_l=1.0)
    st = prog.scan(t + 0.002)
    assert st.fault_code == PlcFault.NONE and not st.torque_limited


def test_plc_life_counter_wraps_and_measured_values_pass_through():
    prog = PlcProgram()
    prog._plc_life = 65534
    prog.meas_speed_l, prog.meas_speed_r, prog.dc_bus_v = 1.5, -2.5, 48.0
    prog.meas_torque_l, prog.meas_torque_r = 0.25, -0.5
    assert prog.scan(0.0).plc_life == 65535
    st = prog.scan(0.001)
    assert st.plc_life == 0
    assert (st.speed_l, st.speed_r, st.dc_bus_v, st.torque_l, st.torque_r) == (
        1.5, -2.5, 48.0, 0.25, -0.5)


def test_pc_life_counter_wrap_counts_as_change():
    prog, pc, t = started(watchdog_s=0.01)
    pc.cmd.pc_life = 0xFFFE
    t = run(prog, pc, t, t + 0.05, 0.001, 0.002)
    assert pc.cmd.pc_life < 100 and not prog.watchdog_tripped


def test_bad_parameters():
    with pytest.raises(ValueError, match="watchdog_s"):
        PlcProgram(watchdog_s=0)
    with pytest.raises(ValueError, match="torque_limit_nm"):
        PlcProgram(torque_limit_nm=math.nan)


# ------------------------------------------------------------------ blocks and SCL


def test_block_roundtrip():
    cmd = PlcCommand(enable=True, reset_faults=True, torque_l=1.5, torque_r=-2.25,
                     pc_life=0x1234, seq=0xDEADBEEF)
    raw = pack_command(cmd)
    assert len(raw) == COMMAND_SIZE == 16
    assert raw[:4] == bytes([0x00, 0x05, 0x12, 0x34])  # big-endian flags + life
    back = unpack_command_into(raw, PlcCommand())
    assert back == cmd
    st = PlcStatus(plc_life=7, flags=0x3F, fault_code=2, seq_echo=99, torque_l=1.0,
                   torque_r=2.0, speed_l=3.0, speed_r=-4.0, dc_bus_v=48.5, watchdog_ms=50,
                   torque_limit=10.0)
    raw = pack_status(st)
    assert len(raw) == STATUS_SIZE == 36
    assert raw[6:8] == bytes([0x00, 50])  # the former spare word: watchdog time, ms
    assert unpack_status_into(raw, PlcStatus()) == st


def test_the_program_reports_its_watchdog_time_and_torque_limit():
    prog = PlcProgram(watchdog_s=0.08, torque_limit_nm=7.5)
    st = prog.scan(0.0)
    assert st.watchdog_ms == 80 and st.torque_limit == 7.5


def test_modbus_map_follows_layout():
    regs = {(r.block, r.name): r for r in modbus_register_map(0, 16)}
    assert regs[("command", "torque_l")].register == 2
    assert regs[("command", "seq")].register == 6 and regs[("command", "seq")].count == 2
    assert regs[("status", "seq_echo")].register == 20
    assert regs[("status", "dc_bus_v")].register == 30
    assert regs[("status", "dc_bus_v")].s7_type == "FLOAT32"


def _camel(name):
    head, *rest = name.split("_")
    return head + "".join(p.capitalize() for p in rest)


def _scl_db_fields(text, db):
    m = re.search(rf'DATA_BLOCK "{db}".*?STRUCT(.*?)END_STRUCT', text, re.S)
    assert m, f"DB {db} not found in SCL"
    out = []
    for line in m.group(1).splitlines():
        line = line.split("//")[0].strip()
        if line:
            name, typ = (s.strip(" ;") for s in line.split(":"))
            out.append((name, typ.upper()))
    return out


def test_scl_dbs_match_the_python_layout():
    text = SCL.read_text()
    assert "S7_Optimized_Access := 'FALSE'" in text
    for db, fields in (("TmrCommand", COMMAND_FIELDS), ("TmrStatus", STATUS_FIELDS)):
        want = [(_camel(f.name), f.s7_type) for f in fields]
        assert _scl_db_fields(text, db) == want


def test_scl_fault_codes_and_defaults_match():
    text = SCL.read_text()
    for code in (PlcFault.ESTOP, PlcFault.WATCHDOG, PlcFault.DRIVE, PlcFault.BAD_SETPOINT):
        assert f"#faultCode := {int(code)};" in text
    prog = PlcProgram()
    assert f"watchdogTime : Real := {prog.watchdog_s}" in text
    assert f"torqueLimit : Real := {prog.torque_limit_nm}" in text
    assert "wdTripped : Bool := TRUE" in text
    for bit in range(7):
        assert f"#stFlags.%X{bit} :=" in text
