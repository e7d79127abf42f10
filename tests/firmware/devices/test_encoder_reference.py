"""The card's per-frame decoding against a plain reference model (issue 14).

``EncoderCard._on_frame`` / ``_on_status`` / ``_implausible`` were tightened for the
tick's cost (our ids checked first, the CRC and the signed steps inline, the budget's
rate precomputed). ``ReferenceCard`` keeps the straightforward decoding as it was; both
are fed the same frame sequences (real cycles, forged and corrupt ones, foreign ids,
flag bits, bad lengths, duplicates, card resets, clock jumps, gyro frames) and must end
every frame in the same state: the same counters, refusals by reason and the same floats.
"""

from __future__ import annotations

import math
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tmrctl.firmware.devices.encoder.can_card import (
    BUDGET_S,
    CARD_RESET,
    COUNTS_FRAME,
    LEFT_QUAD_ERROR,
    RIGHT_QUAD_ERROR,
    STATUS_FRAME,
    EncoderCard,
    crc8_j1850,
)
from tmrctl.firmware.devices.encoder.frames import (
    BAD_FRAME,
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
)

VMAX = 25.0


def _signed32(d: int) -> int:
    d &= 0xFFFFFFFF
    return d - 0x100000000 if d & 0x80000000 else d


class ReferenceCard(EncoderCard):
    """The decoding before issue 14's rework, verbatim in its logic."""

    def _on_frame(self, can_id: int, data: bytes, now: float) -> None:
        tap = self.raw_tap
        if tap is not None:
            tap.append((can_id & 0x1FFFFFFF, data))
        if can_id == BAD_FRAME:
            self._bad("malformed", now)
            return
        if can_id & CAN_ERR_FLAG:
            self.error_frames += 1
            return
        if can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG):
            self.foreign_frames += 1
            return
        if can_id == self._id_counts:
            kind = 0
        elif can_id == self._id_status:
            kind = 1
        elif can_id == self._id_gyro:
            kind = 2
        else:
            self.foreign_frames += 1
            return
        if len(data) != 8:
            self._bad("malformed", now)
            return
        self.frames += 1
        if kind == 0:
            self._on_counts(data)
        elif kind == 1:
            self._on_status(data, now)
        else:
            self._on_gyro(data, now)

    def _on_status(self, data: bytes, now: float) -> None:
        ts, seq, status, crc, temp = STATUS_FRAME.unpack(data)
        if self._have_status:
            gap = (seq - self.seq) & 0xFF
            if gap == 0 and ts == self._last_status_ts:
                self.duplicates += 1
                self._pending = None
                return
            self.lost += (gap - 1) & 0xFF
        self._have_status = True
        self.seq = seq
        self._last_status_ts = ts
        self.status = status
        self.temperature_c = temp
        if status & (LEFT_QUAD_ERROR | RIGHT_QUAD_ERROR):
            self.quad_errors += 1
        pending, self._pending = self._pending, None
        if pending is None or crc8_j1850(pending) != crc:
            self.unpaired += 1
            return
        raw_l, raw_r = COUNTS_FRAME.unpack(pending)
        reset_now = bool(status & CARD_RESET)
        if not self._have_sample:
            self.count_l = self.sign_l * raw_l
            self.count_r = self.sign_r * raw_r
            self.card_time_us = ts
            self._have_sample = True
            self._budget_t = now
            self._budget = math.inf
        else:
            dts = _signed32(ts - self._raw_ts)
            if reset_now and not self._reset_flag:
                self.card_resets += 1
                self.card_time_us += max(1, round((now - self.arrival) * 1e6))
            else:
                dl = _signed32(raw_l - self.raw_l)
                dr = _signed32(raw_r - self.raw_r)
                why = self._implausible(dts, dl, dr, now)
                if why is None:
                    self.count_l += self.sign_l * dl
                    self.count_r += self.sign_r * dr
                    self.card_time_us += dts
                elif now - self.arrival > self.lost_after_s:
                    self.resyncs += 1
                    self.card_time_us += max(1, round((now - self.arrival) * 1e6))
                else:
                    self._bad(why, now)
                    return
        self._reset_flag = reset_now
        self.raw_l = raw_l
        self.raw_r = raw_r
        self._raw_ts = ts
        cpr = self.counts_per_rev
        self.theta_l = math.tau * self.count_l / cpr
        self.theta_r = math.tau * self.count_r / cpr
        self.card_time = self.card_time_us * 1e-6
        self.arrival = now
        self.samples += 1

    def _implausible(self, dts: int, dl: int, dr: int, now: float) -> str | None:
        if dts < 0:
            return "time_backwards"
        k = self._max_counts_per_us
        if k is None:
            return None
        step = max(dl, -dl, dr, -dr)
        if step > k * dts + 2.0:
            return "speed"
        rate = k * 1e6
        budget = min(rate * BUDGET_S, self._budget + (now - self._budget_t) * rate)
        self._budget_t = now
        if step > budget + 2.0:
            self._budget = budget
            return "speed"
        self._budget = budget - step
        return None


STATE = ("count_l", "count_r", "raw_l", "raw_r", "theta_l", "theta_r", "card_time_us",
         "card_time", "arrival", "seq", "status", "temperature_c", "frames", "samples",
         "lost", "duplicates", "unpaired", "bad_frames", "foreign_frames", "error_frames",
         "quad_errors", "card_resets", "resyncs", "bad_bursts", "bad_by_reason", "_budget",
         "_budget_t", "_pending", "_distrust_until", "_have_sample", "_have_status",
         "_raw_ts", "_last_status_ts", "_reset_flag", "yaw_rate", "gyro_time_us",
         "gyro_frames", "gyro_lost", "gyro_duplicates")


def snapshot(card: EncoderCard) -> list[object]:
    """The state, floats as their bits (NaN, -0.0 and all)."""
    out: list[object] = []
    for name in STATE:
        v = getattr(card, name)
        out.append(struct.pack("<d", v) if isinstance(v, float) else
                   dict(v) if isinstance(v, dict) else v)
    return out


def _cycle(ts: int, seq: int, left: int, right: int, status: int, crc_ok: bool
           ) -> list[tuple[int, bytes]]:
    counts = COUNTS_FRAME.pack(left, right)
    crc = crc8_j1850(counts) ^ (0 if crc_ok else 0x5A)
    return [(0x181, counts), (0x182, STATUS_FRAME.pack(ts, seq, status, crc, 30))]


_i32 = st.integers(-(2**31), 2**31 - 1)
_item = st.one_of(
    # a plausible cycle after the previous one: small steps (moves the counters)
    st.tuples(st.just("step"), st.integers(500, 4000), st.integers(-300, 300),
              st.integers(-300, 300), st.sampled_from([0, 0, 0, CARD_RESET, 0x04, 0x01]),
              st.booleans(), st.integers(0, 3)),
    # any cycle at all (forged: huge steps, clock jumps back)
    st.builds(_cycle, st.integers(0, 2**32 - 1), st.integers(0, 255), _i32, _i32,
              st.sampled_from([0, CARD_RESET, 0x08]), st.booleans()),
    # any frame: ours with any payload, foreign ids, flag bits, a bad datagram
    st.tuples(st.sampled_from([0x181, 0x182, 0x183, 0x184, 0x181 | CAN_EFF_FLAG,
                               0x182 | CAN_RTR_FLAG, 0x182 | CAN_ERR_FLAG, BAD_FRAME]),
              st.binary(max_size=9)),
    st.just("repeat"),  # the last frame again (a duplicate on the bus)
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_item, max_size=40), st.lists(st.floats(0.0, 0.7), min_size=1, max_size=20),
       st.sampled_from([VMAX, None]))
def test_property_card_decodes_as_the_reference(items, gaps, vmax):
    new = EncoderCard(interface="virtual", channel="unused", max_wheel_speed=vmax)
    ref = ReferenceCard(interface="virtual", channel="unused", max_wheel_speed=vmax)
    now, ts, seq, left, right = 1.0, 1000, 0, 0, 0
    last: tuple[int, bytes] = (0x181, bytes(8))
    for i, item in enumerate(items):
        now += gaps[i % len(gaps)]
        if item == "repeat":
            frames = [last]
        elif isinstance(item, tuple) and item[0] == "step":
            _, dts, dl, dr, status, crc_ok, dseq = item
            ts, seq = (ts + dts) & 0xFFFFFFFF, (seq + dseq) & 0xFF
            left, right = _signed32(left + dl), _signed32(right + dr)
            frames = _cycle(ts, seq, left, right, status, crc_ok)
        elif isinstance(item, list):
            frames = item
        else:
            frames = [item]
        for fid, data in frames:
            new._on_frame(fid, data, now)
            ref._on_frame(fid, data, now)
            assert snapshot(new) == snapshot(ref), (i, fid, data)
            last = (fid, data)
    assert new.bad_frames == sum(new.bad_by_reason.values())
