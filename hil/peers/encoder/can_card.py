"""Emulator of the CAN encoder counter card, for tests and the HIL bench.

Frames follow ``firmware/data/tmr_can.dbc`` (see ``tmrctl.firmware.devices.encoder.can_card``).
Counts are computed from the wheel angles given at send time, never accumulated per
tick, so a publisher that stalls and catches up still sends the right counts
(platform.md: ``send_periodic`` bursts after a stall).

Run on its own for the bench or a cross-process test::

    python -m tmrctl.hil.peers.encoder.can_card --interface udp_multicast \
        --channel 239.74.163.2 --port 43200 --rate 500 --duration 2 --speed-left 1.0
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import can

from tmrctl.firmware.devices.encoder.can_card import (
    CARD_RESET,
    COUNTS_FRAME,
    GYRO_FRAME,
    STATUS_FRAME,
    YAW_RATE_SCALE,
    crc8_j1850,
    dbc_ids,
)
from tmrctl.firmware.devices.encoder.frames import frame_writer, open_bus

_M32 = 0xFFFFFFFF
_KINDS = ("counts", "status", "gyro")
RESET_FLAG_S = 1.0  # the card raises CardReset for this long after a restart


def _s32(v: int) -> int:
    return v - 0x100000000 if v & 0x80000000 else v


class EncoderCardEmulator:
    """Publishes ENCODER_COUNTS, ENCODER_STATUS and GYRO frames like the real card.

    ``counts_offset`` (int or (left, right)) is added to the counts, e.g. ``2**32 - 100``
    to start just below the 32-bit wrap; ``time_offset_us`` likewise shifts the card clock.
    Fault hooks: ``silence`` (attribute; the card keeps counting but sends nothing),
    ``drop_next(n, which)``, ``duplicate_next(n)``, ``reset_card()`` and the ``status``
    attribute (fault bits sent in every ENCODER_STATUS).
    """

    def __init__(
        self,
        bus: can.BusABC | None = None,
        *,
        interface: str | None = None,
        channel: str | int | None = None,
        bus_kwargs: Mapping[str, Any] | None = None,
        counts_per_rev: int = 8192,
        ids: Mapping[str, int] | None = None,
        counts_offset: int | tuple[int, int] = 0,
        time_offset_us: int = 0,
        sign_l: int = 1,
        sign_r: int = 1,
        temperature_c: int = 35,
    ) -> None:
        if bus is None:
            if interface is None:
                raise ValueError("EncoderCardEmulator needs a bus or an interface")
            # udp_multicast: no FD, confined to this machine (can_frames.open_bus)
            bus = open_bus(interface, channel, bus_kwargs)
            self._owns_bus = True
        else:
            self._owns_bus = False
        self.bus = bus
        self.writer = frame_writer(bus)
        self.counts_per_rev = counts_per_rev
        merged = dict(dbc_ids())
        merged.update(ids or {})
        self.ids = merged
        if isinstance(counts_offset, int):
            counts_offset = (counts_offset, counts_offset)
        self.offset_l, self.offset_r = counts_offset
        self.time_offset_us = time_offset_us
        self.sign_l = sign_l
        self.sign_r = sign_r
        self.temperature_c = temperature_c
        self.status = 0
        self.silence = False
        self.seq = 0
        self.gyro_seq = 0
        self.cycles = 0
        self.frames_sent = 0
        self.send_errors = 0
        self.last_error = ""
        self._drop = dict.fromkeys(_KINDS, 0)
        self._duplicate = 0
        self._reset_pending = False
        self._reset_until = -math.inf

    # ------------------------------------------------------------------ faults
    def drop_next(self, n: int, which: str | None = None) -> None:
        """Lose the next ``n`` cycles on the wire (or only their ``which`` frame)."""
        if which is not None and which not in _KINDS:
            raise ValueError(f"which must be one of {_KINDS} or None, got {which!r}")
        for kind in (which,) if which else _KINDS:
            self._drop[kind] += n

    def duplicate_next(self, n: int) -> None:
        """Send each of the next ``n`` cycles twice (identical frames, same Seq)."""
        self._duplicate += n

    def reset_card(self) -> None:
        """Restart the card at the next publish: counters and clock restart at zero."""
        self._reset_pending = True

    # ------------------------------------------------------------------ frames
    def counts_for(self, theta_l: float, theta_r: float) -> tuple[int, int]:
        """The raw uint32 counter values the card holds at these wheel angles (rad)."""
        k = self.counts_per_rev / math.tau
        return (
            (round(self.sign_l * theta_l * k) + self.offset_l) & _M32,
            (round(self.sign_r * theta_r * k) + self.offset_r) & _M32,
        )

    def timestamp_for(self, t: float) -> int:
        """The raw uint32 card clock (us) at time ``t`` (s)."""
        return (round(t * 1e6) + self.time_offset_us) & _M32

    def payloads_for(
        self, t: float, theta_l: float, theta_r: float, gyro_rate: float | None = None
    ) -> list[tuple[int, bytes]]:
        """(id, data) of the frames of one cycle with the current Seq (no advance)."""
        raw_l, raw_r = self.counts_for(theta_l, theta_r)
        ts = self.timestamp_for(t)
        counts = COUNTS_FRAME.pack(_s32(raw_l), _s32(raw_r))
        status = self.status | (CARD_RESET if t < self._reset_until else 0)
        status_data = STATUS_FRAME.pack(
            ts, self.seq, status & 0xFF, crc8_j1850(counts), self.temperature_c
        )
        frames = [(self.ids["counts"], counts), (self.ids["status"], status_data)]
        if gyro_rate is not None:
            rate = max(-(2**31), min(2**31 - 1, round(gyro_rate / YAW_RATE_SCALE)))
            word = (self.gyro_seq << 24) | (ts & 0xFFFFFF)
            frames.append((self.ids["gyro"], GYRO_FRAME.pack(rate, word)))
        return frames

    def publish(
        self, t: float, theta_l: float, theta_r: float, gyro_rate: float | None = None
    ) -> int:
        """Send one cycle latched at time ``t`` (s) and wheel angles (rad); frames sent."""
        if self._reset_pending:
            self._reset_pending = False
            k = self.counts_per_rev / math.tau
            self.offset_l = -round(self.sign_l * theta_l * k)
            self.offset_r = -round(self.sign_r * theta_r * k)
            self.time_offset_us = -round(t * 1e6)
            self._reset_until = t + RESET_FLAG_S
            self.seq = 0
            self.gyro_seq = 0
        frames = self.payloads_for(t, theta_l, theta_r, gyro_rate)
        self.seq = (self.seq + 1) & 0xFF
        if gyro_rate is not None:
            self.gyro_seq = (self.gyro_seq + 1) & 0xFF
        self.cycles += 1
        kept = []
        for kind, frame in zip(_KINDS, frames, strict=False):
            if self._drop[kind] > 0:
                self._drop[kind] -= 1
            else:
                kept.append(frame)
        if self.silence:
            return 0
        if self._duplicate > 0:
            self._duplicate -= 1
            kept = kept + kept
        sent = 0
        send = self.writer.send
        for fid, data in kept:
            try:
                send(fid, data)
                sent += 1
            except Exception as exc:  # noqa: BLE001 - count and go on, like the card
                self.send_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
        self.frames_sent += sent
        return sent

    # ------------------------------------------------------------------ bench
    def run_periodic(
        self,
        rate_hz: float,
        source: Callable[[float], Sequence[float | None]],
        clock: Callable[[], float] = time.monotonic,
    ) -> PeriodicPublisher:
        """Start a thread publishing ``source(t)`` -> (theta_l, theta_r[, gyro_rate])."""
        pub = PeriodicPublisher(self, rate_hz, source, clock)
        pub.start()
        return pub

    def close(self) -> None:
        """Shut down the bus if this emulator opened it."""
        if self._owns_bus:
            self.bus.shutdown()


class PeriodicPublisher(threading.Thread):
    """Calls ``emulator.publish`` at a fixed rate; late ticks are skipped, not bursted.

    Each tick reads ``clock()`` and publishes ``source(t)`` for that very ``t``.
    """

    def __init__(
        self,
        emulator: EncoderCardEmulator,
        rate_hz: float,
        source: Callable[[float], Sequence[float | None]],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(name="encoder-card-emulator", daemon=True)
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.emulator = emulator
        self.period = 1.0 / rate_hz
        self.source = source
        self.clock = clock
        self.ticks = 0
        self.skipped = 0
        self.errors = 0
        self.last_error = ""
        self._stop_event = threading.Event()

    def run(self) -> None:
        """Publish until stop() is called."""
        deadline = self.clock()
        while not self._stop_event.is_set():
            t = self.clock()
            try:
                self.emulator.publish(t, *self.source(t))
            except Exception as exc:  # noqa: BLE001 - the bench keeps running
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            self.ticks += 1
            deadline += self.period
            now = self.clock()
            if now - deadline > self.period:  # stalled: skip the missed ticks
                missed = int((now - deadline) / self.period)
                self.skipped += missed
                deadline += missed * self.period
            delay = deadline - now
            if delay > 0:
                self._stop_event.wait(delay)

    def stop(self, timeout: float = 1.0) -> None:
        """Stop the thread and wait for it."""
        self._stop_event.set()
        self.join(timeout)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: publish constant wheel speeds for a while, print a JSON summary."""
    ap = argparse.ArgumentParser(description="Emulate the CAN encoder counter card.")
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default="239.74.163.2")
    ap.add_argument("--port", type=int, default=None, help="udp_multicast port")
    ap.add_argument("--rate", type=float, default=500.0, help="cycles per second")
    ap.add_argument("--duration", type=float, default=2.0, help="seconds")
    ap.add_argument("--speed-left", type=float, default=1.0, help="rad/s")
    ap.add_argument("--speed-right", type=float, default=1.0, help="rad/s")
    ap.add_argument("--gyro", type=float, default=None, help="yaw rate to send, rad/s")
    ap.add_argument("--counts-offset", type=int, default=0)
    args = ap.parse_args(argv)
    kwargs = {} if args.port is None else {"port": args.port}
    emu = EncoderCardEmulator(
        interface=args.interface,
        channel=args.channel,
        bus_kwargs=kwargs,
        counts_offset=args.counts_offset,
    )
    t0 = time.monotonic()

    def elapsed() -> float:
        return time.monotonic() - t0

    def source(e: float) -> tuple[float, float, float | None]:
        return args.speed_left * e, args.speed_right * e, args.gyro

    # Card time = elapsed time, so a reader can check theta = speed * card_time.
    pub = PeriodicPublisher(emu, args.rate, source, elapsed)
    pub.start()
    time.sleep(args.duration)
    pub.stop()
    emu.close()
    summary = {
        "cycles": emu.cycles,
        "frames_sent": emu.frames_sent,
        "send_errors": emu.send_errors,
        "skipped": pub.skipped,
        "source_errors": pub.errors,
    }
    print(json.dumps(summary), flush=True)
    return 0 if emu.send_errors == 0 and pub.errors == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
