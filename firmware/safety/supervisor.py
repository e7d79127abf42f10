"""Safety supervisor of the robot-side control loop.

The supervisor is pure logic: no threads, no I/O, no clock of its own. The control
thread calls :meth:`Supervisor.step` once per inner tick with the time and a reused
:class:`SupervisorInputs` record, and applies the returned :class:`SupervisorOutput`
(mode, torque scale, PLC enable flag) before writing the torque commands. Operator
commands (:meth:`~Supervisor.arm`, :meth:`~Supervisor.disarm`, :meth:`~Supervisor.start`,
:meth:`~Supervisor.stop`, :meth:`~Supervisor.shutdown`) are called from the same thread
(the control socket is polled by the loop) and take effect on the output at once.

States and what the output is in each::

    STARTING         ZERO_TORQUE  enable off  until the first fresh encoder data + PLC link
    DISARMED         ZERO_TORQUE  enable off
    ARMED            ZERO_TORQUE  enable on   drives enabled, brakes engaged, controllers idle
    RUNNING          RUN          enable on   controllers drive the trajectory
    DEGRADED         RUN          enable on   GNSS below RTK float: odometry + gyro only
    CONTROLLED_STOP  RAMP_DOWN    enable on   stop category 1 (phases below), then ARMED/DISARMED
    SAFE_STOP        ZERO_TORQUE  enable off  latched until arm(), disarm() or reset()
    FAULT            ZERO_TORQUE  enable off  PLC link lost; latched until reset() (link up)

Rules, checked every tick in this order of precedence:

1. PLC link down -> FAULT from any state but STARTING (the PLC's own watchdog stops the
   motors). When the link returns (the adapters reconnect by themselves) the state stays
   FAULT: the operator's reset() clears it to DISARMED once the link is up, then arm().
   disarm() is accepted in every state: in FAULT with the link still down the output
   already is zero torque with the drives disabled, and the state stays FAULT.
2. In ARMED, RUNNING, DEGRADED and CONTROLLED_STOP:
   e-stop in the PLC status -> SAFE_STOP; encoder data older than
   ``encoder_stale_ticks`` inner ticks -> SAFE_STOP; a NaN (``any_nan`` or a NaN tracking
   error) -> SAFE_STOP; drive not ready -> SAFE_STOP. All ZERO_TORQUE.
   *NaN decision*: a NaN cuts the torque at once (SAFE_STOP, ZERO_TORQUE) instead of a
   controlled stop, because the torque being ramped may itself be NaN and a ramp of NaN is
   NaN.
3. In RUNNING and DEGRADED: |tracking error| beyond the limit -> CONTROLLED_STOP;
   torque saturated for longer than ``torque_saturation_limit_s`` -> CONTROLLED_STOP;
   trajectory done -> CONTROLLED_STOP that ends in ARMED (ready for the next start).
4. GNSS below RTK float or older than ``gnss_max_age_s``: RUNNING -> DEGRADED (still RUN);
   recovered before ``gnss_degraded_timeout_s`` -> RUNNING; otherwise CONTROLLED_STOP.
5. A CONTROLLED_STOP (stop category 1) runs through phases, each one an event in
   :attr:`Supervisor.events` (from and to state both CONTROLLED_STOP for the inner ones):
   *decelerating* (the transition's reason is the cause; the loop ramps the speed
   references to zero at ``controlled_stop_decel``, brakes released), *standstill*
   (the encoder track speeds stayed at or below ``standstill_speed_mps`` for
   ``standstill_hold_s``; or the stop overran its expected time by ``stop_timeout_s``:
   brakes applied anyway), *brakes
   engaged* (the PLC status confirms them; not within ``brake_confirm_s`` -> SAFE_STOP),
   then *disabled*: zero torque, the stop ends in DISARMED (faults, stop(), shutdown) or
   ARMED (trajectory done). After a fault-triggered stop the robot moves again only
   after arm() and start().
6. A loop stall (the tick came ``loop_gap_s`` after the previous one) longer than
   ``loop_stall_limit_s`` while torque is produced -> SAFE_STOP with a loop-stall reason.
   A shorter stall is only reported (by the loop, as a timing event); a stall never
   counts as stale encoder data: the loop judges encoder freshness by what arrived.

Brakes: :attr:`SupervisorOutput.brake_release` is true only while the robot is
*driving* (:attr:`Supervisor.driving`: RUNNING, DEGRADED, and a CONTROLLED_STOP until
standstill). ARMED and idle means enabled with the brakes engaged. Arm and start are
refused while the robot still moves (an encoder track speed above
``standstill_speed_mps``, or no fresh encoder data to tell).

The encoder staleness threshold is ``(encoder_stale_ticks + 0.5) * inner_period_s``: data
that missed ``encoder_stale_ticks`` ticks is still accepted, one more missed tick trips
(the half tick absorbs float jitter). Every limit is written as ``not (x <= limit)`` so a
NaN input trips it.

Every state change appends an :class:`Event` (t, from, to, reason) to the bounded deque
:attr:`Supervisor.events`; the loop drains it into the log. A tick without a transition
formats no strings and creates no containers.

Stop latency: each stop from a torque-producing output (RUN or RAMP_DOWN) is recorded as a
:class:`StopRecord` once the output reaches ZERO_TORQUE: the time from the triggering
condition to that tick. The trigger is the tick the condition was seen, the command time
for operator commands (the last step's time unless ``t`` is given), and for stale encoders
the time of the last fresh encoder sample (so the figure includes the detection delay).
The loop reports it as ``safe_stop_latency_ms``.

The torque clamp and the NaN guard are the control step's
(:meth:`tmrctl.firmware.control.step.ControlStack.control`), applied after the supervisor's
torque scale.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

from tmrctl.firmware.devices.gnss.quality import Quality

__all__ = [
    "Event",
    "Mode",
    "SafetyLimits",
    "State",
    "StopPhase",
    "StopRecord",
    "Supervisor",
    "SupervisorInputs",
    "SupervisorOutput",
]

_NAN = math.nan

def _valid(q: object) -> int:
    """A Quality as given; anything else (a bad input) counts as no fix."""
    return q if q.__class__ is Quality or (q.__class__ is int and 0 <= q <= 4) else 0


def _qname(q: int) -> str:
    try:
        return Quality(q).name.lower()
    except ValueError:
        return repr(q)


class State(enum.Enum):
    """Supervisor states."""

    STARTING = "STARTING"
    DISARMED = "DISARMED"
    ARMED = "ARMED"
    RUNNING = "RUNNING"
    DEGRADED = "DEGRADED"
    SAFE_STOP = "SAFE_STOP"
    CONTROLLED_STOP = "CONTROLLED_STOP"
    FAULT = "FAULT"
    COMMISSIONING = "COMMISSIONING"  # jog, encoder check, torque test (safety/commissioning.py)

    # Enum's own __hash__ is a Python call (hash of the name); the identity hash is C and
    # as good for members that are singletons (set iteration order of states is
    # arbitrary either way: the name's hash is salted per process)
    __hash__ = object.__hash__


class Mode(enum.IntEnum):
    """What the loop does with the torque commands."""

    ZERO_TORQUE = 0  # torque zero immediately
    RAMP_DOWN = 1  # controlled stop: the speed loops ramp their references to zero
    RUN = 2  # the controllers drive


_MODE = {
    State.STARTING: Mode.ZERO_TORQUE,
    State.DISARMED: Mode.ZERO_TORQUE,
    State.ARMED: Mode.ZERO_TORQUE,
    State.RUNNING: Mode.RUN,
    State.DEGRADED: Mode.RUN,
    State.CONTROLLED_STOP: Mode.RAMP_DOWN,
    State.SAFE_STOP: Mode.ZERO_TORQUE,
    State.FAULT: Mode.ZERO_TORQUE,
    State.COMMISSIONING: Mode.RUN,
}
_ENABLE = {
    State.STARTING: False,
    State.DISARMED: False,
    State.ARMED: True,
    State.RUNNING: True,
    State.DEGRADED: True,
    State.CONTROLLED_STOP: True,
    State.SAFE_STOP: False,
    State.FAULT: False,
    State.COMMISSIONING: True,
}
# the members the per-tick comparisons use, as module globals: ``State.X`` is an Enum class
# attribute lookup, many times dearer than a global's (docs/service.md, issue 14)
_STARTING, _RUNNING, _DEGRADED, _FAULT, _CONTROLLED_STOP = (
    State.STARTING, State.RUNNING, State.DEGRADED, State.FAULT, State.CONTROLLED_STOP)
_ZERO_TORQUE = Mode.ZERO_TORQUE

_ACTIVE = frozenset({State.ARMED, State.RUNNING, State.DEGRADED, State.CONTROLLED_STOP,
                     State.COMMISSIONING})
_TORQUE = frozenset({State.RUNNING, State.DEGRADED, State.CONTROLLED_STOP,
                     State.COMMISSIONING})
_DRIVING = frozenset({State.RUNNING, State.DEGRADED, State.CONTROLLED_STOP})
"""States in which the robot is driven and its brakes are released (a CONTROLLED_STOP only
until standstill: see :attr:`Supervisor.driving`)."""


class StopPhase(enum.IntEnum):
    """The phases of a controlled stop (stop category 1)."""

    NONE = 0  # no controlled stop
    DECELERATING = 1  # speed references ramped to zero, brakes released
    BRAKING = 2  # at standstill: brakes commanded, waiting for the PLC to confirm


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the supervisor enforces (SI units, radians)."""

    encoder_stale_ticks: int = 3  # inner ticks without fresh encoder data -> SAFE_STOP
    gnss_degraded_timeout_s: float = 2.0  # DEGRADED this long -> CONTROLLED_STOP
    gnss_min_quality: Quality = Quality.FLOAT  # fixes ranking below this are degraded
    gnss_max_age_s: float = 0.5  # a GNSS fix older than this counts as lost
    tracking_error_limit_m: float = 1.0
    torque_saturation_limit_s: float = 1.0
    controlled_stop_decel: float = 1.0  # m/s^2, the loop's speed-reference ramp to zero
    standstill_speed_mps: float = 0.02  # track speed at or below this counts as still
    standstill_hold_s: float = 0.04  # ... for this long: standstill
    stop_timeout_s: float = 1.0  # no standstill this long past v / decel: brake anyway
    brake_confirm_s: float = 0.2  # the PLC must report the brakes engaged within this
    loop_stall_limit_s: float = 0.025  # a tick this late after the previous: torque cut
    max_correction_age_s: float = math.inf  # RTK corrections older: DEGRADED (NTRIP on)

    def __post_init__(self) -> None:
        if not isinstance(self.encoder_stale_ticks, int) or self.encoder_stale_ticks < 1:
            raise ValueError(
                f"encoder_stale_ticks must be an int >= 1, got {self.encoder_stale_ticks!r}"
            )
        if not isinstance(self.gnss_min_quality, int) or not (
                Quality.NONE < self.gnss_min_quality <= Quality.FIXED):
            raise ValueError(
                f"gnss_min_quality must be a Quality with a fix (SINGLE .. FIXED), "
                f"got {self.gnss_min_quality!r}"
            )
        for name in (
            "gnss_degraded_timeout_s",
            "gnss_max_age_s",
            "tracking_error_limit_m",
            "torque_saturation_limit_s",
            "controlled_stop_decel",
            "standstill_speed_mps",
            "standstill_hold_s",
            "stop_timeout_s",
            "brake_confirm_s",
            "loop_stall_limit_s",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (value > 0.0) or math.isinf(value):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")


class SupervisorInputs:
    """Plain values the loop fills in before each :meth:`Supervisor.step` (reuse it)."""

    __slots__ = (
        "encoder_age_s",
        "inner_period_s",
        "gnss_quality",
        "gnss_age_s",
        "plc_link_up",
        "plc_estop",
        "plc_drive_ready",
        "tracking_error_m",
        "any_nan",
        "torque_saturated",
        "trajectory_done",
        "track_speed_mps",
        "brake_engaged",
        "loop_gap_s",
        "correction_age_s",
        "encoder_distrusted",
    )

    def __init__(self) -> None:
        self.encoder_age_s = math.inf  # s since the newest encoder sample
        self.encoder_distrusted = False  # the card sent a burst of implausible frames
        self.inner_period_s = 0.002  # s, the inner loop period
        self.gnss_quality = Quality.NONE
        self.gnss_age_s = math.inf  # s since the newest GNSS fix
        self.plc_link_up = False
        self.plc_estop = False
        self.plc_drive_ready = False
        self.tracking_error_m = 0.0  # m, path-tracking error
        self.any_nan = False  # a NaN anywhere in the estimate or the commands
        self.torque_saturated = False  # a torque command hit robot.torque_max this tick
        self.trajectory_done = False
        self.track_speed_mps = 0.0  # max |r w| of the two tracks, from the encoders
        self.brake_engaged = True  # the PLC status reports the holding brakes applied
        self.loop_gap_s = 0.0  # s from the previous tick to this one (0: unknown)
        self.correction_age_s = 0.0  # s since RTK corrections last arrived (0: not watched)

    def __repr__(self) -> str:
        fields = ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__)
        return f"SupervisorInputs({fields})"


class SupervisorOutput:
    """What the loop applies this tick."""

    __slots__ = ("mode", "torque_scale", "enable", "brake_release", "reason")

    def __init__(self) -> None:
        self.mode = Mode.ZERO_TORQUE
        self.torque_scale = 0.0  # 1.0 in RUN and RAMP_DOWN, 0.0 otherwise
        self.enable = False  # the PLC drive-enable flag
        self.brake_release = False  # the PLC brake-release flag: only while driving
        self.reason = "starting"  # reason of the last state change

    def __repr__(self) -> str:
        return (
            f"SupervisorOutput(mode={self.mode.name}, torque_scale={self.torque_scale:.3f}, "
            f"enable={self.enable}, brake_release={self.brake_release}, "
            f"reason={self.reason!r})"
        )


class Event(NamedTuple):
    """One state change."""

    t: float
    from_state: State
    to_state: State
    reason: str


class StopRecord(NamedTuple):
    """One stop: from the triggering condition to the first ZERO_TORQUE output."""

    t_trigger: float
    t_zero: float
    latency_s: float
    reason: str


class Supervisor:
    """The state machine; see the module docstring for the rules."""

    def __init__(
        self,
        limits: SafetyLimits | None = None,
        *,
        event_capacity: int = 256,
        stop_capacity: int = 64,
    ) -> None:
        if event_capacity < 1 or stop_capacity < 1:
            raise ValueError("event_capacity and stop_capacity must be >= 1")
        self.limits = limits if limits is not None else SafetyLimits()
        self.state = State.STARTING
        self.output = SupervisorOutput()
        self.events: deque[Event] = deque(maxlen=event_capacity)
        self.stops: deque[StopRecord] = deque(maxlen=stop_capacity)
        self.last_stop_latency_s = _NAN
        self.ticks = 0
        self._t = _NAN
        self._inputs: SupervisorInputs | None = None
        self._degraded_since = _NAN
        self._sat_since = _NAN
        self._corr_lost_since = _NAN  # DEGRADED by "corrections lost" since
        self._ramp_start = _NAN
        self._after_ramp = State.DISARMED
        self.stop_phase = StopPhase.NONE
        self._stop_v0 = 0.0  # track speed when the controlled stop began, m/s
        self._phase_t = _NAN  # start of the current stop phase
        self._still_since = _NAN  # since when the tracks are at or below standstill speed
        self._stop_trigger_t = _NAN
        self._stop_reason = ""
        self._shutdown = False

    # ------------------------------------------------------------------ per tick
    def step(self, t: float, inputs: SupervisorInputs) -> SupervisorOutput:
        """Evaluate the rules for this inner tick; returns (and updates) :attr:`output`."""
        self.ticks += 1
        self._t = t
        self._inputs = inputs
        lim = self.limits
        state = self.state
        age = inputs.encoder_age_s
        enc_ok = age <= (lim.encoder_stale_ticks + 0.5) * inputs.inner_period_s
        if inputs.track_speed_mps <= lim.standstill_speed_mps and enc_ok:
            if self._still_since != self._still_since:
                self._still_since = t
        else:
            self._still_since = _NAN

        if state is _STARTING:
            if enc_ok and inputs.plc_link_up:
                self._transition(t, State.DISARMED, "first fresh encoder data and PLC status")
        elif not inputs.plc_link_up:
            if state is not _FAULT:
                self._transition(t, State.FAULT, "PLC link lost")
        elif state in _ACTIVE:
            te = inputs.tracking_error_m
            gap = inputs.loop_gap_s
            if inputs.plc_estop:
                self._transition(t, State.SAFE_STOP, "e-stop pressed (PLC status)")
            elif state in _TORQUE and not (gap <= lim.loop_stall_limit_s):
                self._transition(
                    t,
                    State.SAFE_STOP,
                    f"loop stall: tick {gap * 1e3:.1f} ms after the previous one > "
                    f"{lim.loop_stall_limit_s * 1e3:.1f} ms: torque cut",
                    trigger_t=t - gap if gap == gap and gap < math.inf else t,
                )
            elif inputs.encoder_distrusted:
                # a burst of implausible frames (forged, corrupt, impossible steps): the
                # odometry cannot be trusted, which is stale data for the robot's purposes
                self._transition(t, State.SAFE_STOP, "encoder card: a burst of implausible "
                                 "frames (see status encoder bad_by_reason)")
            elif not enc_ok:
                self._transition(
                    t,
                    State.SAFE_STOP,
                    f"encoder data stale: age {age * 1e3:.1f} ms > "
                    f"{lim.encoder_stale_ticks} ticks of {inputs.inner_period_s * 1e3:.1f} ms",
                    trigger_t=t - age if age == age and age < math.inf else t,
                )
            elif inputs.any_nan or te != te:
                self._transition(
                    t, State.SAFE_STOP, "NaN in control data: torque cut at once (no ramp)"
                )
            elif not inputs.plc_drive_ready:
                self._transition(t, State.SAFE_STOP, "drive not ready (PLC status)")
            elif state is _RUNNING or state is _DEGRADED:
                self._check_running(t, inputs, state)
            if self.state is _CONTROLLED_STOP:
                self._stop_phases(t, inputs)

        if self._stop_trigger_t == self._stop_trigger_t and self.output.mode is _ZERO_TORQUE:
            self._record_stop(t)
        return self.output

    def nan_in_step(self, t: float) -> None:
        """A NaN the control step produced in this tick (its guard already commanded zero
        torque): rule 2's NaN, judged in the same tick (after :meth:`step`)."""
        if self.state in _ACTIVE and self.state is not State.STARTING:
            self._transition(t, State.SAFE_STOP,
                             "NaN in control data: torque cut at once (no ramp)")
            if self._stop_trigger_t == self._stop_trigger_t:
                self._record_stop(t)

    def _check_running(self, t: float, inputs: SupervisorInputs, state: State) -> None:
        lim = self.limits
        te = inputs.tracking_error_m
        if not (abs(te) <= lim.tracking_error_limit_m):
            self._begin_controlled_stop(
                t,
                f"tracking error {te:.3f} m beyond limit {lim.tracking_error_limit_m:.3f} m",
                State.DISARMED,
            )
            return
        if inputs.torque_saturated:
            since = self._sat_since
            if since != since:
                self._sat_since = t
            elif not (t - since <= lim.torque_saturation_limit_s):
                self._begin_controlled_stop(
                    t,
                    f"torque saturated for {t - since:.3f} s "
                    f"(limit {lim.torque_saturation_limit_s:.3f} s)",
                    State.DISARMED,
                )
                return
        elif self._sat_since == self._sat_since:
            self._sat_since = _NAN
        if inputs.trajectory_done:
            self._begin_controlled_stop(t, "trajectory done", State.ARMED)
            return
        gnss_ok = (
            _valid(inputs.gnss_quality) >= lim.gnss_min_quality
            and inputs.gnss_age_s <= lim.gnss_max_age_s
        )
        corr_age = inputs.correction_age_s
        corr_lost = not (corr_age <= lim.max_correction_age_s)
        if state is _RUNNING:
            if gnss_ok and corr_lost:
                # RTK expected but its corrections stopped: the fix will decay; warn now,
                # the fix-quality rules stop the robot if and when the fix gets too bad
                self._degraded_since = t
                self._corr_lost_since = t
                self._transition(
                    t, State.DEGRADED,
                    f"corrections lost: age {corr_age:.3f} s > "
                    f"{lim.max_correction_age_s:.3f} s",
                )
            elif not gnss_ok:
                self._degraded_since = t
                self._corr_lost_since = _NAN
                self._transition(
                    t,
                    State.DEGRADED,
                    f"GNSS degraded (quality {_qname(inputs.gnss_quality)}, age "
                    f"{inputs.gnss_age_s:.3f} s): odometry + gyro for up to "
                    f"{lim.gnss_degraded_timeout_s:.1f} s",
                )
        elif gnss_ok and corr_lost:
            self._degraded_since = t  # GNSS itself good enough: its timeout does not run
        elif gnss_ok and self._corr_lost_since == self._corr_lost_since:
            self._transition(
                t, State.RUNNING,
                f"corrections back (age {corr_age:.1f} s) after "
                f"{t - self._corr_lost_since:.3f} s",
            )
            self._corr_lost_since = _NAN
        elif gnss_ok:
            self._transition(
                t,
                State.RUNNING,
                f"GNSS recovered (quality {_qname(inputs.gnss_quality)}) after "
                f"{t - self._degraded_since:.3f} s",
            )
        elif t - self._degraded_since >= lim.gnss_degraded_timeout_s - 1e-9:
            self._begin_controlled_stop(
                t,
                f"GNSS degraded for {t - self._degraded_since:.3f} s "
                f"(timeout {lim.gnss_degraded_timeout_s:.1f} s)",
                State.DISARMED,
            )

    def _begin_controlled_stop(self, t: float, reason: str, after: State) -> None:
        self._after_ramp = after
        self._ramp_start = t
        self._phase_t = t
        v0 = self._inputs.track_speed_mps if self._inputs is not None else 0.0
        self._stop_v0 = v0 if v0 == v0 and v0 < math.inf else 0.0
        self.stop_phase = StopPhase.DECELERATING
        self._transition(t, State.CONTROLLED_STOP, reason)
        self._phase_event(
            t,
            f"decelerating at {self.limits.controlled_stop_decel:.2f} m/s^2 "
            f"from {self._stop_v0:.2f} m/s (track speed)",
        )

    def _phase_event(self, t: float, reason: str) -> None:
        """A stop phase: an event from CONTROLLED_STOP to CONTROLLED_STOP (the output's
        reason stays the stop's cause)."""
        self.events.append(Event(t, State.CONTROLLED_STOP, State.CONTROLLED_STOP, reason))

    def _stop_phases(self, t: float, inputs: SupervisorInputs) -> None:
        """Decelerating -> standstill (brakes commanded) -> brakes engaged -> disabled."""
        lim = self.limits
        out = self.output
        if self.stop_phase is StopPhase.DECELERATING:
            since = self._still_since
            if since == since and t - since >= lim.standstill_hold_s - 1e-9:
                why = (
                    f"standstill after {t - self._ramp_start:.3f} s (track speeds <= "
                    f"{lim.standstill_speed_mps:.3f} m/s for {lim.standstill_hold_s:.3f} s)"
                )
            elif not (
                t - self._ramp_start
                <= self._stop_v0 / lim.controlled_stop_decel + lim.stop_timeout_s
            ):
                why = (
                    f"standstill not reached in {t - self._ramp_start:.3f} s (track speed "
                    f"{inputs.track_speed_mps:.3f} m/s)"
                )
            else:
                return
            self.stop_phase = StopPhase.BRAKING
            self._phase_t = t
            out.brake_release = False
            self._phase_event(t, why + ": engaging the brakes")
            return
        if inputs.brake_engaged:
            self._phase_event(t, f"brakes engaged after {t - self._phase_t:.3f} s (PLC status)")
            after = self._after_ramp
            self._transition(
                t,
                after,
                "controlled stop done: disabled, brakes holding"
                + (": shutdown" if self._shutdown else ""),
            )
        elif not (t - self._phase_t <= lim.brake_confirm_s):
            self._transition(
                t,
                State.SAFE_STOP,
                f"brakes not confirmed by the PLC within {lim.brake_confirm_s:.3f} s",
            )

    @property
    def driving(self) -> bool:
        """The one notion of *driving*: the robot is moved under control, so its brakes
        are released. True in RUNNING and DEGRADED and in a controlled stop until
        standstill; false in every other state (ARMED and idle: brakes engaged)."""
        return self.state in _DRIVING and self.stop_phase is not StopPhase.BRAKING

    @property
    def moving(self) -> bool:
        """An encoder track speed above the standstill speed as of the last step (or no
        fresh encoder data to tell): arm and start are refused."""
        return self._still_since != self._still_since

    @property
    def standstill(self) -> bool:
        """The encoder track speeds stayed at or below the standstill speed for the hold
        time (as of the last step)."""
        since = self._still_since
        return since == since and self._t - since >= self.limits.standstill_hold_s - 1e-9

    def _transition(
        self, t: float, to: State, reason: str, trigger_t: float | None = None
    ) -> None:
        frm = self.state
        if frm is to:
            return
        out = self.output
        prev_mode = out.mode
        mode = _MODE[to]
        self.state = to
        if to is not State.CONTROLLED_STOP:
            self.stop_phase = StopPhase.NONE
        self.events.append(Event(t, frm, to, reason))
        out.mode = mode
        out.enable = _ENABLE[to]
        out.brake_release = self.driving
        out.torque_scale = 0.0 if mode is Mode.ZERO_TORQUE else 1.0
        out.reason = reason
        if (
            mode is not Mode.RUN
            and prev_mode is not Mode.ZERO_TORQUE
            and self._stop_trigger_t != self._stop_trigger_t
        ):
            self._stop_trigger_t = t if trigger_t is None else trigger_t
            self._stop_reason = reason

    def _record_stop(self, t: float) -> None:
        trig = self._stop_trigger_t
        latency = t - trig
        self.stops.append(StopRecord(trig, t, latency, self._stop_reason))
        self.last_stop_latency_s = latency
        self._stop_trigger_t = _NAN
        self._stop_reason = ""

    # ---------------------------------------------------------- operator commands
    def _now(self, t: float | None) -> float:
        return self._t if t is None else t

    def _arm_blockers(self) -> list[str]:
        inp = self._inputs
        if inp is None:
            return ["no inputs yet"]
        lim = self.limits
        why = []
        if not inp.plc_link_up:
            why.append("PLC link down")
        if inp.plc_estop:
            why.append("e-stop pressed")
        if not inp.plc_drive_ready:
            why.append("drive not ready")
        if not (inp.encoder_age_s <= (lim.encoder_stale_ticks + 0.5) * inp.inner_period_s):
            why.append(f"encoder data stale (age {inp.encoder_age_s * 1e3:.1f} ms)")
        te = inp.tracking_error_m
        if inp.any_nan or te != te:
            why.append("NaN in control data")
        if self.moving:
            why.append(self._moving_text())
        return why

    def _moving_text(self) -> str:
        inp = self._inputs
        v = inp.track_speed_mps if inp is not None else _NAN
        return (
            f"robot still moving (track speed {v:.3f} m/s > "
            f"{self.limits.standstill_speed_mps:.3f} m/s): wait for standstill"
        )

    def start_check(self) -> tuple[bool, str]:
        """Whether a start would be accepted by the state (not the GNSS): (ok, reason)."""
        state = self.state
        if self._shutdown:
            return False, "start refused: shutting down"
        if state is State.RUNNING or state is State.DEGRADED:
            return False, f"start refused: already running (state {state.name})"
        if state is State.CONTROLLED_STOP:
            return False, "start refused: a controlled stop is under way; wait for it to end"
        if state is not State.ARMED:
            return False, f"start refused: not armed (state {state.name})"
        if self.moving:
            return False, "start refused: " + self._moving_text()
        return True, "ok"

    def arm(self, t: float | None = None) -> tuple[bool, str]:
        """Enable the drives (DISARMED, SAFE_STOP or FAULT -> ARMED) if nothing blocks it."""
        state = self.state
        if self._shutdown:
            return False, "shutting down"
        if state is State.ARMED:
            return True, "already armed"
        if state is State.STARTING:
            return False, "still starting: waiting for encoder data and PLC status"
        if state is State.FAULT:
            return False, (f"cannot arm in FAULT ({self.output.reason}): clear it with "
                           "`tmrctl ctl reset` once the cause is gone")
        if state not in (State.DISARMED, State.SAFE_STOP):
            return False, f"cannot arm while {state.name}; stop first"
        why = self._arm_blockers()
        if why:
            return False, "cannot arm: " + "; ".join(why)
        self._transition(self._now(t), State.ARMED, f"armed by operator (was {state.name})")
        return True, "armed"

    def disarm(self, t: float | None = None) -> tuple[bool, str]:
        """Zero torque at once and disable the drives (-> DISARMED)."""
        state = self.state
        if state is State.DISARMED:
            return True, "already disarmed"
        if state is State.STARTING:
            return True, "not armed (still starting)"
        inp = self._inputs
        if state is State.FAULT and (inp is None or not inp.plc_link_up):
            return True, ("disarmed: torque is zero and the drives are disabled; stays "
                          "FAULT (PLC link down) until the link returns and `reset`")
        self._transition(self._now(t), State.DISARMED, f"disarmed by operator (was {state.name})")
        return True, "disarmed"

    def reset(self, t: float | None = None) -> tuple[bool, str]:
        """Clear a latched FAULT or SAFE_STOP (-> DISARMED) once its cause is gone."""
        state = self.state
        if state not in (State.FAULT, State.SAFE_STOP):
            return True, f"nothing to reset (state {state.name})"
        inp = self._inputs
        if inp is None or not inp.plc_link_up:
            return False, f"cannot reset {state.name}: PLC link still down"
        if state is State.SAFE_STOP and inp.plc_estop:
            return False, "cannot reset SAFE_STOP: e-stop still pressed"
        self._transition(self._now(t), State.DISARMED,
                         f"reset by operator (was {state.name}: {self.output.reason})")
        return True, "reset: DISARMED"

    def start(self, t: float | None = None) -> tuple[bool, str]:
        """Let the controllers drive (ARMED -> RUNNING). Refused in any other state.

        The caller loads the trajectory and clears ``trajectory_done`` before calling.
        """
        ok, why = self.start_check()
        if not ok:
            return False, why
        inp = self._inputs
        if inp is None:
            return False, "start refused: no inputs yet"
        if not (
            _valid(inp.gnss_quality) >= self.limits.gnss_min_quality
            and inp.gnss_age_s <= self.limits.gnss_max_age_s
        ):
            return False, (
                f"start refused: GNSS quality {_qname(inp.gnss_quality)} (age "
                f"{inp.gnss_age_s:.3f} s) below {_qname(self.limits.gnss_min_quality)}"
            )
        self._sat_since = _NAN
        self._transition(self._now(t), State.RUNNING, "started by operator")
        return True, "running"

    def begin_commissioning(self, t: float | None, what: str) -> tuple[bool, str]:
        """ARMED -> COMMISSIONING: a commissioning task drives (the safety rules hold)."""
        if self._shutdown:
            return False, "shutting down"
        if self.state is not State.ARMED:
            return False, f"commissioning needs ARMED (state {self.state.name})"
        self._transition(self._now(t), State.COMMISSIONING, f"commissioning: {what}")
        return True, what

    def end_commissioning(self, t: float | None, why: str) -> None:
        """COMMISSIONING -> ARMED once the task stands still with the brakes on."""
        if self.state is State.COMMISSIONING:
            self._transition(self._now(t), State.ARMED, f"commissioning ended: {why}")

    def stop(self, t: float | None = None) -> tuple[bool, str]:
        """Controlled stop (RUNNING/DEGRADED -> CONTROLLED_STOP -> DISARMED)."""
        state = self.state
        now = self._now(t)
        if state is State.RUNNING or state is State.DEGRADED:
            self._begin_controlled_stop(now, "stop requested by operator", State.DISARMED)
            return True, "stopping"
        if state is State.CONTROLLED_STOP:
            self._after_ramp = State.DISARMED
            return True, "already stopping"
        if state is State.ARMED:
            self._transition(now, State.DISARMED, "stop requested by operator (was ARMED)")
            return True, "stopped"
        return True, f"not running (state {state.name})"

    def shutdown(self, t: float | None = None) -> tuple[bool, str]:
        """Service shutdown (SIGTERM): ramp down, then :attr:`shutdown_done` turns True."""
        self._shutdown = True
        state = self.state
        now = self._now(t)
        if state is State.RUNNING or state is State.DEGRADED:
            self._begin_controlled_stop(now, "shutdown requested", State.DISARMED)
            return True, "ramping down for shutdown"
        if state is State.CONTROLLED_STOP:
            self._after_ramp = State.DISARMED
            return True, "ramping down for shutdown"
        if state is State.ARMED:
            self._transition(now, State.DISARMED, "shutdown requested (was ARMED)")
        return True, "torque is zero"

    @property
    def shutdown_done(self) -> bool:
        """True once shutdown() was called and the output is ZERO_TORQUE (the ramp ended)."""
        return self._shutdown and self.output.mode is Mode.ZERO_TORQUE

    # ------------------------------------------------------------------ reporting
    def drain_events(self) -> list[Event]:
        """Take every queued event (oldest first)."""
        events = list(self.events)
        self.events.clear()
        return events

    def status(self) -> dict[str, Any]:
        """A JSON-friendly snapshot for the control socket's status command."""
        out = self.output
        lat = self.last_stop_latency_s
        degraded_for = (
            self._t - self._degraded_since if self.state is State.DEGRADED else 0.0
        )
        return {
            "state": self.state.name,
            "mode": out.mode.name,
            "torque_scale": round(out.torque_scale, 4),
            "enable": out.enable,
            "reason": out.reason,
            "brake_release": out.brake_release,
            "stop_phase": self.stop_phase.name,
            "standstill": self.standstill,
            "degraded_for_s": round(degraded_for, 4),
            "last_stop_latency_ms": None if lat != lat else round(lat * 1e3, 3),
            "stops": len(self.stops),
            "shutdown": self._shutdown,
            "ticks": self.ticks,
        }
