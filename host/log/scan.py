"""A fast streaming scan of MCAP logs, for the replay and report tools.

Why not mcap's own reader: it goes through mcap's pure-Python record parser, which parses
every message record and every message-index entry field by field.
On a 10-minute 500 Hz log (720k messages, 97 MB) it took 5.2 s just to iterate, 10 s with
JSON decoding, on this VM. This scan walks the file's top-level records itself, skips
message indexes with a seek, decompresses each chunk once and slices the message records
out of it with one ``struct.unpack_from`` each (0.8 s for the same file). JSON is decoded
only for the topics asked for, with ``orjson`` when it is installed (3 us per tick
message against 26 us for ``json``).

Semantics are those of ``mcaplog.iter_messages`` (which is a thin layer over this scan):
file order, ``start <= t < end``, memory bounded by one chunk, a file cut off by a crash
read up to its last complete chunk and a ``TruncatedLogWarning`` issued (a chunk whose
CRC or decompression fails counts as the damage; so does a summary section cut off after
the last message, though nothing is lost then). Chunks outside the time window are
skipped undecompressed when the file has a summary section (so every channel is known
without reading them).

Record layouts: MCAP specification, records Header 0x01 ... DataEnd 0x0F.
"""

from __future__ import annotations

import json
import os
import struct
import warnings
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

try:  # optional: 8x faster JSON decoding; same results
    import orjson

    loads: Callable[[bytes], Any] = orjson.loads
    JSON_DECODER = "orjson"
except ImportError:  # pragma: no cover - depends on the environment
    loads = json.loads
    JSON_DECODER = "json"

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_METADATA, _OP_DATA_END, _OP_STATISTICS = 0x0C, 0x0F, 0x0B
_OP_MESSAGE_INDEX = 0x07
_IDX = struct.Struct("<QQ")  # message index entry: log time, offset in the chunk
_REC = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
MAX_RECORD = 1 << 31  # a length beyond this is damage, not data
MAGIC = b"\x89MCAP0\r\n"


class TruncatedLogWarning(UserWarning):
    """A log ended before its footer (its writer was killed); read up to the damage."""


class NotMcapError(ValueError):
    """The file is not an MCAP file at all."""


class _Cut(Exception):
    """The file ends (or is damaged) inside a record."""


@dataclass
class Channel:
    """One channel of one file."""

    topic: str
    schema: str
    encoding: str


@dataclass
class ScanStats:
    """What a scan saw, filled in as it goes (complete once the iterator is exhausted)."""

    counts: dict[str, int] = field(default_factory=dict)  # messages per topic in the window
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    first_ns: int | None = None  # first / last message time in the window
    last_ns: int | None = None
    log_first_ns: int | None = None  # first message time of the whole log
    chunks: int = 0
    chunks_skipped: int = 0
    truncated: list[str] = field(default_factory=list)  # one line per damaged file
    bad_json: int = 0


def _str(buf: bytes | memoryview, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    end = off + 4 + n
    if end > len(buf):
        raise _Cut("string past the end of its record")
    return bytes(buf[off + 4 : end]).decode("utf-8", "replace"), end


def _str_map(buf: bytes | memoryview, off: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    out: dict[str, str] = {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out, end


def _read(f: IO[bytes], n: int) -> bytes:
    data = f.read(n)
    if len(data) < n:
        raise _Cut(f"file ends {n - len(data)} bytes into a record")
    return data


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise _Cut(f"unsupported chunk compression {compression!r}")


def check_mcap(path: str | os.PathLike) -> bool:
    """True if ``path`` starts like an MCAP file; False if it is empty or cut inside the
    magic. Raises NotMcapError otherwise, OSError if it cannot be read."""
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head == MAGIC:
        return True
    if MAGIC.startswith(head):
        return False
    raise NotMcapError(f"{path}: not an MCAP file (it starts with {head[:8]!r})")


def _footer(f: IO[bytes]) -> tuple[int, bytes] | None:
    """``(file size, footer record + closing magic)`` if the file ends with them, else
    None (moves the file position)."""
    f.seek(0, os.SEEK_END)
    size = f.tell()
    if size < 2 * len(MAGIC) + _FOOTER_LEN:
        return None
    f.seek(size - len(MAGIC) - _FOOTER_LEN)
    tail = f.read(_FOOTER_LEN + len(MAGIC))
    if tail[-len(MAGIC):] != MAGIC or tail[0] != _OP_FOOTER:
        return None
    return size, tail


def read_summary_channels(f: IO[bytes]) -> dict[int, Channel] | None:
    """All channels of a finished file from its summary section, or None (no footer, no
    summary, or damage): then chunks cannot be skipped without reading them."""
    try:
        found = _footer(f)
        if found is None:
            return None
        size, tail = found
        (summary_start,) = _U64.unpack_from(tail, 9)
        if summary_start == 0 or summary_start >= size:
            return None
        f.seek(summary_start)
        body = f.read(size - len(MAGIC) - _FOOTER_LEN - summary_start)
        schemas: dict[int, str] = {}
        raw: dict[int, tuple[int, str, str]] = {}
        off = 0
        while off + 9 <= len(body):
            op, n = _REC.unpack_from(body, off)
            rec = memoryview(body)[off + 9 : off + 9 + n]
            if op == _OP_SCHEMA:
                (sid,) = _U16.unpack_from(rec, 0)
                schemas[sid] = _str(rec, 2)[0]
            elif op == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", rec, 0)
                topic, o = _str(rec, 4)
                enc, _ = _str(rec, o)
                raw[cid] = (sid, topic, enc)
            off += 9 + n
        if not raw:
            return None
        return {cid: Channel(topic, schemas.get(sid, ""), enc) for cid, (sid, topic, enc)
                in raw.items()}
    except (OSError, struct.error, _Cut, UnicodeDecodeError):
        return None
    finally:
        f.seek(0)


def scan(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    stats: ScanStats | None = None,
    decode: bool = True,
) -> Iterator[tuple[str, str, int, Any]]:
    """Yield ``(topic, schema, log_time_ns, message)`` for the wanted topics (all if
    ``topics`` is None) with ``start_ns <= t < end_ns``, in file order, over one file or a
    list of segments. ``message`` is the decoded JSON (a message that is not valid JSON
    is skipped and counted in ``stats.bad_json``) or, with ``decode=False``, the raw
    bytes. ``stats``
    (optional) collects counts of every topic in the window, schemas, metadata and
    damage as the scan goes. Raises NotMcapError for a file that is not MCAP."""
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    st = stats if stats is not None else ScanStats()
    wanted = None if topics is None else set(topics)
    for p in paths:
        yield from _scan_file(Path(p), wanted, start_ns, end_ns, st, decode)


def _scan_file(path: Path, wanted: set[str] | None, start_ns: int | None,
               end_ns: int | None, st: ScanStats, decode: bool
               ) -> Iterator[tuple[str, str, int, Any]]:
    if not check_mcap(path):
        st.truncated.append(f"{path}: empty or cut before its header; nothing to read")
        return
    lo = -1 if start_ns is None else start_ns
    hi = 1 << 64 if end_ns is None else end_ns
    with open(path, "rb") as f:
        summary = read_summary_channels(f) if (start_ns is not None or end_ns is not None) \
            else None
        channels: dict[int, Channel] = dict(summary or {})
        schemas: dict[int, str] = {}
        # per channel id: (topic, schema, wanted?) for the hot loop
        lookup: dict[int, tuple[str, str, bool]] = {}

        def register(cid: int, ch: Channel) -> None:
            channels[cid] = ch
            lookup[cid] = (ch.topic, ch.schema, wanted is None or ch.topic in wanted)
            st.schemas.setdefault(ch.topic, ch.schema)
            st.encodings.setdefault(ch.topic, ch.encoding)

        for cid, ch in channels.items():
            register(cid, ch)
        f.seek(len(MAGIC))
        try:
            while True:
                op, n = _record_header(f)
                if op == _OP_CHUNK:
                    fixed = _read(f, _CHUNK.size)
                    c_start, c_end, usize, crc, clen = _CHUNK.unpack(fixed)
                    if summary is not None and (c_end < lo or c_start >= hi):
                        f.seek(n - _CHUNK.size, os.SEEK_CUR)  # outside the window
                        st.chunks_skipped += 1
                        if st.log_first_ns is None or c_start < st.log_first_ns:
                            st.log_first_ns = c_start
                        continue
                    data = _chunk_records(_read(f, n - _CHUNK.size), usize, crc, clen)
                    st.chunks += 1
                    yield from _chunk_messages(data, lookup, channels, schemas, register,
                                               lo, hi, st, decode)
                elif op == _OP_MESSAGE:
                    body = _read(f, n)
                    one = _REC.pack(_OP_MESSAGE, n) + body
                    yield from _chunk_messages(one, lookup, channels, schemas, register,
                                               lo, hi, st, decode)
                elif op in (_OP_SCHEMA, _OP_CHANNEL):
                    body = _read(f, n)
                    one = _REC.pack(op, n) + body
                    for _ in _chunk_messages(one, lookup, channels, schemas, register,
                                             lo, hi, st, decode):
                        pass
                elif op == _OP_METADATA:
                    body = _read(f, n)
                    name, o = _str(body, 0)
                    st.metadata[name] = _str_map(body, o)[0]
                elif op in (_OP_DATA_END, _OP_FOOTER):
                    if op == _OP_DATA_END and _footer(f) is None:
                        msg = (f"{path}: log cut off inside its summary section (after "
                               "the last message; every message was read)")
                        st.truncated.append(msg)
                        warnings.warn(msg, TruncatedLogWarning, stacklevel=2)
                    return
                else:  # header, message indexes, attachments ...: skip
                    f.seek(n, os.SEEK_CUR)
        except (_Cut, struct.error, UnicodeDecodeError) as exc:
            msg = (f"{path}: log cut off or damaged ({exc}); read up to its last complete "
                   "chunk, the rest is lost")
            st.truncated.append(msg)
            warnings.warn(msg, TruncatedLogWarning, stacklevel=2)


def scan_indexed(paths: str | os.PathLike | Iterable[str | os.PathLike],
                 topics: Iterable[str], stats: ScanStats | None = None
                 ) -> Iterator[tuple[str, str, int, Any]]:
    """``scan`` of a few topics, whole files, decoded: in finished files through their
    message indexes, so that only the wanted messages are sliced out of each chunk
    instead of every record being walked (a tick log holds some seven records per
    tick). Same messages in the same order as ``scan``. A file without a summary, whose
    indexes do not account for every message its statistics count, or with records
    outside chunks, is scanned the ordinary way. ``stats``: bad_json, chunks and
    truncated are kept (the counts per topic only on the ordinary way)."""
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    st = stats if stats is not None else ScanStats()
    wanted = set(topics)
    for p in paths:
        path = Path(p)
        plan = _index_plan(path, wanted)
        if plan is None:
            yield from _scan_file(path, wanted, None, None, st, True)
        else:
            yield from _indexed_messages(path, plan, st)


_Plan = tuple[dict[int, tuple[str, str]], list[tuple[int, int, list[tuple[int, int]]]]]


def _index_plan(path: Path, wanted: set[str]) -> _Plan | None:
    """The wanted channels and, per chunk, where its body and the wanted channels'
    message indexes are; None when the indexes cannot be trusted to find every message
    (see scan_indexed)."""
    if not check_mcap(path):
        return None
    with open(path, "rb") as f:
        channels = read_summary_channels(f)
        counts = _summary_message_counts(f)
        if not channels or counts is None:
            return None
        want = {cid: (ch.topic, ch.schema) for cid, ch in channels.items()
                if ch.topic in wanted}
        found = dict.fromkeys(want, 0)
        chunks: list[tuple[int, int, list[tuple[int, int]]]] = []
        indexed = True  # every chunk followed by at least one message index
        try:
            f.seek(len(MAGIC))
            while True:
                op, n = _record_header(f)
                pos = f.tell()
                if op == _OP_CHUNK:
                    if not indexed:
                        return None
                    chunks.append((pos, n, []))
                    indexed = False
                elif op == _OP_MESSAGE_INDEX:
                    if not chunks:
                        return None
                    indexed = True
                    cid, size = struct.unpack("<HI", _read(f, 6))
                    if cid in want:
                        chunks[-1][2].append((pos, n))
                        found[cid] += size // _IDX.size
                elif op == _OP_DATA_END:
                    break
                elif op not in (_OP_HEADER, _OP_METADATA):
                    return None  # messages, schemas or channels outside chunks
                f.seek(pos + n)
        except (_Cut, struct.error):
            return None
    if not indexed or any(found[cid] != counts.get(cid, 0) for cid in want):
        return None
    return want, chunks


def _summary_message_counts(f: IO[bytes]) -> dict[int, int] | None:
    """Messages per channel id from a finished file's Statistics record, or None."""
    try:
        found = _footer(f)
        if found is None:
            return None
        size, tail = found
        (summary_start,) = _U64.unpack_from(tail, 9)
        if summary_start == 0 or summary_start >= size:
            return None
        f.seek(summary_start)
        body = f.read(size - len(MAGIC) - _FOOTER_LEN - summary_start)
        off = 0
        while off + 9 <= len(body):
            op, n = _REC.unpack_from(body, off)
            if op == _OP_STATISTICS:
                # message count u64, schemas u16, channels u32, attachments u32,
                # metadata u32, chunks u32, start u64, end u64, then the map
                at = off + 9 + 8 + 2 + 4 + 4 + 4 + 4 + 8 + 8
                (length,) = _U32.unpack_from(body, at)
                entries = body[at + 4 : at + 4 + length]
                if len(entries) != length or length % 10:
                    return None
                return {cid: k for cid, k in struct.iter_unpack("<HQ", entries)}
            off += 9 + n
        return None
    except (OSError, struct.error):
        return None
    finally:
        f.seek(0)



def _chunk_records(rest: bytes, usize: int, crc: int, clen: int) -> bytes:
    """A chunk's records: its body after the fixed fields (compression name, records
    length, records) decompressed and checked against the chunk's CRC; _Cut if damaged."""
    compression = rest[:clen].decode("ascii", "replace")
    (dlen,) = _U64.unpack_from(rest, clen)
    try:
        data = _decompress(compression, rest[clen + 8 : clen + 8 + dlen], usize)
    except _Cut:
        raise
    except Exception as exc:  # noqa: BLE001 - any codec failure is damage
        raise _Cut(f"chunk does not decompress ({exc})") from None
    if crc and zlib.crc32(data) != crc:
        raise _Cut("chunk CRC mismatch")
    return data

def _indexed_messages(path: Path, plan: _Plan, st: ScanStats
                      ) -> Iterator[tuple[str, str, int, Any]]:
    """The wanted messages of one finished file, chunk by chunk, through the indexes."""
    want, chunks = plan
    rec, msg, dec = _REC.unpack_from, _MSG.unpack_from, loads
    with open(path, "rb") as f:
        try:
            for pos, n, indexes in chunks:
                if not indexes:
                    continue  # nothing wanted in this chunk
                f.seek(pos)
                c_start, c_end, usize, crc, clen = _CHUNK.unpack(_read(f, _CHUNK.size))
                data = _chunk_records(_read(f, n - _CHUNK.size), usize, crc, clen)
                st.chunks += 1
                offsets: list[tuple[int, int]] = []
                for ipos, ilen in indexes:
                    f.seek(ipos)
                    body = _read(f, ilen)
                    cid, size = struct.unpack_from("<HI", body, 0)
                    offsets += [(o, cid) for _t, o in _IDX.iter_unpack(body[6 : 6 + size])]
                offsets.sort()  # file order across the wanted channels
                end = len(data)
                for o, cid in offsets:
                    op, length = rec(data, o)
                    stop = o + 9 + length
                    c, _seq, t, _pub = msg(data, o + 9)
                    if op != _OP_MESSAGE or stop > end or c != cid:
                        raise _Cut("a message index points at no message of its channel")
                    try:
                        value = dec(data[o + 31 : stop])
                    except (ValueError, RecursionError):  # json: too deep
                        st.bad_json += 1
                        continue
                    topic, schema = want[cid]
                    yield topic, schema, t, value
        except (_Cut, struct.error) as exc:
            text = (f"{path}: log cut off or damaged ({exc}); read up to its last complete "
                    "chunk, the rest is lost")
            st.truncated.append(text)
            warnings.warn(text, TruncatedLogWarning, stacklevel=2)


def _chunk_messages(data: bytes, lookup: dict[int, tuple[str, str, bool]],
                    channels: dict[int, Channel], schemas: dict[int, str],
                    register: Callable[[int, Channel], None], lo: int, hi: int,
                    st: ScanStats, decode: bool) -> Iterator[tuple[str, str, int, Any]]:
    """The messages of one decompressed chunk (or one top-level record)."""
    off, end = 0, len(data)
    rec, msg = _REC.unpack_from, _MSG.unpack_from
    counts = st.counts
    dec = loads
    while off < end:
        op, n = rec(data, off)
        body = off + 9
        off = body + n
        if off > end:
            raise _Cut("record past the end of its chunk")
        if op == _OP_MESSAGE:
            cid, _seq, t, _pub = msg(data, body)
            if t < lo or t >= hi:
                continue
            entry = lookup.get(cid)
            if entry is None:
                continue  # a message on a channel never declared: unreadable
            topic, schema, want = entry
            counts[topic] = counts.get(topic, 0) + 1
            if st.first_ns is None or t < st.first_ns:
                st.first_ns = t
            if st.last_ns is None or t > st.last_ns:
                st.last_ns = t
            if st.log_first_ns is None or t < st.log_first_ns:
                st.log_first_ns = t
            if want:
                raw = data[body + 22 : off]
                if decode:
                    try:
                        value = dec(raw)
                    except (ValueError, RecursionError):  # json: too deep
                        st.bad_json += 1
                        continue
                    yield topic, schema, t, value
                else:
                    yield topic, schema, t, raw
        elif op == _OP_SCHEMA:
            (sid,) = _U16.unpack_from(data, body)
            schemas[sid] = _str(data, body + 2)[0]
        elif op == _OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", data, body)
            topic, o = _str(data, body + 4)
            enc, _ = _str(data, o)
            if cid not in channels or channels[cid].topic != topic:
                register(cid, Channel(topic, schemas.get(sid, ""), enc))
        elif op == _OP_METADATA:
            name, o = _str(data, body)
            st.metadata[name] = _str_map(data, o)[0]


def head(path: str | os.PathLike) -> tuple[dict[str, dict[str, str]], int | None]:
    """The metadata records written before the first chunk, and the log time (ns) of the
    first message (None if there is none). Cheap: no chunk is decompressed.

    Every tmrctl writer puts its ``tmrctl.log`` record and the run's configuration there.
    Raises NotMcapError; returns ({}, None) for an empty or cut file."""
    out: dict[str, dict[str, str]] = {}
    if not check_mcap(path):
        return out, None
    with open(path, "rb") as f:
        try:
            return out, _walk_metadata(f, out, stop_at_data=True)
        except (_Cut, struct.error, UnicodeDecodeError):
            return out, None


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """Every metadata record of one log file, name -> {key: value} (a later record of the
    same name wins), walking the records without decompressing a chunk. A file cut off
    by a crash gives what precedes the damage (TruncatedLogWarning); NotMcapError (a
    ValueError) for a file that is not MCAP."""
    out: dict[str, dict[str, str]] = {}
    if not check_mcap(path):
        warnings.warn(f"{path}: empty or cut before its header", TruncatedLogWarning,
                      stacklevel=2)
        return out
    with open(path, "rb") as f:
        try:
            _walk_metadata(f, out, stop_at_data=False)
        except (_Cut, struct.error, UnicodeDecodeError) as exc:
            warnings.warn(f"{path}: cut off ({exc})", TruncatedLogWarning, stacklevel=2)
    return out


def _record_header(f: IO[bytes]) -> tuple[int, int]:
    """(opcode, length) of the next record; _Cut at the file's end or a damaged length."""
    rec = f.read(9)
    if not rec:
        raise _Cut("file ends without a footer")
    if len(rec) < 9:
        raise _Cut("file ends inside a record header")
    op, n = _REC.unpack(rec)
    if n > MAX_RECORD:
        raise _Cut(f"record of {n} bytes (damaged length)")
    return op, n


def _walk_metadata(f: IO[bytes], out: dict[str, dict[str, str]], stop_at_data: bool
                   ) -> int | None:
    """Collect metadata records into ``out``, seeking over everything else; with
    ``stop_at_data`` return at the first chunk or message with its log time (ns). Returns
    None at the end of the data section; raises _Cut at damage."""
    f.seek(len(MAGIC))
    while True:
        op, n = _record_header(f)
        if op == _OP_METADATA:
            body = _read(f, n)
            name, o = _str(body, 0)
            out[name] = _str_map(body, o)[0]
        elif stop_at_data and op == _OP_CHUNK:
            return _U64.unpack(_read(f, 8))[0]
        elif stop_at_data and op == _OP_MESSAGE:
            return _MSG.unpack(_read(f, _MSG.size))[2]
        elif op in (_OP_DATA_END, _OP_FOOTER):
            if op == _OP_DATA_END and _footer(f) is None:
                raise _Cut("cut off inside its summary section, after the last message")
            return None
        else:
            f.seek(n, os.SEEK_CUR)
