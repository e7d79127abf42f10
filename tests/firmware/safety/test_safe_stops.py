"""Stops that stop, brakes that hold (issue 12), on the HIL bench in lockstep: the bench's
true plant state against the service's log. Runs are cached per module."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tmrctl.firmware import config
from tmrctl.host.demo import run_demo
from tmrctl.host.log.mcap_log import iter_messages

_RUNS: dict[tuple[str, ...], dict[str, Any]] = {}


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    root = tmp_path_factory.mktemp("stops")

    def get(*sets: str) -> dict[str, Any]:
        if sets not in _RUNS:
            out = root / f"run{len(_RUNS)}"
            cfg = config.load(overrides=list(sets))
            m = run_demo(cfg, out, True, [], list(sets), quiet=True)
            summ = json.loads((out / "hil" / "service_summary.json").read_text())
            ticks = [(msg["t"], msg["T_l"], msg["T_r"], msg["flags"]) for _tp, _s, _t, msg in
                     iter_messages(sorted((out / "logs").glob("*.mcap")), topics=["/tick"])]
            _RUNS[sets] = {"cfg": cfg, "m": m, "summ": summ, "out": Path(out),
                           "truth": dict(np.load(out / "hil" / "truth.npz")),
                           "ticks": np.asarray(ticks, dtype=float)}
        return _RUNS[sets]

    yield get
    _RUNS.clear()


def hull_speed(tr: dict[str, np.ndarray]) -> np.ndarray:
    """True hull speed (m/s) per truth sample, from the positions."""
    t, x, y = tr["t"], tr["x_true"], tr["y_true"]
    v = np.hypot(np.diff(x), np.diff(y)) / np.diff(t)
    return np.concatenate([v, v[-1:]])


def event(run: dict[str, Any], frm: str, to: str, starts: str = "") -> dict[str, Any]:
    (e,) = [e for e in run["summ"]["events"]
            if e["from"] == frm and e["to"] == to and e["reason"].startswith(starts)]
    return e


# a half lap ends where a whole one does: at the figure-8's crossing, at its top speed
# (the soft start puts the path ramp_s / 2 behind); the robot placed on the path's start
# (no initial offset), as a soft start from standstill wants
RAMP = config.load().trajectory.ramp_s
HALF_LAP = (f"sim.duration={5 * math.pi + RAMP / 2}", "sim.initial_offset=[0.0, 0.0, 0.0]")


def test_the_controlled_stop_at_the_end_of_the_figure8_stops_brakes_and_disables(lockstep):
    run = lockstep(*HALF_LAP)
    decel = run["cfg"].safety.controlled_stop_decel
    tr = run["truth"]
    t, v = tr["t"], hull_speed(tr)
    t_c = event(run, "RUNNING", "CONTROLLED_STOP")["t"]  # lockstep: service = bench time
    assert event(run, "RUNNING", "CONTROLLED_STOP")["reason"] == "trajectory done"
    i_c = int(np.searchsorted(t, t_c))
    v0 = float(v[i_c])
    assert v0 > 1.4  # at speed
    # standstill: from here to the end of the run the hull moves no faster than the
    # service's own standstill speed (its tracks' shear relaxes for a while after)
    moving = np.nonzero(v > run["cfg"].safety.standstill_speed)[0]
    i_s = int(moving[-1]) + 1
    t_still = float(t[i_s])
    assert t[-1] - t_still > 1.0
    travel = float(np.hypot(np.diff(tr["x_true"][i_c:i_s + 1]),
                            np.diff(tr["y_true"][i_c:i_s + 1])).sum())
    print(f"\nstop from {v0:.3f} m/s: {travel:.3f} m in {t_still - t_c:.3f} s "
          f"(v^2/2a {v0 * v0 / (2 * decel):.3f} m, v/a {v0 / decel:.3f} s)")
    assert travel <= v0 * v0 / (2 * decel) + 0.05
    assert t_still - t_c <= v0 / decel + 0.2
    # the timeline: each phase of the stop, in order
    phases = [e["reason"] for e in run["summ"]["events"]
              if e["from"] == "CONTROLLED_STOP" and e["t"] >= t_c]
    assert [p.split(" ")[0] for p in phases] == ["decelerating", "standstill", "brakes",
                                                 "controlled"]
    t_brakes = event(run, "CONTROLLED_STOP", "CONTROLLED_STOP", "brakes engaged")["t"]
    assert t_brakes - t_still <= 0.1
    t_off = event(run, "CONTROLLED_STOP", "ARMED")["t"]
    assert "disabled" in event(run, "CONTROLLED_STOP", "ARMED")["reason"]
    # no torque commanded after disable, none delivered by the drives soon after
    tk = run["ticks"]
    after = tk[tk[:, 0] >= t_off]
    assert len(after) > 500 and np.all(after[:, 1:3] == 0.0)
    w = t >= t_off + 0.05
    assert np.abs(tr["T_l"][w]).max() < 1e-3 and np.abs(tr["T_r"][w]).max() < 1e-3
    # and it stays put, brakes holding
    assert math.hypot(tr["x_true"][-1] - tr["x_true"][i_s],
                      tr["y_true"][-1] - tr["y_true"][i_s]) < 0.005


def test_armed_and_idle_on_a_10_percent_slope_drifts_at_most_1cm_in_10s(lockstep):
    # the line starts heading east, straight up the grade: all of gravity along the tracks
    run = lockstep("sim.terrain=lawn_slope10", "sim.trajectory=line", "sim.duration=11",
                   "service.autostart=arm")
    tr = run["truth"]
    t_a = event(run, "DISARMED", "ARMED")["t"]
    assert [e["to"] for e in run["summ"]["events"]][-1] == "ARMED"  # armed to the end
    t = tr["t"]
    i0, i1 = int(np.searchsorted(t, t_a)), int(np.searchsorted(t, t_a + 10.0))
    assert t[-1] >= t_a + 10.0
    drift = math.hypot(tr["x_true"][i1] - tr["x_true"][i0], tr["y_true"][i1] - tr["y_true"][i0])
    print(f"\nARMED on 10 %: drift {1000 * drift:.2f} mm in 10 s")
    assert drift <= 0.01


def test_the_soft_start_reaches_the_paths_speed_without_hitting_the_torque_limit(lockstep):
    run = lockstep(*HALF_LAP)
    cfg, m = run["cfg"], run["m"]
    assert cfg.trajectory.ramp_s > 0.0  # the service's default
    t_go = event(run, "ARMED", "RUNNING")["t"]
    tk = run["ticks"]
    first = tk[(tk[:, 0] >= t_go) & (tk[:, 0] < t_go + 2.0)]
    assert len(first) >= 990
    tmax = cfg.robot.torque_max
    peak = float(np.abs(first[:, 1:3]).max())
    sat = int(((first[:, 3].astype(int) & 1) > 0).sum())
    print(f"\nsoft start: first 2 s peak torque {peak:.2f} N m (limit {tmax}), {sat} saturated "
          f"ticks; e_max {100 * m['e_max']:.1f} cm, ss_max {100 * m['ss_max']:.1f} cm")
    assert sat == 0 and peak < 0.999 * tmax
    assert m["e_max"] <= m["ss_max"] + 0.02


def _drive_then_sigterm(out: Path) -> Any:
    """Start the figure-8, let it drive 3 s, SIGTERM the service; the rig, or None when
    the run was disturbed before the SIGTERM (this VM stalls the loop past the PLC's
    watchdog now and then: FAULT, nothing to do with SIGTERM)."""
    from tmrctl.hil.missions import BenchAndService

    rig = BenchAndService(out, [], bench_s=60.0)
    try:
        rig.start()
        rig.wait(lambda st: st["supervisor"]["state"] == "DISARMED"
                 and st["devices"].get("gnss") == "OK", 20.0, "DISARMED with GNSS")
        assert rig.request("arm")["ok"]
        rig.wait_state("ARMED")
        r = rig.request("start", trajectory="figure8")
        assert r["ok"], r
        rig.wait_state("RUNNING")
        time.sleep(3.0)  # soft start (4 s ramp): about 1.3 m/s by now
        if rig.status()["supervisor"]["state"] != "RUNNING":
            return None
        rig.stop_service()
        return rig
    finally:
        rig.close()


def test_sigterm_while_running_brings_the_robot_to_rest_before_exit(tmp_path):
    """Real time: the operator starts the figure-8, systemd stops the service mid-run."""
    from tmrctl.hil.missions import hull_speed

    for attempt in range(3):
        rig = _drive_then_sigterm(tmp_path / f"try{attempt}")
        if rig is not None:
            break
    assert rig is not None, "three runs disturbed before the SIGTERM"
    assert rig.service_rc == 0, rig.service_stderr[-2000:]
    summ, tr = rig.summary(), rig.truth()
    decel = config.load().safety.controlled_stop_decel
    ev = summ["events"]
    (cs,) = [e for e in ev if e["to"] == "CONTROLLED_STOP" and e["from"] != e["to"]]
    assert cs["reason"] == "shutdown requested"
    assert [e["reason"].split(" ")[0] for e in ev if e["t"] >= cs["t"]
            and e["from"] == "CONTROLLED_STOP"] == ["decelerating", "standstill", "brakes",
                                                   "controlled"]
    assert ev[-1]["to"] == "DISARMED" and "shutdown" in ev[-1]["reason"]
    t, v = tr["t"], hull_speed(tr)
    t_stop = rig.bench_time(cs["t"], tr, summ)
    t_exit = rig.bench_time(summ["t"], tr, summ)
    v0 = float(v[int(np.searchsorted(t, t_stop))])
    assert v0 > 0.8  # it was driving
    # at rest when the service exits, and the brakes (the bench's, at the PLC) held it
    i_exit = int(np.searchsorted(t, t_exit))
    assert float(v[max(0, i_exit - 5):i_exit + 1].max()) < 0.02
    assert float(v[i_exit:].max()) < 0.02
    # bounded: the stop's own time plus its timeout
    assert t_exit - t_stop < v0 / decel + 1.0
