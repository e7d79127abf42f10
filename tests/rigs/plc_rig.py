"""Shared by the PLC adapter tests (S7 and Modbus): the loop's read -> write at 500 Hz,
and the steps that bring a PLC to driving."""

import time

from tmrctl.firmware.devices.plc.blocks import PlcFault
from tmrctl.firmware.runtime.timing import FixedRateClock

PERIOD = 0.002  # 500 Hz inner loop


def tick(plc, n=1, durations=None):
    """n loop ticks of read(); write() at PERIOD, paced by the loop's own clock (the
    last tick's period included); optionally record call durations."""
    clock = FixedRateClock(PERIOD)
    for _ in range(n):
        now = clock.wait().now
        t0 = time.perf_counter()
        plc.read(now)
        t1 = time.perf_counter()
        plc.write(now)
        t2 = time.perf_counter()
        if durations is not None:
            durations.extend((t1 - t0, t2 - t1))
    clock.wait()


def tick_until(plc, cond, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        tick(plc)
        if cond():
            return True
    return False


def reset(plc):
    """Hold reset until the PLC reports no latched fault, then release it."""
    plc.command.reset_faults = True
    ok = tick_until(plc, lambda: plc.link_up and not plc.status.watchdog_tripped
                    and plc.status.fault_code == PlcFault.NONE, 2.0)
    plc.command.reset_faults = False
    assert ok, (plc.status, plc.last_error)


def arm(plc, torque_l=0.0, torque_r=0.0):
    """Link up, then enable + brake release with a reset."""
    assert tick_until(plc, lambda: plc.link_up and plc.reads > 0), plc.last_error
    c = plc.command
    c.enable, c.brake_release = True, True
    c.torque_l, c.torque_r = torque_l, torque_r
    reset(plc)
    assert tick_until(plc, lambda: plc.status.enabled, 1.0), plc.status


def speed_drive(prog, t):
    """Drive model for tests: measured torque = output, speed = 0.5 x torque."""
    prog.meas_torque_l = prog.torque_out_l
    prog.meas_torque_r = prog.torque_out_r
    prog.meas_speed_l = 0.5 * prog.torque_out_l
    prog.meas_speed_r = 0.5 * prog.torque_out_r
