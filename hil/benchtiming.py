"""How far the bench itself fell behind real time, and whether its run still counts.

The bench is a Python process on a shared machine. When it falls behind (a CPU hog at a
higher priority, a stalled VM, a SIGSTOP), its encoder frames and GNSS epochs reach the
service late, and the service reacts as it would to a faulty robot: stale encoder data,
DEGRADED for an old fix, larger tracking errors. A run in which that happened measures
the bench, not the controller. The bench therefore measures its own lateness:

- plant steps: how long after its deadline each step ran (missed deadlines included:
  a step after ``skipped`` missed deadlines was ``lateness + skipped * period`` behind);
- CAN emission: the gap between two encoder cycles beyond the inner period;
- NMEA emission: how long after its arrival time (measurement + receiver latency) an
  epoch was written to the pty.

A run is invalid ("bench lost real time") when a CAN cycle or an NMEA epoch came later
than ``sim.bench_max_late``, or more than ``sim.bench_late_share`` of the plant steps
ran more than one inner period behind.
"""

from __future__ import annotations

from typing import Any


class LatenessMeter:
    """Count, worst case and number over a limit of one activity's lateness (s)."""

    __slots__ = ("limit", "n", "late", "worst", "total")

    def __init__(self, limit_s: float) -> None:
        self.limit = limit_s
        self.n = 0
        self.late = 0  # samples later than limit
        self.worst = 0.0
        self.total = 0.0

    def record(self, lateness_s: float) -> None:
        self.n += 1
        if lateness_s > 0.0:
            self.total += lateness_s
            if lateness_s > self.worst:
                self.worst = lateness_s
            if lateness_s > self.limit:
                self.late += 1

    def summary(self) -> dict[str, Any]:
        return {"n": self.n, "late": self.late, "limit_ms": 1e3 * self.limit,
                "max_ms": round(1e3 * self.worst, 3),
                "mean_ms": round(1e3 * self.total / self.n, 4) if self.n else 0.0}


class BenchTiming:
    """The bench's three lateness meters and its verdict."""

    def __init__(self, inner_period_s: float, max_late_s: float, late_share: float) -> None:
        self.inner_period = inner_period_s
        self.max_late = max_late_s
        self.late_share = late_share
        self.plant = LatenessMeter(inner_period_s)
        self.can = LatenessMeter(max_late_s)
        self.nmea = LatenessMeter(max_late_s)
        self._last_can: float | None = None

    def plant_step(self, lateness_s: float, skipped: int, period_s: float) -> None:
        self.plant.record(lateness_s + skipped * period_s)

    def can_sent(self, now: float) -> None:
        last, self._last_can = self._last_can, now
        if last is not None:
            self.can.record(now - last - self.inner_period)

    def can_paused(self) -> None:
        """No frame is due (a silence fault): the next gap is not lateness."""
        self._last_can = None

    def nmea_sent(self, lateness_s: float) -> None:
        self.nmea.record(lateness_s)

    def verdict(self) -> tuple[bool, str]:
        """(valid, why not): see the module docstring."""
        why = []
        if self.can.late:
            why.append(f"{self.can.late} encoder cycle(s) later than "
                       f"{1e3 * self.max_late:g} ms (worst {1e3 * self.can.worst:.1f} ms)")
        if self.nmea.late:
            why.append(f"{self.nmea.late} GNSS epoch(s) later than "
                       f"{1e3 * self.max_late:g} ms (worst {1e3 * self.nmea.worst:.1f} ms)")
        share = self.plant.late / self.plant.n if self.plant.n else 0.0
        if share > self.late_share:
            why.append(f"{100 * share:.1f} % of plant steps more than "
                       f"{1e3 * self.inner_period:g} ms behind (allowed "
                       f"{100 * self.late_share:g} %)")
        return (not why), "; ".join(why)

    def report(self) -> dict[str, Any]:
        """For the bench's end line, metrics.json and the report."""
        valid, why = self.verdict()
        return {"valid": valid, "reason": f"bench lost real time: {why}" if why else "",
                "plant": self.plant.summary(), "can": self.can.summary(),
                "nmea": self.nmea.summary()}
