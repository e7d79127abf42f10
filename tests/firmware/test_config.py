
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


# ---------------------------------------------------------------- the typed records


def test_the_generated_records_are_up_to_date_with_the_schema():
    from pathlib import Path

    from tmrctl.firmware import config_gen, config_records

    assert Path(config_records.__file__).read_text() == config_gen.source(), (
        "firmware/config_records.py is stale: run python -m tmrctl.firmware.config_gen")


def test_every_section_is_a_frozen_typed_record_with_the_schema_defaults():
    import dataclasses
    import typing

    cfg = config.load()
    for name, keys in config.SCHEMA.items():
        rec = config.section(cfg, name)
        assert isinstance(rec, config.SECTIONS[name])
        hints = typing.get_type_hints(type(rec))
        assert [f.name for f in dataclasses.fields(rec)] == list(keys)
        for key, spec in keys.items():
            value = getattr(rec, key)
            want = tuple(spec.default) if isinstance(spec.default, list) else spec.default
            assert value == want and type(value) is type(want), f"{name}.{key}"
            assert hints[key] is type(want) or typing.get_origin(hints[key]) is tuple
    assert cfg.gnss_ntrip.port == 2101 and cfg.sim.initial_offset == (0.0, 0.1, 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.robot.m = 20.0  # type: ignore[misc]
    with pytest.raises(AttributeError):  # slotted: no stray attributes
        object.__setattr__(cfg.robot, "mass", 20.0)
    with pytest.raises(TypeError):  # no mapping view: records are read by attribute
        cfg["robot"]  # type: ignore[index]


def test_replace_revalidates_and_leaves_the_original_alone():
    cfg = config.load()
    pid = config.replace(cfg, {"controller.type": "pid", "controller.kp": 12,
                               "gnss.ntrip.host": "caster.example"})
    assert pid.controller.type == "pid" and pid.controller.kp == 12.0
    assert type(pid.controller.kp) is float and pid.gnss_ntrip.host == "caster.example"
    assert cfg.controller.type == "smc" and cfg.gnss_ntrip.host == ""
    assert pid.robot == cfg.robot
    # the same one-line problems as --set, cross-key checks included
    for change, sets in ((({"robot.m": "abc"}), "robot.m=abc"),
                         ({"controller.typ": "x"}, "controller.typ=x"),
                         ({"controller.outer_rate": 900.0}, "controller.outer_rate=900"),
                         ({"sim.initial_offset": [1, 2]}, "sim.initial_offset=[1, 2]")):
        with pytest.raises(config.ConfigError) as got:
            config.replace(cfg, change)
        with pytest.raises(config.ConfigError) as want:
            config.load(overrides=[sets])
        assert got.value.problems == want.value.problems


def test_as_dict_and_from_dict_round_trip_and_read_old_logs_as_before():
    import json

    cfg = config.load(overrides=["robot.m=19.6", "sim.initial_offset=[0.5, 0, 0]"])
    d = config.as_dict(cfg)
    assert d["sim"]["initial_offset"] == [0.5, 0.0, 0.0] and d["gnss.ntrip"]["port"] == 2101
    assert config.from_dict(json.loads(json.dumps(d))) == cfg
    assert config.load(base=cfg) == cfg
    assert tomllib_loads(config.to_toml(cfg)) == d
    # a log of an older version: a section or key missing takes the default; an unknown
    # key is a problem naming it
    old = {"robot": {"m": 18.0}, "controller": {"type": "pid"}}
    got = config.from_dict(old)
    assert got.robot.m == 18.0 and got.controller.type == "pid" and got.robot.b == 0.65
    with pytest.raises(config.ConfigError, match="unknown key robot.mass"):
        config.from_dict({"robot": {"mass": 18.0}})


def tomllib_loads(text: str) -> dict:
    import tomllib

    doc = tomllib.loads(text)
    ntrip = doc["gnss"].pop("ntrip")
    return {**doc, "gnss.ntrip": ntrip}
