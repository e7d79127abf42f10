"""Commissioning through the service (fake clock, real S7 peer, CAN card on a virtual
bus): jog with a deadman, the encoder/gyro/torque sign check on a correct and on a
miswired robot, and the torque step test on lifted tracks."""

from __future__ import annotations

import time

import pytest

from tmrctl.firmware.io.control_socket import RequestError, parse_request
from tmrctl.firmware.safety.commissioning import CommissionLimits, Jog, Measurements
from tmrctl.hil.fakeclock import FakeClockService
from tmrctl.hil.peers.plc.program import PlcProgram
from tmrctl.hil.peers.plc.s7 import S7Peer

RATE = 500.0


# The rig runs as fast as it can on a fake clock: a stall of this shared VM must neither
# trip the PLC's watchdog nor time an exchange out (a reconnect would take many fake ticks
# and end in FAULT), so both are long here, as in lockstep; the service is told the same
WATCHDOG_S = 1.0
PLC_TIMEOUT_S = 0.5


@pytest.fixture
def s7_peer():
    peer = S7Peer(PlcProgram(watchdog_s=WATCHDOG_S)).start()
    yield peer
    peer.stop()


def armed(peer, sections: dict | None = None, **kw) -> FakeClockService:
    sections = dict(sections or {})
    sections["plc"] = {"watchdog": WATCHDOG_S, "timeout": PLC_TIMEOUT_S, "link_grace": 0.5}
    m = FakeClockService(peer.port, peer=peer, sections=sections, **kw)
    deadline = time.monotonic() + 15
    while m.state() != "DISARMED":
        assert time.monotonic() < deadline, m.svc.status()
        m.tick()
        time.sleep(0.001)
    for _ in range(20):
        m.tick()
    assert m.svc.handle_request("arm", {})["ok"]
    for _ in range(60):
        m.tick()
    assert m.state() == "ARMED"
    return m


def commission(m: FakeClockService, task: str, **args) -> dict:
    return m.svc.handle_request("commission", {"task": task, **args})


def run_until_report(m: FakeClockService, limit_s: float = 20.0) -> dict:
    """Tick until the task reports; the report gains the finishing tick's command."""
    for _ in range(int(limit_s * RATE)):
        cmd = m.tick()
        rep = commission(m, "report")
        if rep["running"] is None and rep["report"] is not None:
            return {**rep["report"], "last_command": cmd}
    raise AssertionError("no report")


def test_jog_is_limited_and_its_deadman_stops_then_brakes(s7_peer):
    m = armed(s7_peer, sections={"commission": {"jog_speed": 0.2, "deadman_s": 0.1}})
    try:
        rep = commission(m, "jog", speed=1.0, yaw_rate=0.0)
        assert rep["ok"] and "limited to 0.2" in rep["message"]
        assert m.state() == "COMMISSIONING"
        last = 0
        for k in range(500):  # 1 s of jogging, refreshed every 20 ms
            if k % 10 == 0:
                assert commission(m, "jog", speed=1.0)["ok"]
                last = m.k
            cmd = m.tick()
            assert cmd.brake_release and cmd.enable
        speed = m.plant.v_x
        assert 0.15 <= speed <= 0.21, speed  # at the jog limit, not the asked 1 m/s
        deadline_k = last + round(0.1 * RATE)  # the tick at which the refresh is missed
        stop_k = None
        while m.k < deadline_k + 20:
            m.tick()
            if stop_k is None and m.svc.commission.task.stopping:
                stop_k = m.k
        assert stop_k is not None and stop_k - deadline_k <= 3, (stop_k, deadline_k)
        rep = run_until_report(m)
        assert rep["ended"].startswith("deadman")
        assert m.state() == "ARMED"
        cmd = rep["last_command"]  # the task ends at standstill with the brakes on
        assert not cmd.brake_release and cmd.torque_l == 0.0 and cmd.torque_r == 0.0
        assert abs(m.plant.v_x) <= 0.01
    finally:
        m.close()


def test_jog_refresh_after_the_deadman_is_refused_until_it_ends(s7_peer):
    m = armed(s7_peer, sections={"commission": {"deadman_s": 0.05}})
    try:
        assert commission(m, "jog", left=0.1, right=0.1)["ok"]
        for _ in range(100):
            m.tick()
        rep = commission(m, "jog", left=0.1, right=0.1)
        assert not rep["ok"] or m.state() == "ARMED"
        assert not commission(m, "encoders")["ok"] or m.state() == "ARMED"
    finally:
        m.close()


def test_commissioning_is_refused_unless_armed(s7_peer):
    m = armed(s7_peer)
    try:
        assert m.svc.handle_request("disarm", {})["ok"]
        m.tick()
        rep = commission(m, "encoders")
        assert not rep["ok"] and "needs ARMED" in rep["error"]
    finally:
        m.close()


@pytest.mark.parametrize("sign_l", [1, -1])
def test_encoder_check_finds_a_backwards_left_encoder(s7_peer, sign_l):
    # on the ground: one track alone pivots the robot on lawn at 3 N m (1 N m does not)
    m = armed(s7_peer, sections={"commission": {"test_torque": 3.0}}, gyro=True,
              encoder_sign_l=sign_l)
    try:
        assert commission(m, "encoders")["ok"]
        rep = run_until_report(m)
        assert "aborted" not in rep, m.svc.sup.status()["reason"]
        ch = rep["checks"]
        assert ch["right"]["encoder_sign"] == "right", rep
        assert ch["right"]["torque_sign"] == "right"
        assert ch["right"]["counts_per_rev"] == "right"
        if sign_l == 1:
            assert ch["left"]["encoder_sign"] == "right"
            assert ch["gyro_sign"] == "right"
            assert rep["fixes"] == [] and rep["all_right"]
        else:
            assert ch["left"]["encoder_sign"] == "WRONG"
            assert any(f.startswith('encoder.left_direction = "reversed"')
                       for f in rep["fixes"]), rep["fixes"]
            assert not rep["all_right"]
        assert m.state() == "ARMED" and not rep["last_command"].brake_release, \
            m.svc.sup.status()["reason"]
    finally:
        m.close()


def test_encoder_check_says_when_the_gyro_could_not_be_judged(s7_peer):
    m = armed(s7_peer, gyro=True, lifted=True)
    try:
        assert commission(m, "encoders")["ok"]
        rep = run_until_report(m)
        assert rep["checks"]["gyro_sign"].startswith("not checked")
        assert rep["checks"]["left"]["encoder_sign"] == "right"
    finally:
        m.close()


def test_torque_test_on_lifted_tracks_estimates_J_and_friction(s7_peer):
    J_true = 0.05
    m = armed(s7_peer, lifted=True, sections={"robot": {"J": J_true, "mu_w": 0.05},
                                              "commission": {"test_torque": 0.5,
                                                             "test_s": 0.4}})
    m.plant.coulomb = 0.3  # the rig's drivetrain: dry friction beside the viscous mu_w
    try:
        assert commission(m, "torque")["ok"]
        rep = run_until_report(m)
        assert "aborted" not in rep and "error" not in rep, (rep, m.svc.sup.status())
        for side in ("left", "right"):
            assert rep[side]["J"] == pytest.approx(J_true, rel=0.15), rep
            # the rig's drag is viscous 0.05 N m s plus a Coulomb 0.3 N m: both found
            assert rep[side]["coulomb"] == pytest.approx(0.3, rel=0.3), rep
        assert any(s.startswith("robot.J = ") for s in rep["suggest"])
        assert m.state() == "ARMED"
    finally:
        m.close()


def test_stop_ends_a_task_with_the_brakes(s7_peer):
    m = armed(s7_peer)
    try:
        assert commission(m, "torque")["ok"]
        for _ in range(50):
            m.tick()
        assert m.svc.handle_request("stop", {})["ok"]
        rep = run_until_report(m)
        assert "operator" in rep["aborted"]
        assert m.state() == "ARMED"
    finally:
        m.close()


def test_jog_limit_scales_both_tracks_together():
    lim = CommissionLimits(jog_speed=0.3, b=0.6)
    j = Jog(lim, 0.0)
    j.command(0.0, {"speed": 0.0, "yaw_rate": 5.0})  # a spin asking 1.5 m/s per track
    assert j.v_l == pytest.approx(-0.3) and j.v_r == pytest.approx(0.3)
    with pytest.raises(ValueError, match="finite"):
        j.command(0.0, {"speed": float("nan")})
    m = Measurements()
    for k in range(200):  # no refresh: the deadman stops it
        j.step(k * 0.002, 0.002, m)
    assert j.stopping


@pytest.mark.parametrize("line,needle", [
    (b'{"cmd": "commission"}', "task"),
    (b'{"cmd": "commission", "task": "dance"}', "task"),
    (b'{"cmd": "commission", "task": "jog", "speed": "fast"}', "finite"),
    (b'{"cmd": "commission", "task": "jog", "speed": 1e999}', "finite"),
    (b'{"cmd": "commission", "task": "jog", "trajectory": "x"}', "only valid for start"),
])
def test_commission_requests_are_validated(line, needle):
    with pytest.raises(RequestError, match=needle):
        parse_request(line)


@pytest.mark.parametrize("argv,needle", [
    (["jog", "--duration", "nan"], "finite"),
    (["jog", "--left", "0.1"], "--left and --right go together"),
    (["--socket", "/nonexistent/ctl.sock", "encoders"], "no control socket"),
])
def test_commission_client_errors_are_one_line_and_exit_2(capfd, argv, needle):
    from tmrctl.host.cli import main as cli_main

    try:
        code = cli_main(["commission", "--socket", "/nonexistent/ctl.sock", *argv]
                        if argv[0] != "--socket" else ["commission", *argv])
    except SystemExit as e:  # argparse's own usage errors
        code = e.code
    assert code == 2
    err = capfd.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err
