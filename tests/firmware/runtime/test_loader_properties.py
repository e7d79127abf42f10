"""Property-based tests (issue 11) of the two file loaders every tool shares: the TOML
config with its schema (tmrctl.firmware.config) and the CSV trajectory loader
(tmrctl.firmware.control.reference). Whatever the bytes, a loader returns a validated result or
raises its own error with lines that name the problem; valid content round-trips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from tmrctl.firmware import config
from tmrctl.firmware.control import reference

FAST = settings(max_examples=120, deadline=None,
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])

NUMERIC = [(s, k, spec) for s, keys in config.SCHEMA.items() for k, spec in keys.items()
           if isinstance(spec.default, int | float) and not isinstance(spec.default, bool)]


def _write(tmp: Path, name: str, data: bytes) -> Path:
    p = tmp / name
    p.write_bytes(data)
    return p


# ----------------------------------------------------------------------------- TOML
@FAST
@given(st.binary(max_size=400) | st.text(max_size=300).map(str.encode))
def test_any_bytes_as_a_config_give_a_config_or_problem_lines(tmp_path, data):
    path = _write(tmp_path, "c.toml", data)
    try:
        cfg = config.load(path)
    except config.ConfigError as e:
        assert e.problems and all(line and "\n" not in line for line in e.problems)
        assert all(len(line) < 400 for line in e.problems)
        return
    assert set(config.as_dict(cfg)) == set(config.SCHEMA)


def _toml_value(v: float | int) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return repr(v)


@FAST
@given(st.sampled_from(NUMERIC), st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                           st.integers(-10**30, 10**30)))
def test_a_number_is_taken_exactly_when_the_schema_allows_it(tmp_path, item, value):
    section, key, spec = item
    path = _write(tmp_path, "c.toml", f"[{section}]\n{key} = {_toml_value(value)}\n".encode())
    is_int = isinstance(spec.default, int)
    ok = (math.isfinite(value) and (not is_int or float(value).is_integer())
          and (spec.lo is None or value >= spec.lo) and (spec.hi is None or value <= spec.hi))
    try:
        cfg = config.load(path)
    except config.ConfigError as e:
        # refused: the value itself, or a cross-key rule it broke (named too)
        assert any(f"{section}.{key}" in line or "must be below" in line
                   or "at most controller.inner_rate" in line for line in e.problems)
        if not ok:
            return
        assume(False)  # allowed alone, refused with the other defaults: not this property
    assert ok, f"{section}.{key} = {value!r} was taken"
    got = getattr(config.section(cfg, section), key)
    assert got == (int(value) if is_int else pytest.approx(float(value)))


@FAST
@given(st.text(max_size=60), st.text(max_size=60))
def test_set_overrides_never_escape_as_an_exception(key, value):
    try:
        config.load(overrides=[f"{key}={value}"])
    except config.ConfigError as e:
        assert e.problems


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 5000), st.sampled_from(["[", "{a=", "[[", "a.b"]))
def test_deep_or_huge_toml_is_a_document_or_a_problem_line(depth, opener):
    close = {"[": "]", "{a=": "}", "[[": "]]", "a.b": ""}[opener]
    text = ("x = " + opener * depth + "1" + close * depth + "\n" if opener != "a.b"
            else "[" + ".".join(["a"] * depth) + "]\n")
    try:
        doc = config.parse_toml(text.encode(), "deep.toml")
    except ValueError as e:
        assert "deep.toml" in str(e) and "\n" not in str(e)
    else:
        assert isinstance(doc, dict)
    if depth > 2000:  # deeper than the parser's recursion: always refused by name
        with pytest.raises(ValueError, match="nested too deeply|cannot read TOML"):
            config.parse_toml(("x = " + "[" * depth + "]" * depth).encode(), "deep.toml")
    digits = 4301 + depth
    with pytest.raises(ValueError, match="digits"):
        config.parse_toml(f"x = {'9' * digits}\n".encode(), "big.toml")


# ------------------------------------------------------------------------------ CSV
@FAST
@given(st.binary(max_size=400) | st.text(max_size=400).map(str.encode))
def test_any_bytes_as_a_trajectory_give_a_path_or_one_error(tmp_path, data):
    path = _write(tmp_path, "p.csv", data)
    try:
        traj = reference.from_csv(path)
    except reference.TrajectoryError as e:
        assert "\n" not in str(e)
        return
    assert math.isfinite(traj.duration) and 0 < traj.duration <= reference.MAX_SPAN_S
    assert all(math.isfinite(v) for v in traj.sample(traj.duration / 2))


# (t step in 10 ms units, dx, dy per 10 ms): up to ~113 m/s, around the loader's limit
ROWS = st.lists(st.tuples(st.integers(1, 50), st.floats(-0.8, 0.8), st.floats(-0.8, 0.8)),
                min_size=3, max_size=60)


@pytest.mark.filterwarnings("error")  # a path loads with one line or none, no library's
@FAST
@given(ROWS, st.booleans(), st.sampled_from(["\n", "\r\n"]))
def test_a_timed_path_reads_back_its_points_within_its_fit(tmp_path, rows, bom, eol):
    steps = [0] + [r[0] for r in rows[1:]]
    t = [float(v) for v in np.cumsum(steps) * 0.01]
    x = [float(v) for v in np.cumsum([0.0] + [r[0] * r[1] for r in rows[1:]])]
    y = [float(v) for v in np.cumsum([0.0] + [r[0] * r[2] for r in rows[1:]])]
    text = eol.join(["t,x,y", *(f"{ti!r},{xi!r},{yi!r}" for ti, xi, yi in zip(t, x, y,
                                                                            strict=True))])
    data = ("\ufeff" if bom else "") + text + eol
    path = _write(tmp_path, "p.csv", data.encode())
    too_fast = any(math.hypot(x[i + 1] - x[i], y[i + 1] - y[i]) > reference.MAX_SPEED
                   * (t[i + 1] - t[i]) for i in range(len(t) - 1))
    moves = any(math.hypot(x[i + 1] - x[i], y[i + 1] - y[i]) > 1e-3 * (t[i + 1] - t[i])
                for i in range(len(t) - 1))
    try:
        traj = reference.from_csv(path)
    except reference.TrajectoryError as e:
        # refused: too fast, never moving, too few rows for the fit, or a path the
        # smoothing fit cannot follow within its bound (named, with the deviation); one
        # line naming the file
        assert "\n" not in str(e) and path.name in str(e)
        assert too_fast or not moves or len(t) < 6 or "deviates" in str(e), str(e)
        return
    event("loaded")
    assert not too_fast
    assert traj.duration == pytest.approx(t[-1] - t[0], abs=1e-9)
    for ti, xi, yi in zip(t, x, y, strict=True):  # the fit, within its reported bound
        xs, ys = traj.sample(ti)[:2]
        assert math.hypot(xs - xi, ys - yi) <= traj.fit_bound + 1e-9


@FAST
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=6, max_size=12),
       st.sampled_from(["t,x,y", "x,y", "x,y,v"]))
def test_extreme_values_are_refused_by_line_or_give_a_finite_path(tmp_path, vals, header):
    n = len(header.split(","))
    lines = [",".join(repr(v) for v in vals[i:i + n]) for i in range(0, len(vals) - n + 1, n)]
    path = _write(tmp_path, "p.csv", "\n".join([header, *lines]).encode())
    try:
        traj = reference.from_csv(path)
    except reference.TrajectoryError as e:
        assert "\n" not in str(e) and path.name in str(e)
        return
    assert 0 < traj.duration <= reference.MAX_SPAN_S
    for k in range(5):
        assert all(math.isfinite(v) for v in traj.sample(k * traj.duration / 4))
