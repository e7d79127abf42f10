"""The loop's hardware side, in ros2_control's shape: ``read(now)`` and ``write(now)``.

:meth:`RobotIO.read` reads every device (encoder card, PLC status block, GNSS receiver)
and fills the control step's inputs (:class:`~tmrctl.firmware.control.step.StepInput`) and the
device part of the supervisor's inputs (:class:`~tmrctl.firmware.safety.supervisor.
SupervisorInputs`) from the adapters' typed state records. It owns what the device data
means in time: the GNSS fix's arrival in loop time and its age, the PLC link's grace and
the reset pulse that clears the PLC's latches, the encoder data's age by arrival, the
lockstep barrier (the bench's data for this tick is in) and the raw taps of the device
traffic. :meth:`RobotIO.write` sends the command block.

Nothing here computes control: the step's outputs come in through ``write``.
"""

from __future__ import annotations

import collections
import math
import time
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.firmware.control.step import StepInput, StepOutput
from tmrctl.firmware.devices.gnss.quality import Quality, quality_from_name
from tmrctl.firmware.devices.plc.blocks import ST_BRAKE, ST_DRIVE_READY, ST_ESTOP, ST_WATCHDOG
from tmrctl.firmware.safety.supervisor import SupervisorInputs

NAN = math.nan


class RobotIO:
    """The devices behind two calls per tick; see the module docstring."""

    def __init__(self, cfg: Config, devices: dict[str, Any],
                 period: float, lockstep: bool, field: Any) -> None:
        self.plc = devices["plc"]
        self.enc = devices["encoder"]
        self.gnss = devices.get("gnss")
        self.period = period
        self.lockstep = lockstep
        self.clock: Any = None  # lockstep: the SocketLockstepClock, bound by the service
        self.field = field  # receiver check and NTRIP corrections (firmware/devices/gnss/field.py)
        self.inp = StepInput()
        self.sin = SupervisorInputs()
        self.sin.inner_period_s = period
        self.link_grace = cfg.plc.link_grace
        self.min_quality = quality_from_name(cfg.gnss.min_quality)
        self.fix_t = -math.inf  # arrival of the newest usable fix, loop time
        self._fix_t_before = -math.inf  # ... before this tick's (a refused fix rolls back)
        self._plc_fail_t = -math.inf  # first failed exchange since the last good one
        self._enc_samples_seen = -1
        self._enc_empty_reads = 0
        self._reset_until = -math.inf
        self._reset_grace_until = -math.inf  # arm/reset: the PLC's latch may take a while
        self.resetting = False  # this tick's reset_faults bit
        self.barrier_waits = 0
        self.barrier_timeouts = 0
        # raw taps: this tick's CAN frames and NMEA bytes (service.log_raw)
        self.can_raw: list[tuple[int, bytes]] = []
        self.nmea_raw: collections.deque[bytes] = collections.deque(maxlen=256)
        if cfg.service.log_raw:
            self.enc.raw_tap = self.can_raw
            if self.gnss is not None:
                self.gnss.raw_tap = self.nmea_raw

    def request_reset(self, now: float) -> None:
        """A reset pulse (arm, reset): the PLC latches its watchdog (tripped at power-up
        and after a lost link); the pulse clears it, and a second one follows within the
        grace if the first was not seen."""
        self._reset_until = now + 0.1
        self._reset_grace_until = now + 1.0

    # ------------------------------------------------------------------ read
    def read(self, now: float, t: float, dt: float, t0_clock: float, enabled: bool
             ) -> tuple[StepInput, SupervisorInputs]:
        """Read the devices at clock time ``now`` (loop time ``t``, measured ``dt``) into
        the step's and the supervisor's inputs. ``enabled``: the supervisor has the drives
        enabled (a PLC watchdog trip then counts as a lost link)."""
        plc, enc, gnss = self.plc, self.enc, self.gnss
        enc.read(now)
        plc.read(now)
        if self.lockstep:
            self._barrier(now)
        inp = self.inp
        sin = self.sin
        inp.t = t
        inp.dt = dt
        inp.theta_l = enc.theta_l
        inp.theta_r = enc.theta_r
        inp.theta_dt = enc.take_sample()  # the card's clock, not the tick's (realtime.md)
        inp.gyro = enc.yaw_rate if enc.gyro_fresh(now) else None
        inp.fix = False
        self._fix_t_before = self.fix_t
        if gnss is not None:
            self._read_gnss(now, t, t0_clock, inp, sin)
        else:
            sin.gnss_quality, sin.gnss_age_s = Quality.FIXED, 0.0  # no GNSS: odometry only
        field = self.field
        if field.ntrip:
            sin.correction_age_s = field.age(t)
        age = enc.age(now)  # encoder data age judged by arrival (see _encoder_age)
        n = enc.samples
        if n == 0:
            sin.encoder_age_s = age  # nothing arrived yet (inf)
        else:
            if n != self._enc_samples_seen:
                self._enc_samples_seen = n
                self._enc_empty_reads = 0
            else:
                self._enc_empty_reads += 1
            seen = self._enc_empty_reads * self.period
            sin.encoder_age_s = seen if seen < age else age
        sin.encoder_distrusted = enc.distrusted(now)
        flags = plc.status.flags  # the STATUS bits (PlcStatus's properties, inline)
        # the link counts as lost when the exchanges failed for link_grace (a reconnect
        # after one slow reply is not a loss; time the loop was away, trying nothing, does
        # not count), or when the PLC's own watchdog cut the drives while we were driving
        # (outside the reset pulse that arming sends)
        link_up = plc.link_up
        if link_up:
            self._plc_fail_t = math.inf
        elif self._plc_fail_t == math.inf:
            self._plc_fail_t = now
        resetting = now < self._reset_until
        tripped = (flags & ST_WATCHDOG) != 0
        if tripped and now < self._reset_grace_until and not resetting \
                and now >= self._reset_until + 0.05:
            # the PLC takes a reset only on a rising edge and with a moving life counter: a
            # first pulse it did not see (a loaded PC, a PLC just back) is sent again
            self._reset_until = now + 0.05
            resetting = True
        self.resetting = resetting
        tripped = tripped and not resetting and now >= self._reset_grace_until and enabled
        sin.plc_link_up = now - self._plc_fail_t <= self.link_grace and not tripped
        sin.plc_estop = (flags & ST_ESTOP) != 0
        sin.plc_drive_ready = (flags & ST_DRIVE_READY) != 0
        sin.brake_engaged = (flags & ST_BRAKE) != 0
        inp.drives_reachable = link_up
        return inp, sin

    def _read_gnss(self, now: float, t: float, t0_clock: float, inp: StepInput,
                   sin: SupervisorInputs) -> None:
        gnss = self.gnss
        gnss.read(now)
        fix = gnss.latest
        if fix is None:
            return
        sin.gnss_quality = fix.quality
        if gnss.new_fix:
            self.field.on_fix(fix.t_utc, fix.lat_deg, fix.lon_deg, getattr(fix, "diff_age", None))
            # arrival in loop time (in lockstep: this tick, deterministically)
            self.fix_t = t if self.lockstep else min(t, fix.t_arrival - t0_clock)
            if fix.quality >= self.min_quality:
                self._take_fix(inp, fix)
        elif gnss.new_heading and fix.quality >= self.min_quality:
            # the epoch's heading came after its GGA (a serial line delivers an epoch over
            # several ticks): the same fix again, now with its heading (the estimator
            # takes only the heading of a fix time it has seen)
            self._take_fix(inp, fix)
        sin.gnss_age_s = t - self.fix_t

    def _take_fix(self, inp: StepInput, fix: Any) -> None:
        inp.fix = True
        inp.fix_t = self.fix_t
        inp.fix_e, inp.fix_n = fix.east, fix.north
        inp.fix_ve, inp.fix_vn = fix.v_east, fix.v_north
        inp.fix_heading = fix.heading_rad
        se, sn = fix.std_east, fix.std_north
        inp.fix_std = NAN if se is None or sn is None else (se if se > sn else sn)

    def fix_refused(self, t: float) -> None:
        """The estimator's innovation gate refused this tick's fix (a multipath outlier):
        it gives no position, so it does not refresh the GNSS age; a run of outliers
        degrades like a silent receiver (DEGRADED, then a controlled stop)."""
        self.fix_t = self._fix_t_before
        self.sin.gnss_age_s = t - self.fix_t

    # Encoder data age (in read): judged by arrival, the reads that brought no new sample,
    # in periods, not the wall time since the last sample (a loop that was away, or woke
    # before the card's next frame, did not see the card fall silent); never more than the
    # wall-clock age. The card's timestamps are not used: read without the kernel's receive
    # time, a timestamp's host-side age would include the time the loop was away, the very
    # thing not to blame on the card.

    def _barrier(self, now: float) -> None:
        """Lockstep: wait until the adapters hold the data the bench sent for this tick."""
        clk, enc, gnss = self.clock, self.enc, self.gnss
        want_e, want_g = clk.enc_samples, clk.gnss_epochs
        deadline = time.monotonic() + 0.5
        while (enc.samples < want_e or (gnss is not None and gnss.parser.seq < want_g)) \
                and time.monotonic() < deadline:
            time.sleep(0.0001)
            enc.read(now)
            if gnss is not None:
                gnss.poll(now)  # the loop reads the port itself (no reader thread)
            self.barrier_waits += 1
        if time.monotonic() >= deadline:
            self.barrier_timeouts += 1

    # ------------------------------------------------------------------ write
    def write(self, now: float, out: StepOutput, enable: bool, brake_release: bool) -> None:
        """Send the command block: the supervisor's enable and brake flags, this tick's
        reset pulse, the step's torques."""
        plc = self.plc
        cmd = plc.command
        cmd.enable = enable
        cmd.brake_release = brake_release
        cmd.reset_faults = self.resetting
        cmd.torque_l, cmd.torque_r = out.T_l, out.T_r
        plc.write(now)
