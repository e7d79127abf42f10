import math

import numpy as np
import pytest

from tmrctl.firmware.control import reference


def _numeric(traj, t, h=1e-4):
    a, b = traj.sample(t - h), traj.sample(t + h)
    return [(bb - aa) / (2 * h) for aa, bb in zip(a, b, strict=True)]


def test_figure8_matches_eq65_and_its_derivatives():
    f8 = reference.Figure8()
    assert f8.duration == pytest.approx(10 * math.pi)
    for t in (0.3, 5.0, 12.7, 20.0):
        x, y, phi, v, w, dv, dw = f8.sample(t)
        assert x == pytest.approx(5 * math.cos(0.2 * t + math.pi / 2))
        assert y == pytest.approx(3 * math.cos(0.4 * t + math.pi / 2))
        dx, dy, dphi, dvn, dwn = _numeric(f8, t)[:5]
        assert v == pytest.approx(math.hypot(dx, dy), rel=1e-6)
        assert phi == pytest.approx(math.atan2(dy, dx))
        assert w == pytest.approx(dphi, rel=1e-4, abs=1e-6)
        assert dv == pytest.approx(dvn, rel=1e-4, abs=1e-6)
        assert dw == pytest.approx(dwn, rel=1e-3, abs=1e-5)
    speeds = [f8.sample(t)[3] for t in np.linspace(0, f8.duration, 500)]
    assert min(speeds) == pytest.approx(0.68, abs=0.02)
    assert max(speeds) == pytest.approx(1.56, abs=0.01)


def test_circle_and_line():
    c = reference.Circle(2.0, 1.0)
    x, y, phi, v, w, _, _ = c.sample(math.pi)  # half way round... quarter of 2*pi*2/1
    assert math.hypot(x, y - 2.0) == pytest.approx(2.0)
    assert v == 1.0 and w == 0.5
    ln = reference.Line(0.5, 10.0)
    assert ln.duration == 20.0 and ln.sample(4.0)[:2] == (2.0, 0.0)


def test_timestamped_csv_reproduces_a_circle(tmp_path):
    t = np.linspace(0, 10, 401)
    f = tmp_path / "c.csv"
    f.write_text("t,x,y\n" + "\n".join(f"{a},{2*math.sin(a/2)},{2-2*math.cos(a/2)}"
                                       for a in t))
    tr = reference.make(str(f))
    x, y, phi, v, w, dv, dw = tr.sample(5.0)
    assert v == pytest.approx(1.0, rel=1e-3)
    assert w == pytest.approx(0.5, rel=1e-2)
    assert phi == pytest.approx(2.5 - 2 * math.pi if 2.5 > math.pi else 2.5, abs=1e-2)


def test_waypoints_with_speed(tmp_path):
    f = tmp_path / "w.csv"
    f.write_text("x,y,v\n0,0,0.5\n10,0,0.5\n10,10,1.0\n")
    tr = reference.make(str(f))
    assert tr.sample(4.0)[3] == pytest.approx(0.5, rel=1e-2)
    assert tr.duration == pytest.approx(10 / 0.5 + 10 / 0.75, rel=0.05)
    end = tr.sample(tr.duration)
    assert end[0] == pytest.approx(10.0, abs=0.05) and end[1] == pytest.approx(10, abs=0.3)


@pytest.mark.parametrize("text, needle", [
    ("", "empty file"),
    ("a,b\n1,2\n", "line 1: expected a header"),
    ("t,x,y\n0,0,0\n1,1\n", "line 3: expected 3 values"),
    ("t,x,y\n0,0,0\n1,abc,0\n2,2,0\n", "line 3: not a number"),
    ("t,x,y\n0,0,0\n0,1,0\n1,2,0\n", "strictly increasing"),
    ("x,y\n0,0\n0,0\n", "identical"),
])
def test_malformed_csv_names_the_problem(tmp_path, text, needle):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(reference.TrajectoryError, match=needle):
        reference.make(str(f))


def test_unknown_name():
    with pytest.raises(reference.TrajectoryError, match="unknown trajectory"):
        reference.make("spiral")


# ---------------------------------------------------------------- soft start (issue 12)
@pytest.mark.parametrize("inner", [reference.Figure8(), reference.Circle(2.0, 1.0),
                                   reference.Line(1.0, 30.0)])
def test_soft_start_leaves_standstill_without_a_step(inner):
    T = 2.0
    tr = reference.soft_start(inner, T)
    assert tr.name == inner.name and tr.duration == pytest.approx(inner.duration + T / 2)
    x0, y0, phi0, v0, w0, dv0, dw0 = tr.sample(0.0)
    assert (x0, y0, phi0) == pytest.approx(inner.sample(0.0)[:3])
    assert (v0, w0, dv0, dw0) == (0.0, 0.0, 0.0, 0.0)
    dt = 1e-3
    ts = [k * dt for k in range(int(3 * T / dt))]
    rows = [tr.sample(t) for t in ts]
    for i in (0, 1, 3, 4, 5, 6):  # x, y, v, w, v', w' continuous: no jump between samples
        col = [r[i] for r in rows]
        assert max(abs(b - a) for a, b in zip(col, col[1:], strict=False)) < 0.01
    # v' is v's derivative (consistently scaled feed-forward), through and after the ramp
    for k in range(10, len(ts) - 10, 97):
        dv_num = (rows[k + 1][3] - rows[k - 1][3]) / (2 * dt)
        assert rows[k][5] == pytest.approx(dv_num, abs=1e-3)
        dw_num = (rows[k + 1][4] - rows[k - 1][4]) / (2 * dt)
        assert rows[k][6] == pytest.approx(dw_num, abs=2e-3)
        # the position moves at v along phi
        vx = (rows[k + 1][0] - rows[k - 1][0]) / (2 * dt)
        vy = (rows[k + 1][1] - rows[k - 1][1]) / (2 * dt)
        assert math.hypot(vx, vy) == pytest.approx(rows[k][3], abs=1e-3)
    # after the ramp: the path at full speed, T/2 behind
    assert tr.sample(T + 1.0) == pytest.approx(inner.sample(T / 2 + 1.0))
    assert reference.soft_start(inner, 0.0) is inner
    with pytest.raises(reference.TrajectoryError):
        reference.SoftStart(inner, math.nan)
