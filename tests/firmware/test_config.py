
import pytest

from tmrctl.firmware import config


def test_defaults_validate():
    cfg = config.load()
    assert cfg.robot.m == 16.3
    assert cfg.controller.inner_rate == 500.0
    assert cfg.sim.duration == 0.0  # the path's own length (one lap)


def test_set_override_and_types():
    cfg = config.load(overrides=["robot.m=19.6", "sim.terrain=dry_sand", "sensors.gyro=false"])
    assert cfg.robot.m == 19.6
    assert cfg.sim.terrain == "dry_sand"
    assert cfg.sensors.gyro is False


@pytest.mark.parametrize("bad, needle", [
    ("robot.mass=3", "unknown key robot.mass"),
    ("robt.m=3", "unknown section [robt]"),
    ("robot.m=nan", "robot.m"),
    ("robot.m=-1", "allowed: a number in [1, 500]"),
    ("controller.type=lqr", "one of 'smc', 'pid'"),
    ("sensors.gyro=3", "true or false"),
    ("robot.m", "expected section.key=value"),
])
def test_bad_values_name_the_key(bad, needle):
    with pytest.raises(config.ConfigError) as ei:
        config.load(overrides=[bad])
    assert needle in str(ei.value)


def test_every_problem_is_reported(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[robot]\nm = nan\nb = 99.0\n[controller]\nouter_rate = 900.0\n")
    with pytest.raises(config.ConfigError) as ei:
        config.load(f)
    text = str(ei.value)
    assert "robot.m" in text and "robot.b" in text and "outer_rate" in text
    assert len(ei.value.problems) == 3


def test_robot_file_bare_or_sectioned(tmp_path):
    bare = tmp_path / "r1.toml"
    bare.write_text("m = 20.0\nJ = 0.08\n")
    sect = tmp_path / "r2.toml"
    sect.write_text("[robot]\nm = 21.0\n")
    assert config.load(robot_file=bare).robot.J == 0.08
    assert config.load(robot_file=sect).robot.m == 21.0
    with pytest.raises(config.ConfigError, match="no such file"):
        config.load(robot_file=tmp_path / "missing.toml")


def test_malformed_toml(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[robot\nm = 1")
    with pytest.raises(config.ConfigError, match="cannot read TOML"):
        config.load(f)


def test_a_start_distance_beyond_the_tracking_limit_is_refused():
    # such a start would trip the tracking limit in its first tick (the soak found it)
    with pytest.raises(config.ConfigError, match="safety.start_distance.*tracking_error_limit"):
        config.load(overrides=["safety.start_distance=2.0"])
    cfg = config.load(overrides=["safety.start_distance=2.0", "safety.tracking_error_limit=3"])
    assert cfg.safety.start_distance == 2.0
