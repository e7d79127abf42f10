"""The PLC program (FB "TmrCtl" in docs/plc/tmrctl_plc.scl) as pure Python.

:meth:`PlcProgram.scan` is one PLC scan and follows the SCL source section by
section, with the same names in snake_case. It reads the COMMAND block fields from
``self.command`` (the embedding peer copies the DB bytes there) and the drive/safety
inputs from attributes set by whoever embeds it (the HIL bench applies the output
torques to the simulated robot and feeds back the measured speeds). It writes the
outputs (``torque_out_l/r``, ``brake_engaged``, ``drive_enable``) and the STATUS
block fields into ``self.status``.

Safety behaviour (the contract in docs/plc.md):

* PC life-counter watchdog: the time since the counter last changed is summed from
  the scan-to-scan time (SCL: RUNTIME). At ``watchdog_s`` it latches
  ``watchdog_tripped``: zero torque, brake applied. Hence from the last counter
  change seen by the PLC to zero torque takes at most ``watchdog_s`` + one scan.
  The power-up state is tripped.
* Latched faults (watchdog, e-stop, drive fault) clear only on a rising edge of
  the reset flag while the life counter is moving (and the cause is gone).
* E-stop input: zero torque + brake at once, ``estop_active`` while the input is
  active, fault ESTOP latched until reset.
* Torque clamp at +-``torque_limit_nm``; a NaN setpoint gives 0 on that side (every
  comparison with NaN is false, in IEEE arithmetic on the PLC as in Python).
"""

from __future__ import annotations

import math

from tmrctl.firmware.devices.plc.blocks import (
    ST_BRAKE,
    ST_DRIVE_READY,
    ST_ENABLED,
    ST_ESTOP,
    ST_FAULT,
    ST_TORQUE_LIMITED,
    ST_WATCHDOG,
    PlcCommand,
    PlcFault,
    PlcStatus,
)

SINCE_CHANGE_CAP_S = 1000.0  # the elapsed-time sum saturates here (no float creep)


def clamp_torque(x: float, limit: float) -> tuple[float, bool, bool]:
    """SCL FC "TmrClamp": (value, limited, invalid). NaN fails every comparison -> 0."""
    if x >= -limit and x <= limit:
        return x, False, False
    elif x > limit:
        return limit, True, False
    elif x < -limit:
        return -limit, True, False
    else:
        return 0.0, False, True


class PlcProgram:
    """FB "TmrCtl": watchdog, e-stop, enable, torque clamp and status assembly.

    Args:
        watchdog_s: PC life counter must change within this, else trip (SCL
            ``watchdogTime``).
        torque_limit_nm: symmetric torque clamp at the sprocket (SCL ``torqueLimit``).
    """

    def __init__(self, watchdog_s: float = 0.05, torque_limit_nm: float = 10.0) -> None:
        if not (isinstance(watchdog_s, (int, float)) and math.isfinite(watchdog_s)
                and watchdog_s > 0):
            raise ValueError(f"watchdog_s={watchdog_s!r}: must be a positive finite number")
        if not (isinstance(torque_limit_nm, (int, float)) and math.isfinite(torque_limit_nm)
                and torque_limit_nm >= 0):
            raise ValueError(f"torque_limit_nm={torque_limit_nm!r}: must be finite and >= 0")
        # VAR_INPUT (parameters)
        self.watchdog_s = float(watchdog_s)
        self.torque_limit_nm = float(torque_limit_nm)
        # VAR_INPUT (safety relay and drive)
        self.estop = False
        self.drive_ready = True
        self.drive_fault = False
        self.meas_torque_l = 0.0
        self.meas_torque_r = 0.0
        self.meas_speed_l = 0.0
        self.meas_speed_r = 0.0
        self.dc_bus_v = 0.0
        # the COMMAND DB and the STATUS DB
        self.command = PlcCommand()
        self.status = PlcStatus()
        # VAR_OUTPUT
        self.torque_out_l = 0.0
        self.torque_out_r = 0.0
        self.brake_engaged = True
        self.drive_enable = False
        # VAR (static)
        self._first_scan = True
        self._t_prev = 0.0
        self._last_pc_life = 0
        self._since_life_change = 0.0
        self._wd_tripped = True  # power-up state: tripped until a reset
        self._estop_latched = False
        self._drive_fault_latched = False
        self._reset_prev = False
        self._plc_life = 0
        # bench diagnostics (not in the SCL)
        self.scans = 0
        self.last_scan_t = math.nan
        self.trip_t = math.nan  # scan time of the last watchdog trip
        self.life_change_t = math.nan  # scan time of the last PC life counter change

    def scan(self, t: float, command: PlcCommand | None = None) -> PlcStatus:
        """One PLC scan at time ``t`` (s, monotonic). Returns ``self.status``."""
        if command is not None:
            self.command = command
        cmd = self.command

        # --- 1. time since the previous scan (SCL: RUNTIME)
        if self._first_scan:
            dt = 0.0
            self._first_scan = False
        else:
            dt = t - self._t_prev
            if dt < 0.0:
                dt = 0.0
        self._t_prev = t

        # --- 2. PC life-counter watchdog
        life_changed = cmd.pc_life != self._last_pc_life
        if life_changed:
            self._last_pc_life = cmd.pc_life
            self._since_life_change = 0.0
            self.life_change_t = t
        elif self._since_life_change < SINCE_CHANGE_CAP_S:
            self._since_life_change = self._since_life_change + dt
        life_stale = self._since_life_change >= self.watchdog_s
        if life_stale and not self._wd_tripped:
            self.trip_t = t
        if life_stale:
            self._wd_tripped = True

        # --- 3. fault reset: rising edge, only with a moving life counter
        reset_cmd = cmd.reset_faults
        reset_edge = reset_cmd and not self._reset_prev
        self._reset_prev = reset_cmd
        if reset_edge and not life_stale:
            self._wd_tripped = False
            self._estop_latched = self.estop
            self._drive_fault_latched = self.drive_fault

        # --- 4. e-stop and drive fault latches
        if self.estop:
            self._estop_latched = True
        if self.drive_fault:
            self._drive_fault_latched = True
        faulted = self._wd_tripped or self._estop_latched or self._drive_fault_latched

        # --- 5. enable
        enabled = cmd.enable and self.drive_ready and not faulted
        self.drive_enable = enabled

        # --- 6. torque clamp
        if enabled:
            self.torque_out_l, lim_l, bad_l = clamp_torque(cmd.torque_l, self.torque_limit_nm)
            self.torque_out_r, lim_r, bad_r = clamp_torque(cmd.torque_r, self.torque_limit_nm)
        else:
            self.torque_out_l = 0.0
            self.torque_out_r = 0.0
            lim_l = lim_r = bad_l = bad_r = False
        limited = lim_l or lim_r
        bad_setpoint = bad_l or bad_r

        # --- 7. brake: released only when enabled and asked for
        self.brake_engaged = not (enabled and cmd.brake_release)

        # --- 8. fault code (priority order)
        if self._estop_latched:
            fault_code = PlcFault.ESTOP
        elif self._wd_tripped:
            fault_code = PlcFault.WATCHDOG
        elif self._drive_fault_latched:
            fault_code = PlcFault.DRIVE
        elif bad_setpoint:
            fault_code = PlcFault.BAD_SETPOINT
        else:
            fault_code = PlcFault.NONE

        # --- 9. PLC life counter (UINT, wraps)
        if self._plc_life >= 65535:
            self._plc_life = 0
        else:
            self._plc_life = self._plc_life + 1

        # --- 10. status assembly (flags written as one WORD)
        flags = 0
        if self.drive_ready:
            flags |= ST_DRIVE_READY
        if enabled:
            flags |= ST_ENABLED
        if self.estop:
            flags |= ST_ESTOP
        if self._wd_tripped:
            flags |= ST_WATCHDOG
        if self.brake_engaged:
            flags |= ST_BRAKE
        if fault_code != PlcFault.NONE:
            flags |= ST_FAULT
        if limited:
            flags |= ST_TORQUE_LIMITED
        st = self.status
        st.plc_life = self._plc_life
        st.flags = flags
        st.fault_code = int(fault_code)
        st.seq_echo = cmd.seq
        st.torque_l = self.meas_torque_l
        st.torque_r = self.meas_torque_r
        st.speed_l = self.meas_speed_l
        st.speed_r = self.meas_speed_r
        st.dc_bus_v = self.dc_bus_v
        st.watchdog_ms = min(0xFFFF, round(self.watchdog_s * 1e3))
        st.torque_limit = self.torque_limit_nm

        self.scans += 1
        self.last_scan_t = t
        return st

    @property
    def watchdog_tripped(self) -> bool:
        """The latched watchdog state."""
        return self._wd_tripped

    @property
    def plc_life(self) -> int:
        """The PLC's own life counter."""
        return self._plc_life
