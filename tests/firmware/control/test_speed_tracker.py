"""WheelSpeedTracker fed by a card on its own clock (docs/realtime.md)."""

from __future__ import annotations

import math
import random

from tmrctl.firmware.control.estimator import WheelSpeedTracker

CPR = 8192
Q = math.tau / CPR
W = 12.0  # rad/s, about the figure-8's sprocket speed


def card_run(seed: int, by_card: bool) -> list[float]:
    """A card at 490 Hz read by a 500 Hz loop whose ticks jitter by 0.2 ms: some ticks
    find no new sample, some two. Returns the speed estimates after the settling."""
    rng = random.Random(seed)
    trk = WheelSpeedTracker(150.0)
    period, dt = 1.0 / 490.0, 0.002
    n_card = 0
    t_taken = None
    out = []
    for k in range(3000):
        t_tick = k * dt + rng.uniform(-1e-4, 1e-4)
        while (n_card + 1) * period <= t_tick:  # cycles latched before this tick
            n_card += 1
        t_card = n_card * period
        theta = Q * math.floor(W * t_card / Q)  # the counter: whole counts
        step = math.nan if t_taken is None else round((t_card - t_taken) * 1e6) * 1e-6
        t_taken = t_card
        w = trk.update(dt, theta, step if by_card else math.nan)
        if k >= 1000:
            out.append(w)
    return out


def rms_error(ws: list[float]) -> float:
    return math.sqrt(sum((w - W) ** 2 for w in ws) / len(ws))


def test_the_card_clock_removes_the_tick_hopping():
    for seed in (1, 2):
        by_tick, by_card = rms_error(card_run(seed, False)), rms_error(card_run(seed, True))
        # by the tick: the hopping ticks are steps of 100 % of the speed (0.57 rad/s
        # RMS here); by the card what is left is the counts' quantisation (one count in
        # 2 ms is 0.38 rad/s, filtered by the loop: 0.02 rad/s RMS)
        assert by_tick > 0.3
        assert by_card < 0.1 * by_tick


def test_equal_steps_give_the_nominal_dt_result_bit_for_bit():
    """A card latched with each tick (lockstep, the simulator) gives what dt gave."""
    a, b = WheelSpeedTracker(150.0), WheelSpeedTracker(150.0)
    for k in range(500):
        theta = 0.37 * k * 0.002 + 0.001 * math.sin(k)
        assert a.update(0.002, theta) == b.update(0.002, theta, 2000 * 1e-6)


def test_no_new_sample_holds_the_estimate():
    trk = WheelSpeedTracker(150.0)
    for k in range(400):
        trk.update(0.002, W * k * 0.002, 0.002)
    w = trk.w
    assert abs(w - W) < 1e-6
    assert trk.update(0.002, W * 399 * 0.002, 0.0) == w  # held, not decelerated
    # the next sample two cycles on: no false error from the longer step
    assert abs(trk.update(0.002, W * 401 * 0.002, 0.004) - W) < 1e-6
