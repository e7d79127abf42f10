"""start --approach: a smooth, slow path to the trajectory's start, then the trajectory."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tmrctl.firmware import config
from tmrctl.firmware.control.approach import ApproachError, curve, plan
from tmrctl.firmware.control.reference import Figure8
from tmrctl.host.demo import run_demo
from tmrctl.host.log.mcap_log import iter_messages


def test_the_path_leaves_along_the_robot_heading_and_arrives_along_the_start_heading():
    path = plan(3.0, 1.0, math.pi / 2, 0.0, 0.0, math.pi, 0.3, 0.3, 2.5)
    x, y, phi, v = path.sample(0.0)[:4]
    assert (x, y) == pytest.approx((3.0, 1.0), abs=5e-3) and v == pytest.approx(0.0, abs=0.01)
    assert math.remainder(phi - math.pi / 2, math.tau) == pytest.approx(0.0, abs=0.02)
    x, y, phi, v = path.sample(path.duration)[:4]
    assert (x, y) == pytest.approx((0.0, 0.0), abs=5e-3) and v == pytest.approx(0.0, abs=0.01)
    assert math.remainder(phi - math.pi, math.tau) == pytest.approx(0.0, abs=0.02)
    speeds = [path.sample(t)[3] for t in np.arange(0.0, path.duration, 0.05)]
    assert max(speeds) <= 0.3 + 1e-6
    _, kmax = curve(3.0, 1.0, math.pi / 2, 0.0, 0.0, math.pi, 2.5)
    assert kmax <= 2.5


def test_an_approach_beyond_the_curvature_limit_is_refused_with_the_reason():
    with pytest.raises(ApproachError, match="approach_max_curvature"):
        plan(0.3, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.3, 0.3, 0.5)


def test_start_approach_from_3m_away_and_90_degrees_off_reaches_the_start(tmp_path):
    """Lockstep bench + service: the robot stands 3 m behind the figure-8's start,
    turned 90 degrees; `start --approach` (the service's autostart with approach) drives
    it to the start, then the figure-8."""
    sets = ["sim.initial_offset=[-3.0, 0.0, 1.5708]", "sensors.heading=true",
            "service.autostart_approach=true", "sim.duration=24"]
    out = tmp_path / "a"
    run_demo(config.load(overrides=sets), out, True, [], sets)
    ticks, starts, stops = [], {}, []
    for topic, _s, _t, m in iter_messages(sorted((out / "logs").glob("*.mcap")),
                                          topics=["/tick", "/events"]):
        if topic == "/tick":
            ticks.append((m["t"], m["x_d"], m["y_d"]))
        elif m.get("kind") == "start":
            starts[m["reason"]] = m["t"]
        elif m.get("to") in ("SAFE_STOP", "FAULT"):
            stops.append(m)
    assert set(starts) == {"approach:figure8", "figure8"}, starts
    assert starts["figure8"] > starts["approach:figure8"] + 5.0
    assert not stops, stops
    # the factory-default bench F9P, configured by the service, gave its heading as
    # UBX-NAV-RELPOSNED (it sends no HDT then)
    gnss = json.loads((out / "hil" / "service_summary.json").read_text())["devices"]["gnss"]
    assert gnss["relposned"] > 50 and gnss["relposned_no_heading"] == 0
    truth = np.load(out / "hil" / "truth.npz")
    tt = truth["t"]
    x0, y0, phi0 = Figure8().sample(0.0)[:3]
    k = int(np.searchsorted(tt, starts["figure8"]))
    assert math.hypot(truth["x_true"][k] - x0, truth["y_true"][k] - y0) < 0.15  # at the start
    assert abs(math.remainder(truth["phi_true"][k] - phi0, math.tau)) < 0.2
    # and it drives the figure-8: true position against the reference, from 3 s in
    t = np.array([r[0] for r in ticks])
    xd = np.array([np.nan if r[1] is None else r[1] for r in ticks])
    yd = np.array([np.nan if r[2] is None else r[2] for r in ticks])
    sel = (t > starts["figure8"] + 3.0) & np.isfinite(xd)
    assert sel.sum() > 1500  # several seconds of the figure-8
    err = np.hypot(np.interp(t[sel], tt, truth["x_true"]) - xd[sel],
                   np.interp(t[sel], tt, truth["y_true"]) - yd[sel])
    assert err.max() < 0.3
