"""The encoder card's own cycle, for the bench: latch times on the card's clock.

A real counter card latches its counters on its own crystal, not on the loop's ticks, so
its samples reach the loop at any phase of a tick and, with the two clocks a little
apart, a tick now and then finds no new sample or two (docs/realtime.md). With
``sim.encoder_rate`` set, the bench's card runs like that: cycle n latches at
``(n + 0.5) / rate`` of plant time (half a cycle off the ticks at equal rates), with the
sprocket angles interpolated linearly between the plant's states around that time (the
error is below a thousandth of a count at the plant's step), and the frames go out at
once, in lockstep between two ticks. ``sim.encoder_rate = 0`` keeps one cycle with each
inner tick, latched at the tick.
"""

from __future__ import annotations

from collections.abc import Callable


class CardClock:
    """Latch times of the card's cycles; ``span`` emits the cycles within one plant step."""

    __slots__ = ("period", "n", "next_t")

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"the card's rate must be > 0 Hz, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self.n = 0
        self.next_t = 0.5 * self.period

    def span(self, t0: float, theta0: tuple[float, float], t1: float,
             theta1: tuple[float, float], emit: Callable[[float, float, float], None]) -> int:
        """Call ``emit(t, theta_l, theta_r)`` for each cycle latched in (t0, t1], the angles
        interpolated between (t0, theta0) and (t1, theta1); returns how many."""
        k = 0
        h = t1 - t0
        while self.next_t <= t1:
            t = self.next_t
            u = (t - t0) / h if h > 0.0 else 1.0
            u = 0.0 if u < 0.0 else u  # a cycle due before this step: latched at its start
            emit(t, theta0[0] + u * (theta1[0] - theta0[0]),
                 theta0[1] + u * (theta1[1] - theta0[1]))
            self.n += 1
            self.next_t = (self.n + 0.5) * self.period
            k += 1
        return k
