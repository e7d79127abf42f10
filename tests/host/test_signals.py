"""One name per signal (issue 14): the simulator, its log, a loaded log, the telemetry
record and the bench's truth name the pose by tmrctl.firmware.signals, so nothing maps
one name into another (x, y, phi the estimate, *_true the truth)."""

from __future__ import annotations

import numpy as np

from tmrctl.firmware import config, metrics, signals
from tmrctl.firmware.io import telemetry as tm
from tmrctl.hil import sim, truthlog
from tmrctl.host.analysis import evaluate
from tmrctl.host.log import load as logload
from tmrctl.host.log import sim_log as simlog

POSE = (*signals.ESTIMATE, *signals.TRUTH)
MEASURED = (*signals.ESTIMATE, *signals.SPROCKET)  # what a robot's own log holds


def test_every_record_names_the_pose_by_the_vocabulary():
    assert set(POSE) <= set(sim.SIGNALS)
    assert set(POSE) <= set(tm.TICK_FIELDS)
    assert set(signals.TRUTH) <= set(tm.TICK_OPTIONAL)  # NaN on a robot
    assert set(signals.TRUTH) <= set(truthlog.FIELDS)
    assert not set(signals.ESTIMATE) & set(truthlog.FIELDS)  # the bench knows only truth
    assert set(signals.SPROCKET + signals.SPROCKET_TRUE) <= set(sim.SIGNALS)
    assert set(signals.SPROCKET) <= set(tm.TICK_FIELDS)
    assert set(signals.SPROCKET_TRUE) <= set(truthlog.FIELDS)
    assert not set(signals.SPROCKET) & set(truthlog.FIELDS)
    for names in (sim.SIGNALS, tm.TICK_FIELDS, truthlog.FIELDS, logload.TICK_COLUMNS):
        assert not {f"{k}_hat" for k in MEASURED} & set(names), names


def test_a_loaded_sim_log_has_the_sims_estimate_as_x_and_its_truth_as_x_true(tmp_path):
    cfg = config.load(overrides=["sim.duration=1.5", "sim.sensing='rtk'"])
    res, m = evaluate.run_one(cfg, "test", progress=False, engine="object")
    sig = res.signals
    path = simlog.write(tmp_path / "run.mcap", sig, res.cfg, res.info, m)
    got = logload.load(path).signals()
    for k in (*POSE, *signals.SPROCKET):
        np.testing.assert_array_equal(got[k], sig[k], err_msg=k)  # exact: repr round trip
    # the sim's w_l is the speed tracker's, as a robot's log holds, not the plant's
    assert not np.array_equal(sig["w_l"], sig["w_l_true"])
    # the sim's x is the controller's estimate, not the plant's pose (RTK sensing)
    assert not np.array_equal(sig["x"], sig["x_true"])
    assert float(np.max(np.hypot(sig["x"] - sig["x_true"], sig["y"] - sig["y_true"]))) < 0.5
    # both judge tracking on the truth, so the metrics agree
    assert signals.path_source(sig) == signals.path_source(got) == "true"
    for k, v in metrics.compute(got, cfg.robot.torque_max, cfg.robot.r,
                                cfg.observer.hold_speed).items():
        assert v == m[k], k


def test_actual_path_is_the_truth_where_known_else_the_estimate():
    n = 4
    sig = {"x": np.arange(n) * 1.0, "y": np.zeros(n), "x_true": np.arange(n) + 0.5,
           "y_true": np.ones(n)}
    assert signals.actual_path(sig)[0] is sig["x_true"]
    robot = {**sig, "x_true": np.full(n, np.nan), "y_true": np.full(n, np.nan)}
    assert signals.actual_path(robot)[0] is robot["x"]
    assert signals.path_source(robot) == "estimate"
    assert signals.actual_path(signals.without_truth(sig))[1] is sig["y"]
    assert signals.path_source({"x": np.zeros(0), "y": np.zeros(0), "x_true": np.zeros(0),
                                "y_true": np.zeros(0)}) == "estimate"
