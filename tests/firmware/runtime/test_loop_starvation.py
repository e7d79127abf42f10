"""Nothing the operator hands to ``start`` blocks the loop (issue 11, findings 4, 10).

The service runs as its own process against the in-test bench (S7 peer, CAN card on
udp_multicast, GNSS on a pty; tests/rigs/service_rig.py). A FIFO and a 10^6-row CSV are
handed to ``start``: the loop keeps its ticks while the file is dealt with, and
``status`` keeps answering within 100 ms. Had the load run on the loop thread (as it
did), the loop would stop for seconds: thousands of skipped ticks, and no reply at all.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from tests.rigs.service_rig import Rig
from tmrctl.firmware.cli import ctl as ctl_client


@pytest.fixture(scope="module")
def big_csv(tmp_path_factory):
    d = tmp_path_factory.mktemp("big")
    n = 10**6
    t = np.arange(n) * 0.01
    path = d / "big.csv"
    np.savetxt(path, np.c_[t, 0.1 * t, np.zeros(n)], delimiter=",", header="t,x,y",
               comments="", fmt="%.2f")
    return path


@pytest.fixture
def rig(tmp_path, big_csv):
    tdir = tmp_path / "trajectories"
    tdir.mkdir()
    os.link(big_csv, tdir / "big.csv")
    os.mkfifo(tdir / "pipe.csv")
    r = Rig(tmp_path, extra=f'trajectory_dir = "{tdir}"')
    r.tdir = tdir
    yield r
    r.close()


# The in-test PLC and CAN card are threads of this test process: on the shared CI VM
# their replies are sometimes 50 ms late, which is not what these tests are about.
LOADED_VM = ("plc.link_grace=0.5", "plc.timeout=0.1", "safety.encoder_stale_ticks=100",
             "encoder.stale_after=0.2")


def _armed(rig: Rig, start: bool = True) -> None:
    if start:
        rig.start_service(sets=LOADED_VM)
        rig.wait_state("DISARMED", timeout=20)
    if rig.request("status")["status"]["supervisor"]["state"] == "ARMED":
        return
    for _ in range(20):  # the emulators may still be catching up after the start
        r = rig.request("arm")
        if r["ok"]:
            break
        time.sleep(0.2)
    assert r["ok"], r
    rig.wait_state("ARMED")


def _watch(rig: Rig, seconds: float, until=None) -> tuple[list[float], dict, dict]:
    """status every 0.1 s for ``seconds`` (or until ``until(status)``): reply times,
    first and last status."""
    took: list[float] = []
    first = last = None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.monotonic()
        try:
            last = ctl_client.request(rig.ctl, "status", timeout=2.0)["status"]
            took.append(time.monotonic() - t0)
        except ctl_client.ControlProtocolError:
            took.append(math.inf)  # no reply within 2 s
        first = first or last
        if until is not None and last is not None and until(last):
            break
        time.sleep(0.1)
    return took, first, last


def _skipped_share(before: dict, after: dict) -> tuple[float, int]:
    ticks = after["timing"]["ticks"] - before["timing"]["ticks"]
    skipped = after["timing"]["skipped"] - before["timing"]["skipped"]
    return skipped / max(1, ticks + skipped), ticks


def _baseline(rig: Rig) -> float:
    """Skipped share of the same service on this machine now, with nothing loading:
    the shared CI VM skips ticks by itself (several % at a load average of 10)."""
    b = ctl_client.request(rig.ctl, "status")["status"]
    _, _, a = _watch(rig, 2.5)
    return _skipped_share(b, a)[0]


def _assert_loop_kept_time(took, before, after, baseline: float) -> None:
    share, ticks = _skipped_share(before, after)
    prompt = sum(x < 0.1 for x in took) / len(took)
    print(f"skipped share {share:.3f} (baseline {baseline:.3f}) over {ticks} ticks; "
          f"status within 100 ms: {prompt:.2f} of {len(took)}")
    # A load on the loop thread stops the loop for seconds (the finding: 2067 ticks in
    # 4.2 s): most of the window skipped, and status not answered at all. Beside that,
    # the margins are for the shared CI VM, whose own skipped share wanders between
    # 4 % and 30 % from one 5 s window to the next (other sessions' SCHED_FIFO services
    # share its 2 CPUs, and the bench's PLC peer here is a plain thread).
    assert share <= min(0.6, baseline + 0.25), (share, baseline, ticks)
    assert prompt >= 0.8, sorted(took)[-5:]


def test_a_million_row_csv_loads_beside_the_loop(rig):
    _armed(rig)
    baseline = _baseline(rig)
    _armed(rig, start=False)  # again, should the in-test PLC peer have lagged meanwhile
    before = ctl_client.request(rig.ctl, "status")["status"]
    reply = ctl_client.request(rig.ctl, "start", trajectory=str(rig.tdir / "big.csv"))
    assert reply["ok"] and isinstance(reply["loading"], int), reply
    took, first, last = _watch(rig, 5.0)
    assert last["trajectory_load"]["busy"] or last["trajectory_load"]["loads"] == 1
    assert len(took) >= 20
    _assert_loop_kept_time(took, before, last, baseline)
    assert rig.request("stop")["ok"]
    rc, _, err = rig.stop_service()
    assert rc == 0, err[-2000:]


def test_a_fifo_is_refused_and_the_loop_never_waits_on_it(rig):
    _armed(rig)
    baseline = _baseline(rig)
    _armed(rig, start=False)
    before = ctl_client.request(rig.ctl, "status")["status"]
    t0 = time.monotonic()
    out = rig.request("start", trajectory=str(rig.tdir / "pipe.csv"))  # waits for outcome
    assert not out["ok"] and "FIFO" in out["error"] and "pipe.csv" in out["error"]
    assert time.monotonic() - t0 < 5.0
    took, _, last = _watch(rig, 2.0)
    _assert_loop_kept_time(took, before, last, baseline)
    # a built-in name still starts at once
    _armed(rig, start=False)
    assert rig.request("start", trajectory="line")["ok"]
    rig.wait_state("RUNNING")
    assert rig.request("stop")["ok"]
    assert rig.stop_service()[0] == 0


def test_start_refuses_a_path_whose_start_heading_is_elsewhere(rig):
    """Finding 10: with the heading known, a path that starts facing elsewhere is refused
    (the message names both headings); one within safety.start_heading starts."""
    rig.gnss_heading = 0.3  # dual-antenna heading (HDT): the robot faces about east
    _armed(rig)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if abs(rig.request("status")["status"]["pose"][2] - 0.3) < 0.02:
            break
        time.sleep(0.1)
    r = rig.request("start", trajectory="figure8")  # starts heading about -2.27 rad
    assert not r["ok"] and "heading" in r["error"], r
    assert "robot heading 0.30 rad" in r["error"] and "figure8, -2.27 rad" in r["error"]
    assert "allowed 0.50 rad" in r["error"]
    r = rig.request("start", trajectory="circle")  # starts heading east: within 0.5 rad
    assert r["ok"], r
    rig.wait_state("RUNNING")
    assert rig.request("stop")["ok"]
    assert rig.stop_service()[0] == 0


def test_start_of_a_file_with_approach_plans_the_approach(rig):
    """`start --trajectory FILE --approach` keeps its --approach through the file's load
    (it was dropped, so a robot off the start was refused as if asked for a plain start;
    the soak benchmark's driver found it)."""
    rig.gnss_heading = 0.0  # dual-antenna heading: the robot faces east, so an approach
    _armed(rig)             # can be planned before it has driven
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if abs(rig.request("status")["status"]["pose"][2]) < 0.02:
            break
        time.sleep(0.1)
    t = np.arange(0.0, 20.0, 0.1)  # east from 3 m ahead of the robot
    np.savetxt(rig.tdir / "ahead.csv", np.c_[t, 3.0 + 0.3 * t, np.zeros_like(t)],
               delimiter=",", header="t,x,y", comments="", fmt="%.3f")
    r = rig.request("start", trajectory="ahead.csv")
    assert not r["ok"] and "m from the start" in r["error"], r
    r = rig.request("start", trajectory="ahead.csv", approach=True)
    assert r["ok"], r
    rig.wait_state("RUNNING")
    assert rig.request("stop")["ok"]
    assert rig.stop_service()[0] == 0
