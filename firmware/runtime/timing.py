"""Fixed-rate loop timing and allocation-free timing statistics.

The control loop is written against :class:`LoopClock`::

    clock = FixedRateClock(0.002)          # or LockstepClock(0.002) under a simulator
    while (tick := clock.wait()) is not None:
        t_read = ...; read(tick.now); ...
        update(tick.clamped_dt); write(tick.now)
        stats.record_tick(tick, read_s, update_s, write_s, wire_s)

:class:`FixedRateClock` is phase-locked to absolute deadlines ``t0 + k * period``:
the deadline of tick ``k`` is computed from ``k`` (never accumulated), so it does not
drift. A deadline missed by less than one period is served at once (and is late); a
deadline missed by more than one period (a VM stall, a GC pause) is *skipped* with
every other missed one, and the clock waits for the next future deadline: it never
catches up in a burst. The skipped count is reported on the next tick.

:class:`LockstepClock` has the same interface, but its ticks come from a simulator
calling :meth:`LockstepClock.step` with the simulated time, so the loop runs the very
same code path in lockstep simulation.

The per-tick path allocates no lasting objects: :meth:`LoopClock.wait` returns the
same :class:`Tick` instance every time (copy it with :meth:`Tick.copy` to keep one),
and :class:`TimingStats` records into preallocated ``array`` buffers.
"""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from array import array
from collections.abc import Callable

__all__ = [
    "DT_CLAMP_LOW",
    "DT_CLAMP_HIGH",
    "clamp_dt",
    "Tick",
    "LoopClock",
    "FixedRateClock",
    "LockstepClock",
    "LogHistogram",
    "TimingStats",
]

DT_CLAMP_LOW = 0.5
DT_CLAMP_HIGH = 2.0


def clamp_dt(dt: float, period_s: float) -> float:
    """Clamp a measured step ``dt`` to ``[0.5, 2] x period_s`` (what controllers get)."""
    lo = DT_CLAMP_LOW * period_s
    if dt < lo:
        return lo
    hi = DT_CLAMP_HIGH * period_s
    if dt > hi:
        return hi
    return dt


class Tick:
    """One tick of a :class:`LoopClock` (reused: the clock overwrites it each tick).

    - ``index``: the deadline number ``k`` (deadline = ``t0 + k * period``); it jumps by
      ``skipped + 1`` after skipped deadlines.
    - ``deadline``: the absolute deadline of this tick, clock seconds.
    - ``now``: when the loop woke, clock seconds (simulated time under lockstep).
    - ``lateness``: ``now - deadline``, seconds (0 under lockstep).
    - ``dt``: measured time since the previous tick's ``now`` (one period on the first).
    - ``skipped``: deadlines skipped just before this tick.
    - ``period``: the nominal period, seconds.
    """

    __slots__ = ("index", "deadline", "now", "lateness", "dt", "skipped", "period")

    def __init__(self, period: float) -> None:
        self.index = -1
        self.deadline = 0.0
        self.now = 0.0
        self.lateness = 0.0
        self.dt = period
        self.skipped = 0
        self.period = period

    @property
    def clamped_dt(self) -> float:
        """``dt`` clamped to ``[0.5, 2] x period``: the step to give controllers."""
        return clamp_dt(self.dt, self.period)

    def copy(self) -> Tick:
        """An independent copy (the clock reuses the original)."""
        other = Tick(self.period)
        for name in Tick.__slots__:
            setattr(other, name, getattr(self, name))
        return other

    def __repr__(self) -> str:
        return (
            f"Tick(index={self.index}, deadline={self.deadline:.6f}, now={self.now:.6f}, "
            f"lateness={self.lateness * 1e6:.1f}us, dt={self.dt * 1e3:.3f}ms, "
            f"skipped={self.skipped})"
        )


class LoopClock(ABC):
    """What paces the control loop: real time or a simulator, same interface."""

    def __init__(self, period_s: float) -> None:
        if not isinstance(period_s, int | float) or not math.isfinite(period_s) or period_s <= 0:
            raise ValueError(f"loop period must be a positive finite number of s, got {period_s!r}")
        self._period = float(period_s)
        self._tick = Tick(self._period)
        self._closed = False
        self.ticks = 0
        self.skipped_total = 0

    @property
    def period_s(self) -> float:
        """Nominal period, seconds."""
        return self._period

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        return self._closed

    @abstractmethod
    def wait(self) -> Tick | None:
        """Block until the next tick; return it (the reused :class:`Tick`) or None once closed."""

    def close(self) -> None:
        """Stop the loop: the current or next :meth:`wait` returns None. Thread-safe."""
        self._closed = True


class FixedRateClock(LoopClock):
    """Real-time clock phase-locked to ``t0 + k * period_s``.

    ``clock`` is the time source (seconds, monotonic) and ``sleep`` a relative sleep;
    both are injectable for deterministic tests. ``spin_s`` > 0 sleeps until
    ``deadline - spin_s`` and busy-waits the rest (p50 lateness ~1 us on the reference
    VM, at the cost of CPU); 0 sleeps all the way.
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        spin_s: float = 0.0,
    ) -> None:
        super().__init__(period_s)
        if not isinstance(spin_s, int | float) or not 0.0 <= spin_s < self._period:
            raise ValueError(f"spin_s must be in [0, period) = [0, {self._period}), got {spin_s!r}")
        self._clock = clock
        self._sleep = sleep
        self._spin = float(spin_s)
        self._t0: float | None = None
        self._k = -1
        self._prev_now = 0.0

    @property
    def t0(self) -> float | None:
        """Time of deadline 0 (None before the first tick)."""
        return self._t0

    def start(self, t0: float | None = None) -> None:
        """Anchor deadline 0 at ``t0`` (default: now). Called by the first :meth:`wait`."""
        self._t0 = self._clock() if t0 is None else float(t0)
        self._k = -1
        self._prev_now = self._t0 - self._period

    def deadline(self, k: int) -> float:
        """Absolute deadline of tick ``k``: ``t0 + k * period`` (never accumulated)."""
        t0 = self._t0 if self._t0 is not None else 0.0
        return t0 + k * self._period

    def wait(self) -> Tick | None:
        """Sleep until the next deadline (skipping ones missed by > 1 period); see class doc."""
        if self._closed:
            return None
        if self._t0 is None:
            self.start()
        clock = self._clock
        period = self._period
        t0 = self._t0
        k = self._k + 1
        deadline = t0 + k * period
        now = clock()
        skipped = 0
        if now - deadline > period:
            # Missed by more than a period: drop every missed deadline, wait for the next.
            k_next = int((now - t0) / period) + 1
            while t0 + k_next * period <= now:
                k_next += 1
            skipped = k_next - k
            k = k_next
            deadline = t0 + k * period
        wake = deadline - self._spin
        while now < wake:
            self._sleep(wake - now)
            now = clock()
        while now < deadline:
            now = clock()
        if self._closed:
            return None
        tick = self._tick
        tick.index = k
        tick.deadline = deadline
        tick.now = now
        tick.lateness = now - deadline
        tick.dt = now - self._prev_now if self.ticks else period
        tick.skipped = skipped
        self._k = k
        self._prev_now = now
        self.ticks += 1
        self.skipped_total += skipped
        return tick


class LockstepClock(LoopClock):
    """Ticks driven by a simulator: :meth:`wait` blocks until :meth:`step` gives a time.

    The simulator thread calls ``step(t)`` with each new simulated time; by default
    ``step`` returns only when the loop has finished that tick (called :meth:`wait`
    again), so physics and control alternate strictly. ``timeout_s`` bounds how long
    :meth:`wait` waits for a step (None: forever); on time-out wait() returns None and
    ``timeouts`` is counted, which stops a loop whose simulator went away.

    Tick fields: ``now = deadline = t``, ``lateness = 0``, ``dt`` = t minus the previous
    t, ``index = round((t - t_first) / period)`` (strictly increasing) and ``skipped``
    the deadlines jumped over by a step larger than a period.
    """

    def __init__(self, period_s: float, timeout_s: float | None = None) -> None:
        super().__init__(period_s)
        self._timeout = timeout_s
        self._cond = threading.Condition()
        self._pending: float | None = None
        self._offered = 0  # steps handed in by step()
        self._taken = 0  # steps taken by wait()
        self._done = 0  # steps whose tick the loop finished
        self._t_first: float | None = None
        self._last_t: float | None = None
        self._last_offered_t: float | None = None
        self._k = -1
        self.timeouts = 0

    def step(self, t: float, wait_done: bool = True, timeout_s: float | None = None) -> bool:
        """Hand simulated time ``t`` to the loop.

        With ``wait_done`` (default) block until the loop has finished this tick.
        Returns False if the clock was closed or ``timeout_s`` ran out first; a step
        that the loop had not yet taken is then withdrawn (the loop never sees it),
        one it had taken keeps running. Raises ValueError if ``t`` does not increase
        (a simulator bug, not a loop fault).
        """
        t = float(t)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            previous_t = self._last_offered_t
            if previous_t is not None and not t > previous_t:
                raise ValueError(f"lockstep time must increase: got {t} after {previous_t}")
            # The previous step must have been taken before offering another.
            while self._pending is not None and not self._closed:
                if not self._cond.wait(self._remaining(deadline)):
                    return False
            if self._closed:
                return False
            self._pending = t
            self._last_offered_t = t
            self._offered += 1
            mine = self._offered
            self._cond.notify_all()
            if not wait_done:
                return True
            while self._done < mine and not self._closed:
                if not self._cond.wait(self._remaining(deadline)) and self._done < mine:
                    if self._taken < mine and self._pending == t:
                        self._pending = None  # withdraw: never delivered
                        self._offered -= 1
                        self._last_offered_t = previous_t
                    return False
            return self._done >= mine

    @staticmethod
    def _remaining(deadline: float | None) -> float | None:
        """Seconds left until ``deadline`` (None: no limit; never negative)."""
        if deadline is None:
            return None
        return max(0.0, deadline - time.monotonic())

    def wait(self) -> Tick | None:
        """Finish the previous tick, then block until the next :meth:`step` (or close)."""
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._cond:
            if self._done < self._taken:
                self._done = self._taken
                self._cond.notify_all()
            while self._pending is None and not self._closed:
                if not self._cond.wait(self._remaining(deadline)):
                    if self._pending is None:
                        self.timeouts += 1
                        return None
            if self._closed:
                return None
            t = self._pending
            self._pending = None
            self._taken += 1
            self._cond.notify_all()
        period = self._period
        if self._t_first is None:
            self._t_first = t
        k = int(round((t - self._t_first) / period))
        if k <= self._k:
            k = self._k + 1
        skipped = k - self._k - 1 if self._k >= 0 else 0
        tick = self._tick
        tick.index = k
        tick.deadline = t
        tick.now = t
        tick.lateness = 0.0
        tick.dt = t - self._last_t if self._last_t is not None else period
        tick.skipped = skipped
        self._k = k
        self._last_t = t
        self.ticks += 1
        self.skipped_total += skipped
        return tick

    def close(self) -> None:
        """Stop: a blocked :meth:`wait` returns None, a blocked :meth:`step` returns False."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class LogHistogram:
    """Fixed log-spaced histogram of microsecond values; recording allocates nothing.

    Bin 0 holds values below ``lo_us`` (including negative ones), bins 1..n cover
    ``[lo_us * 10**((i-1)/per_decade), lo_us * 10**(i/per_decade))`` and the last bin
    holds everything at or above ``lo_us * 10**decades``. With the defaults (0.1 us to
    10 s, 20 bins a decade) a bin is 12 % wide. Percentiles come from the counts, on
    demand: the geometric middle of the bin holding the rank, clamped to the observed
    min/max.
    """

    def __init__(self, lo_us: float = 0.1, decades: int = 8, per_decade: int = 20) -> None:
        if lo_us <= 0 or decades < 1 or per_decade < 1:
            raise ValueError("histogram needs lo_us > 0, decades >= 1, per_decade >= 1")
        self.lo_us = float(lo_us)
        self.per_decade = int(per_decade)
        self.n_log_bins = int(decades) * self.per_decade
        self._inv_lo = 1.0 / self.lo_us
        self._last = self.n_log_bins + 1
        self.counts = array("q", bytes(8 * (self.n_log_bins + 2)))
        # edges[i] = upper edge of bin i (bin 0: lo_us; last bin: inf)
        edges = [self.lo_us * 10.0 ** (i / self.per_decade) for i in range(self.n_log_bins + 1)]
        edges.append(math.inf)
        self.edges = array("d", edges)
        self.count = 0
        self.total = 0.0
        self.max = -math.inf
        self.min = math.inf

    def bin_of(self, value_us: float) -> int:
        """Index of the bin that holds ``value_us``."""
        if value_us < self.lo_us:
            return 0
        i = int(math.log10(value_us * self._inv_lo) * self.per_decade) + 1
        return i if i < self._last else self._last

    def record(self, value_us: float) -> None:
        """Count one value (microseconds). Allocation-free."""
        if value_us < self.lo_us:
            i = 0
        else:
            i = int(math.log10(value_us * self._inv_lo) * self.per_decade) + 1
            if i > self._last:
                i = self._last
        self.counts[i] += 1
        self.count += 1
        self.total += value_us
        if value_us > self.max:
            self.max = value_us
        if value_us < self.min:
            self.min = value_us

    def bin_bounds(self, i: int) -> tuple[float, float]:
        """``(lower, upper)`` edges of bin ``i`` in microseconds."""
        lower = -math.inf if i == 0 else self.edges[i - 1]
        return lower, self.edges[i]

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100) in microseconds; NaN when empty."""
        if self.count == 0:
            return math.nan
        if q >= 100.0:
            return self.max
        if q <= 0.0:
            return self.min
        target = max(1.0, q / 100.0 * self.count)
        counts = self.counts
        cum = counts[0]
        i = 0
        while cum < target and i < self._last:
            i += 1
            cum += counts[i]
        if i == 0:
            est = self.lo_us * 0.5
        elif i == self._last:
            est = self.max
        else:
            est = math.sqrt(self.edges[i - 1] * self.edges[i])
        return min(max(est, self.min), self.max)

    @property
    def mean(self) -> float:
        """Mean in microseconds; NaN when empty."""
        return self.total / self.count if self.count else math.nan

    def reset(self) -> None:
        """Forget every value (buffers are kept)."""
        for i in range(len(self.counts)):
            self.counts[i] = 0
        self.count = 0
        self.total = 0.0
        self.max = -math.inf
        self.min = math.inf

    def summary(self) -> dict[str, float | int]:
        """``{count, mean_us, p50_us, p99_us, max_us}`` (NaN fields when empty)."""
        return {
            "count": self.count,
            "mean_us": self.mean,
            "p50_us": self.percentile(50.0),
            "p99_us": self.percentile(99.0),
            "max_us": self.max if self.count else math.nan,
        }


class TimingStats:
    """Loop timing statistics: lateness, overruns, skipped ticks, per-stage cost.

    :meth:`record` (or :meth:`record_tick`) is called once per tick and allocates
    nothing lasting. An *overrun* is a tick whose lateness plus work (read + update +
    write) exceeded the period; skipped deadlines are counted separately and both
    make up :attr:`overrun_share`. Percentiles are computed only by :meth:`snapshot`.

    ``wire_s`` is the part of the work spent waiting on a device link (the PLC's
    request/reply round trips): ``wire`` keeps it, and ``own`` the rest of the work
    (work - wire), the tick's own CPU cost, so that a slow link and a slow tick are
    told apart.
    """

    STAGES = ("read", "update", "write")

    def __init__(self, period_s: float) -> None:
        if not isinstance(period_s, int | float) or not math.isfinite(period_s) or period_s <= 0:
            raise ValueError(f"period must be a positive finite number of s, got {period_s!r}")
        self.period_s = float(period_s)
        self.lateness = LogHistogram()
        self.read = LogHistogram()
        self.update = LogHistogram()
        self.write = LogHistogram()
        self.work = LogHistogram()
        self.wire = LogHistogram()
        self.own = LogHistogram()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0

    def record(
        self,
        lateness_s: float,
        read_s: float = 0.0,
        update_s: float = 0.0,
        write_s: float = 0.0,
        skipped: int = 0,
        wire_s: float = 0.0,
    ) -> None:
        """Record one tick: its lateness, stage costs (seconds), deadlines skipped before
        it and the part of the stage costs spent waiting on a device link."""
        self.ticks += 1
        if skipped:
            self.skipped += skipped
        work = read_s + update_s + write_s
        if lateness_s + work > self.period_s:
            self.overruns += 1
        self.lateness.record(lateness_s * 1e6)
        self.read.record(read_s * 1e6)
        self.update.record(update_s * 1e6)
        self.write.record(write_s * 1e6)
        self.work.record(work * 1e6)
        self.wire.record(wire_s * 1e6)
        self.own.record((work - wire_s) * 1e6)

    def record_tick(
        self, tick: Tick, read_s: float = 0.0, update_s: float = 0.0, write_s: float = 0.0,
        wire_s: float = 0.0,
    ) -> None:
        """:meth:`record` with the lateness and skipped count taken from ``tick``."""
        self.record(tick.lateness, read_s, update_s, write_s, tick.skipped, wire_s)

    @property
    def overrun_share(self) -> float:
        """(overruns + skipped) / (ticks + skipped); 0 when nothing was recorded."""
        scheduled = self.ticks + self.skipped
        return (self.overruns + self.skipped) / scheduled if scheduled else 0.0

    @property
    def tick_overrun_share(self) -> float:
        """overruns / ticks: the share of the ticks that ran that were late (skipped
        deadlines not counted; see :attr:`skipped_share`)."""
        return self.overruns / self.ticks if self.ticks else 0.0

    @property
    def skipped_share(self) -> float:
        """skipped / (ticks + skipped): the share of deadlines that got no tick at all."""
        scheduled = self.ticks + self.skipped
        return self.skipped / scheduled if scheduled else 0.0

    def snapshot(self) -> dict[str, object]:
        """A plain dict for status messages and logs (percentiles computed here)."""
        return {
            "period_s": self.period_s,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "overrun_share": self.overrun_share,
            "tick_overrun_share": self.tick_overrun_share,
            "skipped_share": self.skipped_share,
            "lateness": self.lateness.summary(),
            "stages": {
                "read": self.read.summary(),
                "update": self.update.summary(),
                "write": self.write.summary(),
                "work": self.work.summary(),
                "wire": self.wire.summary(),
                "own": self.own.summary(),
            },
        }

    def reset(self) -> None:
        """Start counting afresh (buffers are kept)."""
        for h in (self.lateness, self.read, self.update, self.write, self.work, self.wire,
                  self.own):
            h.reset()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
