"""RTCM3 framing: a byte stream (NTRIP caster, radio) -> CRC-checked frames.

A frame is 0xD3, 6 reserved bits (zero) + a 10-bit payload length, the payload, and a
CRC-24Q over header and payload. :class:`Rtcm3Framer` is incremental (any chunking) and
linear in its input: a frame whose CRC fails is dropped with its whole claimed span, so
every byte is checksummed at most once however the stream is crafted; bytes before a
0xD3 are skipped. Counters: ``frames``, ``corrupt`` (CRC failures), ``junk_bytes``.

The CRC is the GNSS adapter's table-driven one (pyrtcm's ``calc_crc24q`` is bit by
bit, ~1.3 us a byte), checked against pyrtcm's at import. The receiver's own port is
framed by ``gnss.NmeaParser`` (mixed NMEA/UBX/RTCM3); this framer is for a pure RTCM3
stream (the NTRIP client, the bench receiver's input).
"""

from __future__ import annotations

from pyrtcm import calc_crc24q

from tmrctl.firmware.devices.gnss.receiver import crc24q  # the one table-driven CRC-24Q

PREAMBLE = 0xD3
MAX_PAYLOAD = 1023
assert crc24q(b"\xd3\x00\x13tmrctl") == calc_crc24q(b"\xd3\x00\x13tmrctl")


def frame(payload: bytes) -> bytes:
    """Wrap a payload (at most 1023 bytes) as an RTCM3 frame with its CRC."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"RTCM3 payload of {len(payload)} bytes (max {MAX_PAYLOAD})")
    body = bytes((PREAMBLE, len(payload) >> 8, len(payload) & 0xFF)) + payload
    return body + crc24q(body).to_bytes(3, "big")


def message_type(frame_bytes: bytes) -> int:
    """DF002 of a frame (its first 12 payload bits); 0 for an empty payload."""
    if len(frame_bytes) < 8:
        return 0
    return (frame_bytes[3] << 4) | (frame_bytes[4] >> 4)


def station_id(frame_bytes: bytes) -> int | None:
    """DF003 (reference station ID, the 12 bits after the type); None if too short."""
    if len(frame_bytes) < 9:
        return None
    return ((frame_bytes[4] & 0x0F) << 8) | frame_bytes[5]


class Rtcm3Framer:
    """Incremental RTCM3 framer; ``feed(data)`` returns the good frames completed."""

    def __init__(self, max_buffer: int = 8192) -> None:
        self._buf = bytearray()
        self.max_buffer = max_buffer
        self.frames = 0
        self.corrupt = 0
        self.junk_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        out: list[bytes] = []
        buf = self._buf
        buf += data
        i, n = 0, len(buf)
        while i < n:
            if buf[i] != PREAMBLE:
                j = buf.find(PREAMBLE, i)
                j = n if j < 0 else j
                self.junk_bytes += j - i
                i = j
                continue
            if n - i < 3:
                break
            if buf[i + 1] & 0xFC:  # reserved bits set: not a frame start
                self.junk_bytes += 1
                i += 1
                continue
            length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
            end = i + 6 + length
            if end > n:
                break
            if crc24q(memoryview(buf)[i:end]) == 0:
                self.frames += 1
                out.append(bytes(buf[i:end]))
            else:
                self.corrupt += 1
            i = end
        del buf[:i]
        if len(buf) > self.max_buffer:  # cannot happen with 1029-byte frames; defence
            self.junk_bytes += len(buf)
            buf.clear()
        return out
