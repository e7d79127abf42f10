"""Closed-loop acceptance targets of the simulator issue (one figure-8 lap each)."""

import pytest

from tmrctl.firmware import config, metrics
from tmrctl.hil import sim

TERRAINS = ("asphalt", "lawn", "dry_sand", "wet_clay", "mud")
PAPER_PID = ("controller.kp=15", "controller.ki=1")  # Table 2; the default is the tuned PID


def lap(*sets):
    cfg = config.load(overrides=list(sets))
    sc = sim.build(cfg)
    res = sim.run(sc)
    m = metrics.compute(res.signals, sc.robot.torque_max)
    m["diverged"] = res.diverged
    m["sim_s"] = res.sim_s
    return m


@pytest.mark.parametrize("rate", [200, 500, 1000])
def test_prescribed_slip_ideal_smc_beats_the_paper(rate):
    m = lap("sim.plant=prescribed", f"controller.inner_rate={rate}")
    assert not m["diverged"] and m["sim_s"] == pytest.approx(31.416, abs=0.01)
    assert m["obs_max"] <= 0.01  # paper: 0.07
    assert m["ss_rms"] <= 0.015
    assert m["ss_max"] <= 0.03
    assert m["e_mean"] <= 0.02  # paper: 0.05
    assert m["e_max"] <= 0.25


@pytest.mark.parametrize("rate", [200, 500, 1000])
def test_lawn_rtk_smc_against_the_paper_pid(rate):
    smc = lap("sim.sensing=rtk", f"controller.inner_rate={rate}")
    pid = lap("sim.sensing=rtk", "controller.type=pid", *PAPER_PID,
              f"controller.inner_rate={rate}")
    assert not smc["diverged"] and not pid["diverged"]
    assert smc["ss_rms"] <= 0.02
    assert smc["ss_max"] <= 0.05  # paper's experiment: 0.08
    # with the crab-angle feed-forward in both laws (issue 13) the paper's PID gains
    # trail by 1.2-1.5 x (1.5-1.9 x before); docs/model.md 13
    assert pid["ss_rms"] >= 1.15 * smc["ss_rms"]
    # no chattering; at 200 Hz the SMC's yaw-rate loop (controller.k_yaw_rate, for a
    # sluggish hull) costs smoothness: 0.018 against the PID's 0.014 N m (docs/model.md 13.1)
    assert smc["torque_hp_rms"] <= (1.35 if rate == 200 else 1.0) * pid["torque_hp_rms"]


@pytest.mark.parametrize("seed", [2, 3])
def test_lawn_rtk_targets_hold_for_other_noise_seeds(seed):
    smc = lap("sim.sensing=rtk", f"sim.seed={seed}")
    pid = lap("sim.sensing=rtk", "controller.type=pid", *PAPER_PID, f"sim.seed={seed}")
    assert smc["ss_rms"] <= 0.02 and smc["ss_max"] <= 0.05
    assert pid["ss_rms"] >= 1.15 * smc["ss_rms"]  # see above
    assert smc["torque_hp_rms"] <= pid["torque_hp_rms"]


@pytest.mark.parametrize("terrain", TERRAINS)
@pytest.mark.parametrize("sensing", ["ideal", "rtk"])
def test_every_terrain_both_sensings(terrain, sensing):
    m = lap(f"sim.terrain={terrain}", f"sim.sensing={sensing}")
    assert not m["diverged"]
    assert m["ss_rms"] <= 0.03


def test_encoders_and_gnss_only_without_gyro():
    m = lap("sim.sensing=rtk", "sensors.gyro=false")
    assert not m["diverged"]
    assert m["ss_rms"] <= 0.05


def test_gyro_makes_the_estimate_better():
    with_gyro = lap("sim.sensing=rtk")
    without = lap("sim.sensing=rtk", "sensors.gyro=false")
    assert with_gyro["ss_rms"] < without["ss_rms"]


def test_without_slip_compensation_prescribed_slip_hurts():
    comp = lap("sim.plant=prescribed")
    none = lap("sim.plant=prescribed", "controller.slip_compensation=false")
    assert none["ss_rms"] > 1.5 * comp["ss_rms"]


def test_dual_antenna_heading_is_used():
    m = lap("sim.sensing=rtk", "sensors.heading=true", "sensors.gyro=false")
    assert not m["diverged"] and m["ss_rms"] <= 0.03
