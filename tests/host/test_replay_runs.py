"""replay on robot logs: runs split out, rotated segments, --resim of the run's trajectory.

One circle log from the lockstep bench + service; the other logs are made from it the way
a day of missions makes them (several runs in one file, a rotated segment, a config that
names another trajectory than the one the operator started)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from tmrctl.firmware import config
from tmrctl.host.demo import run_demo


def _copy(src: Path, dst: Path, meta_edit=None, keep=None, shift_copies=()):  # noqa: ANN001
    """Rewrite an MCAP log: metadata edited, messages kept by log time, and extra copies
    of every message shifted by the given nanoseconds (more runs in one log)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="", library="test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        msgs = []
        for schema, channel, msg in r.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id],
                    dict(channel.metadata))
            msgs.append((channels[channel.id], msg))
        with open(src, "rb") as f2:
            for m in make_reader(f2).iter_metadata():
                data = dict(m.metadata)
                if meta_edit is not None:
                    meta_edit(m.name, data)
                w.add_metadata(m.name, data)
        for shift in (0, *shift_copies):
            for ch, msg in msgs:
                if keep is None or keep(msg.log_time):
                    data = msg.data
                    if shift:  # the loop's own time goes on too
                        d = json.loads(data)
                        if isinstance(d.get("t"), float | int):
                            d["t"] += shift / 1e9
                        data = json.dumps(d).encode()
                    w.add_message(ch, msg.log_time + shift, data, msg.publish_time + shift,
                                  msg.sequence)
        w.finish()


def _replay(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "replay", *args],
                          capture_output=True, text=True, timeout=180)


@pytest.fixture(scope="module")
def circle_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("circle")
    sets = ["sim.trajectory=circle"]
    run_demo(config.load(overrides=sets), out / "d", True, [], sets)
    return sorted((out / "d" / "logs").glob("*.mcap"))[0]


def _ctl_started(name: str, data: dict) -> None:
    """The config as the service had it when the operator started the circle by
    `tmrctl ctl start`: sim.trajectory left at the default."""
    if name == "config.sim":
        data["trajectory"] = json.dumps("figure8")


def test_resim_of_a_circle_log_resimulates_the_circle(circle_log, tmp_path):
    log = tmp_path / "ctl_circle.mcap"
    _copy(circle_log, log, _ctl_started)
    p = _replay(str(log), "--resim", "--quiet")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "re-simulated circle, the trajectory the log's run drove" in p.stdout
    assert "reproduces the recorded circle run" in p.stdout
    # forcing the figure-8 (what resim did before) is caught as not reproducing it
    p = _replay(str(log), "--resim", "--quiet", "--set", "sim.trajectory=figure8")
    assert "re-simulated circle" not in p.stdout


def test_resim_says_when_it_cannot_reproduce_the_run(circle_log, tmp_path):
    """A run cut short (here: its second half is not in the log, as when a fault stopped
    it) is not what a re-simulation of the whole trajectory gives."""
    with open(circle_log, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    mid = stats.message_start_time + 7_000_000_000  # inside the 12.6 s circle
    log = tmp_path / "cut.mcap"
    _copy(circle_log, log, keep=lambda t: t < mid)
    p = _replay(str(log), "--resim", "--quiet")
    assert p.returncode == 1, p.stdout + p.stderr
    assert "does NOT reproduce the recorded run" in p.stdout
    assert "the run was stopped" in p.stdout


def test_a_log_with_several_runs_reports_each_and_the_whole(circle_log, tmp_path):
    log = tmp_path / "two_runs.mcap"
    _copy(circle_log, log, shift_copies=(40_000_000_000,))
    js = tmp_path / "r.json"
    p = _replay(str(log), "--json", str(js))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "2 runs (each from its own start; the table above is the whole)" in p.stdout
    out = json.loads(js.read_text())
    runs = out["runs"]
    assert [r["trajectory"] for r in runs] == ["circle", "circle"]
    assert runs[1]["t_start"] == pytest.approx(runs[0]["t_start"] + 40.0, abs=0.01)
    # each run is that run alone; the whole covers both
    assert runs[0]["metrics"]["e_mean"] == pytest.approx(runs[1]["metrics"]["e_mean"])
    assert out["metrics"]["ticks"] == runs[0]["ticks"] + runs[1]["ticks"]


def test_a_rotated_segment_does_not_claim_its_run_started_in_it(circle_log, tmp_path):
    with open(circle_log, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    mid = stats.message_start_time + 7_000_000_000  # inside the 12.6 s circle
    seg = tmp_path / "segment_002.mcap"
    _copy(circle_log, seg, keep=lambda t: t >= mid)  # the second segment alone
    p = _replay(str(seg), "--quiet")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "began before it (a rotated segment" in p.stdout
    assert "time counted from its start at" not in p.stdout
