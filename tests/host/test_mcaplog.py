"""The MCAP log writer/reader: round trip, metadata, Foxglove schemas, crashes, rotation."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import warnings

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from tmrctl.host.log import schemas
from tmrctl.host.log.mcap_log import McapLog, iter_messages, segment_paths
from tmrctl.host.log.scan import TruncatedLogWarning, read_metadata


def event(i: int, t: float) -> dict:
    return {"t": t, "level": 2, "kind": "n", "from": "", "to": "", "reason": str(i)}


def write_sample(path, **kw) -> list[tuple[str, str, float, dict]]:
    written = []
    with McapLog(path, **kw) as log:
        for i in range(300):
            t = 10.0 + i * 0.002
            items = [
                ("/pose", "foxglove.PoseInFrame", schemas.pose_in_frame(t, 0.1 * i, -0.2, 0.3)),
                ("/events", "tmrctl.Event", event(i, t)),
            ]
            if i % 100 == 0:
                items.append(("/log", "foxglove.Log", schemas.log_message(t, 3, f"m{i}")))
            for topic, schema, msg in items:
                log.write(topic, schema, t, msg)
                written.append((topic, schema, t, msg))
    return written


def ns(messages):
    """Messages with their times as integer ns (the stored resolution)."""
    return [(topic, schema, round(t * 1e9), msg) for topic, schema, t, msg in messages]


def summary_of(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_round_trip(tmp_path, compression):
    path = tmp_path / "run.mcap"
    written = write_sample(path, compression=compression, chunk_size=4096)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete log reads without warnings
        got = list(iter_messages(path))
    assert ns(got) == ns(written)
    summary = summary_of(path)  # a finished file has its summary and footer
    assert summary.statistics.message_count == len(written)
    assert summary.statistics.chunk_count > 1
    comp = {c.compression for c in summary.chunk_indexes}
    assert comp == {{"zstd": "zstd", "lz4": "lz4", "none": ""}[compression]}


def test_filters_by_topic_and_time(tmp_path):
    path = tmp_path / "run.mcap"
    written = write_sample(path)
    got = list(iter_messages(path, topics=["/log"]))
    assert [m[3]["message"] for m in got] == ["m0", "m100", "m200"]
    window = list(iter_messages(path, topics="/events", start=10.1, end=10.2))
    expected = [w for w in written if w[0] == "/events" and 10.1 <= w[2] < 10.2]
    assert ns(window) == ns(expected) and len(window) == 50


def test_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    meta = {"robot": {"mass_kg": "16.3", "tracks": 2}, "terrain": {"name": "sand"}}
    write_sample(path, metadata=meta)
    got = read_metadata(path)
    assert got["robot"] == {"mass_kg": "16.3", "tracks": "2"}
    assert got["terrain"] == {"name": "sand"}
    assert got["tmrctl.log"]["schema_version"] == str(schemas.SCHEMA_VERSION)
    with open(path, "rb") as f:  # what any MCAP tool sees
        names = [m.name for m in make_reader(f).iter_metadata()]
    assert set(names) == {"tmrctl.log", "robot", "terrain"}


def test_foxglove_schema_names_and_encodings(tmp_path):
    path = tmp_path / "run.mcap"
    write_sample(path)
    summary = summary_of(path)
    by_name = {s.name: s for s in summary.schemas.values()}
    assert {"foxglove.PoseInFrame", "foxglove.Log", "tmrctl.Event"} == set(by_name)
    assert {s.encoding for s in by_name.values()} == {"jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    pose = json.loads(by_name["foxglove.PoseInFrame"].data)
    assert set(pose["properties"]) == {"timestamp", "frame_id", "pose"}
    assert set(pose["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}
    log = json.loads(by_name["foxglove.Log"].data)
    assert set(log["properties"]) == {"timestamp", "level", "message", "name", "file", "line"}
    ft = schemas.SCHEMAS["foxglove.FrameTransform"]["properties"]
    assert set(ft) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    fix = schemas.SCHEMAS["foxglove.LocationFix"]["properties"]
    assert {"latitude", "longitude", "altitude", "position_covariance"} <= set(fix)
    for topic, schema, _, msg in iter_messages(path):
        assert schemas.validate(schema, msg) == [], topic


def test_builders_and_validation():
    assert schemas.foxglove_time(12.5) == {"sec": 12, "nsec": 500_000_000}
    assert schemas.foxglove_time(0.9999999999) == {"sec": 1, "nsec": 0}
    with pytest.raises(ValueError):
        schemas.foxglove_time(-1.0)
    pose = schemas.pose_in_frame(1.0, 1.0, 2.0, math.pi / 2)
    q = pose["pose"]["orientation"]
    assert math.isclose(q["z"], math.sqrt(0.5)) and math.isclose(q["w"], math.sqrt(0.5))
    assert schemas.validate("foxglove.PoseInFrame", pose) == []
    tf = schemas.frame_transform(1.0, "world", "base_link", 1.0, 2.0, 0.1)
    assert schemas.validate("foxglove.FrameTransform", tf) == []
    fix = schemas.location_fix(1.0, 52.1, 5.2, 3.0, (0.01, 0.01, 0.04))
    assert schemas.validate("foxglove.LocationFix", fix) == []
    assert schemas.validate("foxglove.Log", schemas.log_message(1.0, 9, "x")) == []
    assert schemas.validate("foxglove.Log", {**schemas.log_message(1.0, 2, "x"), "level": 9})
    assert schemas.validate("tmrctl.Event", {"t": 1.0})  # required fields missing
    assert schemas.validate("foxglove.PoseInFrame", {**pose, "frame_id": 3})
    with pytest.raises(ValueError):
        schemas.validate("nope.Nope", {})


def test_unknown_schema_and_bad_messages_raise_valueerror(tmp_path):
    with McapLog(tmp_path / "run.mcap") as log:
        with pytest.raises(ValueError, match="unknown schema"):
            log.write("/x", "tmrctl.NoSuchThing", 1.0, {})
        log.write("/e", "tmrctl.Event", 1.0, event(0, 1.0))
        with pytest.raises(ValueError, match="carries"):
            log.write("/e", "foxglove.Log", 1.0, {})
        with pytest.raises(ValueError, match="JSON"):
            log.write("/e", "tmrctl.Event", 1.0, {**event(1, 1.0), "t": math.nan})
        with pytest.raises(ValueError, match="negative"):
            log.write("/e", "tmrctl.Event", -1.0, event(2, 1.0))
        log.write_json_bytes("/e", "tmrctl.Event", 2.0, json.dumps(event(3, 2.0)).encode())
    log.close()  # idempotent
    assert [m[3]["reason"] for m in iter_messages(tmp_path / "run.mcap")] == ["0", "3"]
    with pytest.raises(ValueError, match="closed"):
        log.write("/e", "tmrctl.Event", 3.0, event(4, 3.0))


def test_write_nulled_reads_back_as_write_and_nulls_a_nan(tmp_path):
    # the recorder's path (orjson): the same values as write(), a NaN as null, not refused
    msg = {**event(0, 1.0), "t": 0.1 + 0.2, "x": 1e-05, "y": -2.5e16, "name": "Grüße"}
    with McapLog(tmp_path / "a.mcap") as log:
        log.write("/e", "tmrctl.Event", 1.0, msg)
    with McapLog(tmp_path / "b.mcap") as log:
        log.write_nulled("/e", "tmrctl.Event", 1.0, msg)
        log.write_nulled("/e", "tmrctl.Event", 2.0, {**msg, "t": math.nan})
        with pytest.raises(TypeError):
            log.write_nulled("/e", "tmrctl.Event", 3.0, {**msg, "t": object()})
        with pytest.raises(ValueError, match="carries"):
            log.write_nulled("/e", "foxglove.Log", 4.0, msg)
    (a,) = [m[3] for m in iter_messages(tmp_path / "a.mcap")]
    b = [m[3] for m in iter_messages(tmp_path / "b.mcap")]
    assert len(b) == 2 and b[0] == a == msg and b[1]["t"] is None


def test_truncated_file_reads_up_to_the_damage(tmp_path):
    path = tmp_path / "run.mcap"
    written = write_sample(path, chunk_size=2048)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    previous = -1
    for fraction in (0.3, 0.6, 0.9, 0.999):
        cut.write_bytes(data[: int(len(data) * fraction)])
        with pytest.warns(TruncatedLogWarning):
            got = list(iter_messages(cut))
        assert ns(got) == ns(written[: len(got)])  # a clean prefix, nothing invented
        assert len(got) >= previous and len(got) > 0
        previous = len(got)
        with pytest.warns(TruncatedLogWarning):
            assert "tmrctl.log" in read_metadata(cut)
    cut.write_bytes(b"")
    with pytest.warns(TruncatedLogWarning):
        assert list(iter_messages(cut)) == []
    cut.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP"):
        list(iter_messages(cut))


WRITER_CHILD = r"""
import sys, time
from tmrctl.host.log.mcap_log import McapLog
log = McapLog(sys.argv[1], flush_interval_s=0.1, chunk_size=1 << 22)
i, reported = 0, -1
while True:
    t = 1.0 + i * 1e-3
    log.write("/n", "tmrctl.Event", t, {"t": t, "level": 2, "kind": "n", "from": "",
                                         "to": "", "reason": str(i)})
    i += 1
    if log.messages_flushed != reported:
        reported = log.messages_flushed
        print(reported, flush=True)
    time.sleep(0.0002)
"""


def test_sigkilled_writer_leaves_readable_log_up_to_last_flush(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER_CHILD, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        reports = []
        while len(reports) < 5:  # several flush intervals
            line = child.stdout.readline()
            assert line, "writer died"
            reports.append(int(line))
        flushed = reports[-1]
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(5)
    assert flushed > 0
    with pytest.warns(TruncatedLogWarning):
        got = list(iter_messages(path))
    reasons = [int(m[3]["reason"]) for m in got]
    # chunks (4 MiB) never fill here: only the periodic flushes made these readable
    assert len(reasons) >= flushed
    assert reasons == list(range(len(reasons)))
    with pytest.warns(TruncatedLogWarning):
        assert read_metadata(path)["tmrctl.log"]["segment"] == "0"


def test_idle_flush(tmp_path):
    path = tmp_path / "idle.mcap"
    log = McapLog(path, flush_interval_s=0.05, chunk_size=1 << 22)
    log.write("/e", "tmrctl.Event", 1.0, event(0, 1.0))
    assert not log.maybe_flush()  # too early
    assert log.maybe_flush(now=log._last_flush + 0.06)
    with pytest.warns(TruncatedLogWarning):  # still open: no footer yet
        assert len(list(iter_messages(path))) == 1
    log.close()


@pytest.mark.parametrize("public_flush", [True, False])
def test_flush_makes_open_log_readable(tmp_path, monkeypatch, public_flush):
    if not public_flush:  # an mcap release without Writer.flush(): the private fallback
        monkeypatch.delattr(Writer, "flush")
    path = tmp_path / "open.mcap"
    log = McapLog(path, chunk_size=1 << 22)
    for i in range(50):
        log.write("/e", "tmrctl.Event", 1.0 + i, event(i, 1.0 + i))
    with pytest.warns(TruncatedLogWarning):  # nothing flushed yet: one big open chunk
        assert list(iter_messages(path)) == []
    log.flush()
    log.write("/e", "tmrctl.Event", 99.0, event(99, 99.0))  # not flushed
    with pytest.warns(TruncatedLogWarning):
        assert [int(m[3]["reason"]) for m in iter_messages(path)] == list(range(50))
    log.close()
    assert len(list(iter_messages(path))) == 51


def test_rotation_produces_several_valid_files(tmp_path):
    path = tmp_path / "rot.mcap"
    meta = {"robot": {"name": "tmr"}}
    log = McapLog(path, metadata=meta, chunk_size=4096, rotate_bytes=20_000)
    n = 3000
    for i in range(n):
        log.write("/e", "tmrctl.Event", 1.0 + i * 1e-3, event(i, 1.0 + i * 1e-3))
    log.close()
    files = segment_paths(path)
    assert files == log.paths and len(files) >= 3
    assert [p.name for p in files[:3]] == ["rot.mcap", "rot_001.mcap", "rot_002.mcap"]
    reasons = []
    for k, p in enumerate(files):
        assert summary_of(p).statistics.message_count > 0  # each a complete MCAP
        md = read_metadata(p)
        assert md["robot"] == {"name": "tmr"} and md["tmrctl.log"]["segment"] == str(k)
        if k < len(files) - 1:
            assert os.path.getsize(p) >= 20_000
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reasons = [int(m[3]["reason"]) for m in iter_messages(files)]
    assert reasons == list(range(n))


def test_a_message_that_is_not_json_is_skipped_with_a_warning(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "bad.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("tmrctl.Event", "jsonschema", b"{}")
        cid = w.register_channel("/e", "json", sid)
        for i, data in enumerate((b'{"n": 1}', b"\xff not json", b'{"n": 3}', b"{")):
            w.add_message(cid, log_time=i * 1000, data=data, publish_time=i * 1000)
        w.finish()
    with pytest.warns(UserWarning, match="not valid JSON") as record:
        got = list(iter_messages(path))
    assert len([w for w in record if "JSON" in str(w.message)]) == 2  # the last one too
    assert [(m[0], m[1], m[3]) for m in got] == [("/e", "tmrctl.Event", {"n": 1}),
                                                 ("/e", "tmrctl.Event", {"n": 3})]
    assert [m[2] for m in got] == [0.0, 2e-6]


@pytest.mark.parametrize("kw", [{}, {"chunk_size": 4096, "compression": "none"},
                                {"chunk_size": 4096, "rotate_bytes": 20_000}],
                         ids=["default", "small-chunks", "rotated"])
def test_write_many_writes_the_same_bytes_as_one_by_one(tmp_path, kw):
    """The bulk path packs message records itself (mcap's writer's per-message objects
    cost more than the rest of a simulator log): its files must be byte for byte those of
    write_json_bytes, whatever the chunking, compression and rotation, and read back."""
    from tmrctl.host.log.mcap_log import encode_json

    recs = []
    for i in range(1500):
        t = 5.0 + i * 0.001 - (0.0005 if i % 7 == 3 else 0.0)  # some out of time order
        recs.append(("/tick", "tmrctl.Tick", t, encode_json({"t": t, "seq": i, "x": 0.1 * i})))
        if i % 10 == 0:
            recs.append(("/events", "tmrctl.Event", t, encode_json(event(i, t))))
    out = {}
    for way in ("one_by_one", "many"):
        d = tmp_path / way
        d.mkdir()
        with McapLog(d / "run.mcap", metadata={"run": {"k": "1"}}, flush_interval_s=1e9,
                     **kw) as log:
            if way == "many":
                log.write_many(iter(recs))
            else:
                for r in recs:
                    log.write_json_bytes(*r)
        out[way] = [p.read_bytes() for p in segment_paths(d / "run.mcap")]
    assert len(out["many"]) == len(out["one_by_one"]) >= (3 if "rotate_bytes" in kw else 1)
    assert out["many"] == out["one_by_one"]
    with open(tmp_path / "many" / "run.mcap", "rb") as f:  # mcap's own seeking reader
        got = [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages(
            log_time_order=False)]
    first = recs[: len(got)]  # the first segment
    assert got == [(r[0], round(r[2] * 1e9)) for r in first]


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_indexed_scan_finds_the_same_messages_as_the_full_scan(tmp_path, compression):
    from tmrctl.host.log import scan as logscan

    path = tmp_path / "run.mcap"
    write_sample(path, compression=compression, chunk_size=4096)
    plan = logscan._index_plan(path, {"/events", "/log"})
    assert plan is not None and len(plan[1]) > 1  # through the indexes, several chunks
    for topics in (["/events"], ["/log"], ["/log", "/pose"], ["/nothing"]):
        full = list(logscan.scan(path, topics))
        assert list(logscan.scan_indexed(path, topics)) == full, topics
        assert ns(iter_messages(path, topics=topics)) == full


def test_indexed_scan_without_indexes_or_summary_scans_the_ordinary_way(tmp_path):
    from mcap.writer import IndexType, Writer

    from tmrctl.host.log import scan as logscan

    path = tmp_path / "noindex.mcap"
    with open(path, "wb") as f:  # a writer that leaves the message indexes out
        w = Writer(f, chunk_size=256, index_types=IndexType.NONE)
        w.start()
        sid = w.register_schema("tmrctl.Event", "jsonschema", b"{}")
        cid = w.register_channel("/e", "json", sid)
        for i in range(50):
            w.add_message(cid, log_time=i * 1000, data=b'{"n": %d}' % i, publish_time=0)
        w.finish()
    assert logscan._index_plan(path, {"/e"}) is None
    assert [m[3]["n"] for m in logscan.scan_indexed(path, ["/e"])] == list(range(50))
    cut = tmp_path / "cut.mcap"  # no summary: cut after its data
    write_sample(tmp_path / "whole.mcap", chunk_size=4096)
    data = (tmp_path / "whole.mcap").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert logscan._index_plan(cut, {"/events"}) is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedLogWarning)
        assert list(logscan.scan_indexed(cut, ["/events"])) == list(
            logscan.scan(cut, ["/events"]))
