"""The one MCAP log writer and reader of tmrctl (simulator, recorder, replay).

Messages are JSON with JSON-schema schemas from ``tmrctl.host.log.schemas``; channels and
schemas are registered on first use. Times are float seconds, stored as integer
nanoseconds.

Crash safety: a chunk only becomes readable once it is finalised and written. McapLog
calls mcap's public ``Writer.flush()`` (present in the installed mcap 1.6: finalise the
open chunk, write it and flush the stream) whenever ``flush_interval_s`` has passed since
the last flush, both from ``write()`` and from ``maybe_flush()`` (call it when idle). An
older mcap without ``Writer.flush()`` gets the same from the writer's private
``_Writer__finalize_chunk()`` plus a stream flush (see ``_flush_writer``). A writer killed at any
moment therefore leaves a file that ``iter_messages`` reads up to its last flush (the
mcap seeking reader cannot open such a file: it has no footer). Each flush costs one
chunk finalisation (0.2 ms per 64 KiB measured) and some compression ratio. ``fsync=True``
also forces the data to the disk (power loss) at each flush.

Rotation: with ``rotate_bytes`` the log continues in ``<stem>_001.mcap``,
``<stem>_002.mcap`` ... once a segment has grown past ``rotate_bytes`` (checked after each
write, so a segment ends at the first chunk boundary past the limit). Every segment is a
complete MCAP file with the metadata repeated.

Write errors (a full disk): the writer's output goes through ``StagedFile``, which hands
bytes to the OS only in whole pieces and keeps what the OS refused. An ``OSError`` from
``write()``, ``flush()`` or ``close()`` therefore leaves the writer consistent: once space
is freed, ``close()`` can be called again and finishes the file with its summary. If it
cannot, ``abandon()`` closes the file as it is (readable up to its last complete chunk).
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
import time
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from tmrctl.host.log import schemas
from tmrctl.host.log.scan import (
    ScanStats,
    TruncatedLogWarning,
    check_mcap,
    scan,
    scan_indexed,
)

LOG_METADATA = "tmrctl.log"

try:  # 10x faster than json (2 us a tick message against 20), the same values
    import orjson

    def encode_json(msg: Any) -> bytes:
        """``msg`` as compact JSON, a non-finite number as null (JSON has none)."""
        return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
except ImportError:  # pragma: no cover - depends on the environment

    def encode_json(msg: Any) -> bytes:
        """``msg`` as compact JSON, a non-finite number as null (JSON has none)."""
        try:
            return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        except ValueError:
            return json.dumps(_nulled(msg), separators=(",", ":")).encode()


def _nulled(v: Any) -> Any:
    if isinstance(v, float):
        return v if v - v == 0.0 else None
    if isinstance(v, dict):
        return {k: _nulled(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_nulled(x) for x in v]
    return v


def _compression(name: str) -> CompressionType:
    """The requested compression, or the next best whose module is installed."""
    wanted = name.lower()
    order = {"zstd": ["zstd", "lz4", "none"], "lz4": ["lz4", "none"], "none": ["none"]}
    if wanted not in order:
        raise ValueError(f"compression {name!r} not one of zstd, lz4, none")
    for choice in order[wanted]:
        if choice == "zstd":
            try:
                import zstandard  # noqa: F401
            except ImportError:
                continue
            return CompressionType.ZSTD
        if choice == "lz4":
            try:
                import lz4.frame  # noqa: F401
            except ImportError:
                continue
            return CompressionType.LZ4
    if wanted != "none":
        warnings.warn(f"no module for {wanted} compression; writing uncompressed", stacklevel=3)
    return CompressionType.NONE


def _ns(t: float) -> int:
    ns = round(t * 1e9)
    if ns < 0:
        raise ValueError(f"time {t!r} s is negative; MCAP times are unsigned")
    return ns


def segment_path(path: str | os.PathLike, index: int) -> Path:
    """The file of segment ``index`` of a log (0: ``path`` itself, n: ``stem_00n.mcap``)."""
    p = Path(path)
    if index == 0:
        return p
    return p.with_name(f"{p.stem}_{index:03d}{p.suffix or '.mcap'}")


def segment_paths(path: str | os.PathLike) -> list[Path]:
    """The existing segments of a (possibly rotated) log, in order."""
    p = Path(path)
    found = [p] if p.exists() else []
    pattern = re.compile(re.escape(p.stem) + r"_(\d{3,})" + re.escape(p.suffix or ".mcap") + "$")
    numbered = []
    if p.parent.is_dir():
        for q in p.parent.iterdir():
            m = pattern.match(q.name)
            if m:
                numbered.append((int(m.group(1)), q))
    return found + [q for _, q in sorted(numbered)]


class McapLog:
    """Writes one log (optionally rotated into segments) of JSON messages.

    ``metadata``: name -> {key: value} records written at the start of every segment
    (besides the ``tmrctl.log`` record with the schema version and segment number).
    ``compression``: "zstd" (falls back to "lz4", then none, if its module is missing),
    "lz4" or "none".
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        flush_interval_s: float = 1.0,
        rotate_bytes: int | None = None,
        fsync: bool = False,
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size {chunk_size} must be positive")
        if rotate_bytes is not None and rotate_bytes <= 0:
            raise ValueError(f"rotate_bytes {rotate_bytes} must be positive")
        self.path = Path(path)
        self.metadata = {name: _str_dict(name, d) for name, d in (metadata or {}).items()}
        self.chunk_size = chunk_size
        self.compression = _compression(compression)
        self.flush_interval_s = float(flush_interval_s)
        self.rotate_bytes = rotate_bytes
        self.fsync = fsync
        self.paths: list[Path] = []
        self.messages_written = 0
        self.messages_flushed = 0  # messages on disk (in the OS) at the last flush
        self.flushes = 0
        self._segment = -1
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self._closed = False
        self._finished = False  # the current segment's summary is staged
        self._dirty = False
        self._last_flush = time.monotonic()
        self._open_segment()

    # ------------------------------------------------------------------ writing

    def write(
        self,
        topic: str,
        schema: str,
        t: float,
        msg: dict,
        publish_t: float | None = None,
    ) -> None:
        """Write ``msg`` (a JSON-able dict; NaN is refused) on ``topic`` at time ``t`` s.

        Raises ValueError for an unknown schema, a topic used with another schema, a
        negative time or a message that is not valid JSON.
        """
        try:
            data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{topic}: message is not valid JSON: {exc}") from None
        self.write_json_bytes(topic, schema, t, data, publish_t)

    def write_nulled(self, topic: str, schema: str, t: float, msg: dict) -> None:
        """Write ``msg`` whose non-finite numbers are already None (the recorder's records,
        built from decoded telemetry), encoded by ``encode_json``: orjson, about 15 x
        faster than write()'s json.dumps on a tick record, the same values. A NaN left in
        it is written as null, not refused; a value JSON cannot hold raises TypeError."""
        self.write_json_bytes(topic, schema, t, encode_json(msg))

    def write_json_bytes(
        self,
        topic: str,
        schema: str,
        t: float,
        data: bytes,
        publish_t: float | None = None,
    ) -> None:
        """Write a pre-encoded JSON message; see write()."""
        if self._closed:
            raise ValueError(f"{self.path}: log is closed")
        log_time = _ns(t)
        publish_time = log_time if publish_t is None else _ns(publish_t)
        channel = self._channel(topic, schema)
        seq = self._sequence[channel] = self._sequence[channel] + 1
        self._writer.add_message(channel, log_time, data, publish_time, seq)
        self._written()

    def write_many(self, records: Iterable[tuple[str, str, float, bytes]]) -> None:
        """Write pre-encoded JSON messages ``(topic, schema, t, data)`` in the order given:
        byte for byte the file write_json_bytes() writes for each of them (flushes,
        rotation and errors alike; a test compares the files), in a third of the time
        (the simulator's 69 k messages of a lap). mcap's Writer.add_message builds five
        objects and calls seven methods per message; here each record is packed at once
        into the writer's open chunk (see _ChunkAppender), or, with an mcap whose writer
        is not laid out as expected, goes through add_message after all."""
        app = _ChunkAppender.of(self._writer)
        writer = self._writer
        for topic, schema, t, data in records:
            if self._closed:
                raise ValueError(f"{self.path}: log is closed")
            log_time = _ns(t)
            channel = self._channel(topic, schema)
            seq = self._sequence[channel] = self._sequence[channel] + 1
            if app is None:
                self._writer.add_message(channel, log_time, data, log_time, seq)
            else:
                app.add(channel, log_time, data, seq)
            self._written()
            if self._writer is not writer:  # a new segment: a new mcap writer
                writer = self._writer
                app = _ChunkAppender.of(writer)

    def _written(self) -> None:
        """After each message: count it, raise a chunk the OS refused (kept staged),
        flush when due, rotate when the segment is full."""
        self.messages_written += 1
        self._dirty = True
        if self._file.error is not None:
            raise self._file.error
        self.maybe_flush()
        if self.rotate_bytes is not None and self._file.tell() >= self.rotate_bytes:
            self._rotate()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Write one metadata record to the current segment (values become strings)."""
        if self._closed:
            raise ValueError(f"{self.path}: log is closed")
        self._writer.add_metadata(name, _str_dict(name, data))

    def maybe_flush(self, now: float | None = None) -> bool:
        """Flush if ``flush_interval_s`` has passed since the last flush; True if it did."""
        if self._closed or not self._dirty:
            return False
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Finalise the open chunk and hand everything written so far to the OS."""
        if self._closed:
            return
        _flush_writer(self._writer, self._file)
        if self.fsync:
            os.fsync(self._file.fileno())
        self.messages_flushed = self.messages_written
        self.flushes += 1
        self._dirty = False
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finish the log (summary, footer) and close the file. Safe to call again; after
        an OSError (a full disk) a second call retries what the OS refused."""
        if self._closed:
            return
        self._finish_segment()
        self.messages_flushed = self.messages_written
        self._closed = True

    def abandon(self) -> None:
        """Close the file as it is, without what the OS refused (after close() failed):
        it reads up to its last complete chunk. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._file is not None:
            self._file.discard()

    @property
    def bytes_staged(self) -> int:
        """Bytes of the current segment not yet accepted by the OS."""
        return 0 if self._file is None else self._file.staged

    @property
    def closed(self) -> bool:
        """True once close() has run."""
        return self._closed

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- internals

    def _open_segment(self) -> None:
        self._segment += 1
        path = segment_path(self.path, self._segment)
        self._file = StagedFile(path)
        self._finished = False
        self.paths.append(path)
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=self.compression)
        self._writer.start(profile="", library="tmrctl")
        self._schema_ids = {}
        self._channels = {}
        self._sequence = {}
        self._writer.add_metadata(
            LOG_METADATA,
            {
                "schema_version": str(schemas.SCHEMA_VERSION),
                "segment": str(self._segment),
                "base_path": self.path.name,
            },
        )
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, data)
        self._file.flush()

    def _finish_segment(self) -> None:
        if not self._finished:  # the summary goes into the stage; only the flush can fail
            self._writer.finish()
            self._finished = True
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self._file.close()

    def _rotate(self) -> None:
        self._finish_segment()
        self._open_segment()
        self.messages_flushed = self.messages_written

    def _channel(self, topic: str, schema: str) -> int:
        entry = self._channels.get(topic)
        if entry is not None:
            if entry[1] != schema:
                raise ValueError(f"topic {topic!r} carries {entry[1]}, not {schema}")
            return entry[0]
        data = schemas.schema_bytes(schema)  # ValueError for an unknown name
        schema_id = self._schema_ids.get(schema)
        if schema_id is None:
            schema_id = self._writer.register_schema(schema, schemas.SCHEMA_ENCODING, data)
            self._schema_ids[schema] = schema_id
        channel = self._writer.register_channel(topic, schemas.MESSAGE_ENCODING, schema_id)
        self._channels[topic] = (channel, schema)
        self._sequence[channel] = 0
        return channel


_MSG_RECORD = struct.Struct("<BQHIQQ")  # opcode 0x05, record length, channel, seq, times


class _ChunkAppender:
    """mcap 1.x ``Writer.add_message`` for a chunked writer (what McapLog opens), without
    its per-message objects: the same statistics, chunk times, message index entry and
    Message record (MCAP spec: opcode 0x05, length, channel id u16, sequence u32, log time
    u64, publish time u64, data). It reaches into the writer's private ChunkBuilder and
    Statistics; ``of`` returns None where they are not as expected (then add_message)."""

    __slots__ = ("_cb", "_stats", "_finalize")

    def __init__(self, writer: Writer) -> None:
        self._cb = writer._Writer__chunk_builder  # noqa: SLF001
        self._stats = writer._Writer__statistics  # noqa: SLF001
        self._finalize = writer._Writer__maybe_finalize_chunk  # noqa: SLF001

    @classmethod
    def of(cls, writer: Writer) -> _ChunkAppender | None:
        try:
            app = cls(writer)
            cb, st = app._cb, app._stats
            ok = (cb is not None and isinstance(cb.message_indices, dict)
                  and isinstance(cb.record_writer._buffer, io.BytesIO)  # noqa: SLF001
                  and all(hasattr(cb, a) for a in ("num_messages", "message_start_time",
                                                   "message_end_time"))
                  and all(hasattr(st, a) for a in ("message_count", "message_start_time",
                                                   "message_end_time",
                                                   "channel_message_counts")))
        except AttributeError:
            return None
        return app if ok else None

    def add(self, channel: int, log_time: int, data: bytes, seq: int) -> None:
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel] += 1
        st.message_count += 1
        cb = self._cb
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        elif log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel)
        if index is None:
            index = cb.message_indices[channel] = MessageIndex(channel_id=channel, records=[])
        buf = cb.record_writer._buffer  # noqa: SLF001 - a new BytesIO after each chunk
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MSG_RECORD.pack(0x05, 22 + len(data), channel, seq, log_time, log_time))
        buf.write(data)
        self._finalize()


class StagedFile:
    """The MCAP writer's output file: bytes are staged and handed to the OS in pieces of
    ``push_bytes`` (and on flush()). A write the OS refuses (ENOSPC) never raises inside
    the mcap writer (which would leave its chunk index half updated): the bytes stay
    staged, ``error`` holds the OSError, and flush() raises it until a retry succeeds."""

    def __init__(self, path: str | os.PathLike, push_bytes: int = 64 * 1024) -> None:
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC
                                       | os.O_CLOEXEC, 0o644)
        self._buf = bytearray()
        self._done = 0  # bytes the OS accepted
        self.push_bytes = push_bytes
        self.error: OSError | None = None

    @property
    def staged(self) -> int:
        return len(self._buf)

    def write(self, data: bytes) -> int:
        self._buf += data
        if len(self._buf) >= self.push_bytes and self.error is None:
            try:
                self._push()
            except OSError as exc:
                self.error = exc
        return len(data)

    def tell(self) -> int:
        return self._done + len(self._buf)

    def _push(self) -> None:
        buf = self._buf
        while buf:
            n = os.write(self._fd, buf)
            self._done += n
            del buf[:n]

    def flush(self) -> None:
        """Hand every staged byte to the OS; OSError (and the bytes kept) if refused."""
        if self._fd is None:
            return
        try:
            self._push()
        except OSError as exc:
            self.error = exc
            raise
        self.error = None

    def fileno(self) -> int:
        return self._fd if self._fd is not None else -1

    def close(self) -> None:
        self.flush()
        self.discard()

    def discard(self) -> None:
        """Close without writing what is staged."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._buf.clear()


def _flush_writer(writer: Writer, stream: IO[bytes]) -> None:
    """Finalise the open chunk and flush the stream.

    mcap's public Writer.flush() does exactly this. Older mcap releases lack it; their
    private __finalize_chunk() (name-mangled) writes the chunk and its message indexes
    and is what Writer.finish() itself calls, so calling it between messages is safe.
    """
    flush = getattr(writer, "flush", None)
    if flush is not None:
        flush()
        return
    writer._Writer__finalize_chunk()  # noqa: SLF001 - mcap without Writer.flush()
    stream.flush()


def _str_dict(name: str, data: dict[str, Any]) -> dict[str, str]:
    if not isinstance(data, dict):
        raise ValueError(f"metadata {name!r} must be a dict, not {type(data).__name__}")
    return {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}


# ---------------------------------------------------------------------- reading


def iter_messages(
    path: str | os.PathLike | Iterable[str | os.PathLike],
    topics: Iterable[str] | None = None,
    start: float | None = None,
    end: float | None = None,
) -> Iterator[tuple[str, str, float, dict]]:
    """Stream ``(topic, schema_name, t, msg)`` of a log in file order, start <= t < end.

    ``t`` is the stored integer nanoseconds / 1e9 (so within 1 ns of what was written).

    ``path`` may also be a list of segments (see segment_paths). Memory stays bounded (one
    chunk at a time). A file cut off by a crash is read up to its last complete chunk,
    then a TruncatedLogWarning is issued; a message that is not valid JSON is skipped
    with a warning. The reading is ``logscan.scan``'s (one implementation; it slices
    the messages of the wanted topics out of each chunk instead of parsing every record).
    """
    paths = [path] if isinstance(path, str | os.PathLike) else list(path)
    wanted = None if topics is None else ([topics] if isinstance(topics, str) else topics)
    start_ns = None if start is None else round(start * 1e9)
    end_ns = None if end is None else round(end * 1e9)
    for p in paths:
        if not check_mcap(p):
            warnings.warn(f"{p}: empty or cut before its header", TruncatedLogWarning,
                          stacklevel=2)
            continue
        st = ScanStats()
        said = 0  # scan skips (and counts) a message that is not JSON: say so as it goes
        # a few topics of the whole file: through its message indexes (same messages)
        found = (scan_indexed(p, wanted, st) if wanted is not None and start_ns is None
                 and end_ns is None else scan(p, wanted, start_ns, end_ns, st))
        for topic, schema, t_ns, msg in found:
            said = _say_bad_json(p, st.bad_json, said)
            yield topic, schema, t_ns / 1e9, msg
        _say_bad_json(p, st.bad_json, said)


def _say_bad_json(path: str | os.PathLike, bad: int, said: int) -> int:
    """Warn about the messages skipped as not JSON since the last warning; returns the
    count said so far."""
    if bad != said:
        warnings.warn(f"{path}: {bad - said} message(s) not valid JSON, skipped",
                      stacklevel=3)
    return bad
