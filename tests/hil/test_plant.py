import math
import re

import pytest

from tmrctl.firmware.control.robot import G, RobotParams
from tmrctl.hil.plant import PrescribedSlipPlant, TerrainPlant, janosi, slip_function
from tmrctl.hil.terrain import PRESETS, TerrainError, load

P = RobotParams()


def test_janosi_shape():
    assert janosi(0.0, 0.03) == 0.0
    assert janosi(1e-7, 0.03) == pytest.approx(1e-7 / 0.06, rel=1e-3)  # small-j slope 1/2K
    assert janosi(10.0, 0.03) == pytest.approx(1 - 0.003, rel=1e-3)
    assert janosi(-0.05, 0.03) == pytest.approx(-janosi(0.05, 0.03))


def drive_straight(plant, torque, seconds, dt=1e-3):
    for _ in range(int(seconds / dt)):
        plant.step(dt, torque, torque)
    return plant


def test_straight_run_reaches_the_janosi_steady_slip():
    ter = PRESETS["lawn"]
    pl = drive_straight(TerrainPlant(P, ter), 1.2, 12.0)
    # steady state: traction equals rolling resistance, and the slip is what the
    # shear law needs for that force: mu N (1 - K/j (1 - e^-j/K)) = mu_roll N, j = s L
    N = 0.5 * P.m * G
    F_need = ter.mu_roll * N
    assert pl.F_l == pytest.approx(F_need, rel=0.02)
    lo, hi = 1e-6, 0.5
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ter.mu * N * janosi(mid * P.L, ter.K) < F_need else (lo, mid)
    assert pl.s_l == pytest.approx(lo, rel=0.05)
    assert pl.w == pytest.approx(0.0, abs=1e-9) and abs(pl.y) < 1e-9
    # torque balance of eq 13 at steady speed
    assert 1.2 == pytest.approx(P.r * pl.F_l + P.mu_w * pl.w_l, rel=0.02)


def test_turning_is_resisted_and_makes_side_slip():
    ter = PRESETS["lawn"]
    pl = TerrainPlant(P, ter)
    for _ in range(8000):
        pl.step(1e-3, 0.5, 3.0)
    assert pl.w > 0.1  # right torque larger: counter-clockwise
    assert pl.s_r > 0.0 and pl.s_l < pl.s_r  # the outer track slips forward
    assert pl.v_y < 0.0  # slides out of the turn (eq 8)


def test_integration_converges_at_1khz():
    ter = PRESETS["asphalt"]  # the stiffest preset

    def run(dt):
        pl = TerrainPlant(P, ter)
        for k in range(int(4.0 / dt)):
            t = k * dt
            pl.step(dt, 2.0 + 1.5 * math.sin(3 * t), 2.0 + 1.5 * math.cos(2 * t))
        return pl

    a, b = run(1e-3), run(1e-4)
    assert math.hypot(a.x - b.x, a.y - b.y) < 0.005
    assert abs(a.phi - b.phi) < 0.005
    assert abs(a.w_l - b.w_l) < 0.05


def test_torque_limit_and_lag():
    pl = TerrainPlant(P, PRESETS["lawn"])
    pl.step(0.002, 100.0, -100.0)
    # one lag time constant: 63 % of the limited torque
    assert pl.T_l == pytest.approx(P.torque_max * (1 - math.exp(-1)), rel=1e-6)
    assert pl.T_r == pytest.approx(-pl.T_l)


def test_prescribed_plant_holds_the_slip_constraint():
    f = slip_function("0.2*cos(t)")
    pl = PrescribedSlipPlant(P, PRESETS["lawn"], f, f)
    for _ in range(3000):
        pl.step(1e-3, 3.0, 3.5)
    t = pl.t
    assert pl.s_l == pytest.approx(0.2 * math.cos(t))
    v_l, v_r = pl.v_x - 0.5 * P.b * pl.w, pl.v_x + 0.5 * P.b * pl.w
    assert v_l == pytest.approx(P.r * pl.w_l * (1 - pl.s_l), rel=1e-9)
    assert v_r == pytest.approx(P.r * pl.w_r * (1 - pl.s_r), rel=1e-9)
    assert pl.v_x > 0.5


@pytest.mark.parametrize("expr, needle", [("0.2*cos(", "0.2*cos("), ("foo(t)", "unknown name"),
                                          ("2.0", "allowed (-1, 1)"),
                                          ("0.1/(t-1)", "at t=0.9 s; allowed (-1, 1)"),
                                          ("0.1*sqrt(1-t)", "fails at t=1.0001 s")])
def test_bad_slip_expression(expr, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        slip_function(expr)


def test_terrain_presets_and_files(tmp_path):
    assert set(PRESETS) == {"asphalt", "lawn", "dry_sand", "wet_clay", "lawn_slope10", "mud"}
    assert PRESETS["lawn_slope10"].slope == 0.10 and PRESETS["lawn"].slope == 0.0
    f = tmp_path / "mud.toml"
    f.write_text('[terrain]\nname = "mud"\nmu = 0.3\nK = 0.04\nmu_roll = 0.15\nmu_t = 0.3\n')
    assert load(str(f)).name == "mud"
    f.write_text("[terrain]\nmu = nan\nK = 0.04\nmu_roll = 0.15\nmu_t = 0.3\nfoo = 1\n")
    with pytest.raises(TerrainError) as ei:
        load(str(f))
    assert "terrain.mu" in str(ei.value) and "foo" in str(ei.value)
    with pytest.raises(TerrainError, match="unknown terrain 'moon'"):
        load("moon")


def _rest_on(ter, phi, brake, seconds=10.0, dt=1e-3):
    pl = TerrainPlant(P, ter, phi=phi)
    pl.brake = brake
    for _ in range(round(seconds / dt)):
        pl.step(dt, 0.0, 0.0)
    return pl


@pytest.mark.parametrize("phi", [0.0, math.pi])
def test_a_10_percent_grade_rolls_a_free_robot_downhill_and_the_brakes_hold_it(phi):
    ter = PRESETS["lawn_slope10"]
    free = _rest_on(ter, phi, brake=False, seconds=3.0)
    # gravity along the slope (0.98 m/s^2) beats lawn's rolling resistance (0.68 m/s^2)
    assert free.x < -0.3  # downhill is -x whichever way it faces
    held = _rest_on(ter, phi, brake=True)
    # held sprockets: only the tracks' shear deformation gives way (millimetres)
    assert math.hypot(held.x, held.y) < 0.005
    assert held.w_l == 0.0 and held.w_r == 0.0
    flat = _rest_on(PRESETS["lawn"], phi, brake=False, seconds=3.0)
    assert math.hypot(flat.x, flat.y) < 1e-9  # no grade: nothing moves


def test_a_brake_weaker_than_the_load_slips():
    pl = TerrainPlant(P, PRESETS["lawn_slope10"])
    pl.brake = True
    pl.brake_torque = 0.1  # N m, below the 0.8 N m a sprocket needs on 10 %
    for _ in range(3000):
        pl.step(1e-3, 0.0, 0.0)
    assert pl.x < -0.1 and pl.w_l < 0.0


def test_terrain_file_slope_optional_and_bounded(tmp_path):
    f = tmp_path / "hill.toml"
    f.write_text("[terrain]\nmu = 0.6\nK = 0.03\nmu_roll = 0.07\nmu_t = 0.5\nslope = 0.2\n")
    assert load(str(f)).slope == 0.2
    f.write_text("[terrain]\nmu = 0.6\nK = 0.03\nmu_roll = 0.07\nmu_t = 0.5\nslope = 3\n")
    with pytest.raises(TerrainError, match="terrain.slope"):
        load(str(f))
def test_hull_grips_below_and_skids_above_the_lateral_friction():
    from tmrctl.hil.plant import lateral_velocity

    g = 9.81
    # grip: v |w| = 1 m/s^2 < mu_t g; the quasi-static side slip of eq 8 holds exactly
    assert lateral_velocity(0.0, -0.02, 1.0, 1.0, 0.5, 0.001) == pytest.approx(-0.02)
    # skid: v |w| = 6 m/s^2 > mu_t g = 4.9: the hull slides out of the turn
    vy = 0.0
    for _ in range(100):
        vy = lateral_velocity(vy, -0.3, 3.0, 2.0, 0.5, 0.001)
    assert vy == pytest.approx(-(6.0 - 0.5 * g) * 0.1, rel=1e-6)
    assert lateral_velocity(vy, -0.02, 1.0, 1.0, 0.5, 0.001) == -0.02  # grips again


def test_rolling_resistance_turns_the_hull():
    # equal torques, the hull turning on the spot to the left: the left track runs
    # backwards, its rolling resistance pushes it forwards, the right one's backwards, so
    # R_l - R_r < 0 brakes the left turn beyond the turning resistance alone
    ter = PRESETS["asphalt"]
    pl = TerrainPlant(P, ter)
    pl.w = 1.0
    pl.step(0.001, 0.0, 0.0)
    no_roll = TerrainPlant(P, type(ter)("x", ter.mu, ter.K, 0.0, ter.mu_t))
    no_roll.w = 1.0
    no_roll.step(0.001, 0.0, 0.0)
    assert pl.w < no_roll.w
