"""Loop-service timing against real peers.

- A short real-time run of ``tmrctl run`` (S7 peer in its own process, CAN card on
  udp_multicast, GNSS on a pty) must stay within a deadline-miss budget. Generous for a
  noisy shared VM; no maximum is asserted (the VM stalls about 1 % of 1 ms ticks).
- Exact reaction times with :class:`Service` built in-process from real adapters (S7
  client against a real S7 server, the CAN card reader on a virtual bus fed by the card
  emulator) and ``Service.tick`` driven by a fake clock ``now = t0 + k * period``:
  stale encoders and a lost PLC link must lead to a zero torque command within a few
  ticks.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.devices.base import create
from tmrctl.firmware.devices.plc_blocks import PlcCommand
from tmrctl.firmware.service import Service
from tmrctl.hil.devices.encoder_card import EncoderCardEmulator
from tmrctl.hil.devices.s7_peer import S7Peer

from .service_rig import Rig

# ----------------------------------------------------------------- real-time budget


def test_real_time_run_stays_within_the_deadline_miss_budget(tmp_path):
    rig = Rig(tmp_path, plc_process=True)
    try:
        rig.start_service()
        rig.wait_state("DISARMED", timeout=15)
        assert rig.request("arm")["ok"]
        rig.wait_state("ARMED")
        before = rig.request("status")["status"]["timing"]
        time.sleep(5.0)
        st = rig.request("status")["status"]
        tm = st["timing"]
        ticks = tm["ticks"] - before["ticks"]
        assert ticks >= 0.8 * 5.0 * 500, tm  # the loop ran at its rate
        assert tm["overrun_share"] < 0.10, tm  # deadline-miss budget (VM alone: ~1 %)
        assert tm["lateness_p50_us"] < 1000.0, tm  # median wake-up within half a period
        rc, _, err = rig.stop_service()
        assert rc == 0, err
    finally:
        rig.close()


# ------------------------------------------------------------ exact, fake clock


class Wheels:
    """Both track sides as inertias driven by the command torques (closes the loop)."""

    def __init__(self, robot: dict) -> None:
        self.J = robot["J"] + robot["m"] * robot["r"] ** 2 / 2.0
        self.mu = robot["mu_w"]
        self.theta = [0.0, 0.0]
        self.w = [0.0, 0.0]

    def step(self, T_l: float, T_r: float, dt: float) -> None:
        for i, T in enumerate((T_l, T_r)):
            self.w[i] += (T - self.mu * self.w[i]) / self.J * dt
            self.theta[i] += self.w[i] * dt


class FakeClockService:
    """Service.tick with ``now = t0 + k * period``; real S7 and CAN card adapters.

    ``t0`` is taken from time.monotonic(), so the fake clock runs in the real loop's time
    base (the adapters' background threads use it). The CAN card emulator publishes one
    cycle right before each tick while ``frames_on``; on the virtual bus the frames are
    there at once, so the tick count is exact.
    """

    def __init__(self, plc_port: int, **safety: object) -> None:
        cfg = config_mod.load(base={
            "plc": {"port": plc_port}, "gnss": {"enabled": False}, "safety": safety,
            "service": {"control_socket": "", "telemetry_socket": "", "record": False}})
        channel = f"timing-test-{os.getpid()}-{id(self)}"
        enc = create("encoder", "can_card", interface="virtual", channel=channel,
                     counts_per_rev=cfg["robot"]["counts_per_rev"],
                     stale_after_s=cfg["encoder"]["stale_after"])
        plc = create("plc", "s7", host="127.0.0.1", port=plc_port,
                     timeout_s=cfg["plc"]["timeout"])
        self.emu = EncoderCardEmulator(interface="virtual", channel=channel)
        self.svc = Service(cfg, devices={"plc": plc, "encoder": enc})
        self.wheels = Wheels(cfg["robot"])
        self.period = self.svc.period
        self.t0 = time.monotonic()
        self.k = 0
        self.frames_on = True
        self.svc.start_devices()

    def tick(self) -> PlcCommand:
        svc, p = self.svc, self.period
        now = self.t0 + self.k * p
        if self.frames_on:
            self.emu.publish(now - self.t0, self.wheels.theta[0], self.wheels.theta[1])
        svc.t0_clock = self.t0
        svc.now = now
        svc.t = now - self.t0
        svc.tick(now, p)
        svc.sup.drain_events()
        cmd = svc.plc.command
        self.wheels.step(cmd.torque_l, cmd.torque_r, p)
        self.k += 1
        return cmd

    def state(self) -> str:
        return self.svc.sup.state.name

    def bring_up_running(self) -> PlcCommand:
        """DISARMED (the PLC connector needs real time) -> arm -> run the circle."""
        deadline = time.monotonic() + 10
        while self.state() != "DISARMED":
            assert time.monotonic() < deadline, self.svc.status()
            self.tick()
            time.sleep(0.001)
        for _ in range(20):
            self.tick()
        assert self.svc.handle_request("arm", {})["ok"]
        for _ in range(60):
            self.tick()
        assert self.state() == "ARMED"
        rep = self.svc.handle_request("start", {"trajectory": "circle"})
        assert rep["ok"], rep
        for _ in range(200):
            cmd = self.tick()
        assert self.state() == "RUNNING"
        assert cmd.enable and (cmd.torque_l != 0.0 or cmd.torque_r != 0.0)
        return cmd

    def close(self) -> None:
        for dev in self.svc.devices.values():
            dev.deactivate()
            dev.cleanup()
        self.emu.bus.shutdown()


@pytest.fixture
def s7_peer():
    peer = S7Peer().start()
    yield peer
    peer.stop()


@pytest.mark.parametrize("stale_ticks", [1, 3])
def test_stale_encoders_zero_the_torque_within_the_stale_ticks(s7_peer, stale_ticks):
    m = FakeClockService(s7_peer.port, encoder_stale_ticks=stale_ticks)
    try:
        m.bring_up_running()
        last_fresh = m.k - 1  # the previous tick got the last frame
        m.frames_on = False
        zero_at = None
        for _ in range(50):
            k = m.k
            cmd = m.tick()
            if cmd.torque_l == 0.0 and cmd.torque_r == 0.0:
                zero_at = k
                break
        assert zero_at is not None, "torque never went to zero"
        n = zero_at - last_fresh
        # data that missed stale_ticks ticks is still accepted; a stop within 3 more
        assert stale_ticks <= n <= stale_ticks + 3, n
        assert not cmd.enable
        st = m.svc.sup.status()
        assert m.state() == "SAFE_STOP" and "encoder" in st["reason"], st
    finally:
        m.close()


def start_peer_process(tmp: Path) -> tuple[subprocess.Popen[bytes], int]:
    portfile = tmp / "plc.port"
    proc = subprocess.Popen([sys.executable, "-m", "tmrctl.hil.devices.s7_peer", "--port",
                             "0", "--portfile", str(portfile)], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 15
    while not portfile.exists():
        assert proc.poll() is None and time.monotonic() < deadline, "S7 peer did not start"
        time.sleep(0.02)
    return proc, int(portfile.read_text())


@pytest.mark.parametrize("loss", ["killed", "hung"])
def test_plc_link_loss_zeroes_the_torque_within_3_ticks(tmp_path, loss):
    proc, port = start_peer_process(tmp_path)
    m = None
    try:
        m = FakeClockService(port)
        m.bring_up_running()
        if loss == "killed":
            proc.kill()
            proc.wait()
        else:
            proc.send_signal(signal.SIGSTOP)  # connection kept, no answers: I/O timeout
        cmds = []
        for _ in range(3):
            cmd = m.tick()
            cmds.append((cmd.torque_l, cmd.torque_r))
        assert (0.0, 0.0) in cmds, cmds
        assert not m.svc.plc.link_up
        # the supervisor goes to FAULT once no exchange worked for plc.link_grace
        grace_ticks = math.ceil(m.svc.link_grace / m.period) + 3
        for _ in range(grace_ticks):
            cmd = m.tick()
            assert cmd.torque_l == 0.0 and cmd.torque_r == 0.0
        assert m.state() == "FAULT", m.svc.sup.status()
    finally:
        if m is not None:
            m.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
        proc.wait()
