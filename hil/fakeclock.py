"""The loop service stepped tick by tick on a fake clock, against real adapters.

For exact reaction times in tests and benchmarks: ``Service.tick`` runs with ``now = t0 +
k * period`` while the S7 adapter talks to a real PLC peer and the CAN card adapter reads
a virtual bus fed by an encoder card emulator in this process (the frames are there at
once, so tick counts are exact). ``WheelPlant`` closes the loop: the command torques
drive both track sides, whose angles the emulated card reports.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.devices.base import create
from tmrctl.firmware.devices.plc.blocks import PlcCommand
from tmrctl.firmware.runtime.service import Service
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator


class WheelPlant:
    """Both track sides as inertias driven by the command torques (closes the loop).

    ``J_eff = J + m r^2 / 2`` per side, viscous ``mu_w`` and a small Coulomb drag; the
    pose is integrated from the sprocket speeds without slip.
    """

    def __init__(self, robot: dict[str, Any], phi0: float = 0.0, lifted: bool = False
                 ) -> None:
        self.r, self.b = robot["r"], robot["b"]
        self.lifted = lifted  # on stands: the sprockets alone, the hull stands still
        self.J = robot["J"] + (0.0 if lifted else robot["m"] * self.r ** 2 / 2.0)
        self.om = 0.0
        self.mu = robot["mu_w"]
        self.theta = [0.0, 0.0]
        self.w = [0.0, 0.0]
        self.x = self.y = 0.0
        self.phi = phi0

    def step(self, T_l: float, T_r: float, dt: float) -> None:
        for i, T in enumerate((T_l, T_r)):
            w = self.w[i]
            w += (T - self.mu * w - 0.3 * math.tanh(10.0 * w)) / self.J * dt
            self.w[i] = w
            self.theta[i] += w * dt
        if self.lifted:
            return
        v = self.r * (self.w[0] + self.w[1]) / 2.0
        om = self.om = self.r * (self.w[1] - self.w[0]) / self.b
        self.x += v * math.cos(self.phi) * dt
        self.y += v * math.sin(self.phi) * dt
        self.phi += om * dt

    @property
    def speed(self) -> float:
        return self.r * (self.w[0] + self.w[1]) / 2.0


class FakeClockService:
    """``Service.tick`` with ``now = t0 + k * period``; real S7 and CAN card adapters.

    ``t0`` is taken from time.monotonic(), so the fake clock runs in the real loop's time
    base (the adapters' background threads use it). The card emulator publishes one cycle
    right before each tick while ``frames_on``. ``safety`` overrides ``[safety]`` keys.
    """

    def __init__(self, plc_port: int, peer: Any = None, lifted: bool = False,
                 gyro: bool = False, encoder_sign_l: int = 1,
                 sections: dict[str, dict[str, Any]] | None = None, **safety: object
                 ) -> None:
        """``peer``: the in-process PLC peer, told the plant's sprocket speeds (the drive
        model, as the bench does); ``gyro``: the card sends the plant's yaw rate;
        ``encoder_sign_l`` -1: a left encoder that counts backwards."""
        cfg = config_mod.load(base={
            "plc": {"port": plc_port}, "gnss": {"enabled": False}, "safety": safety,
            "service": {"control_socket": "", "telemetry_socket": "", "record": False,
                        "require_recording": False},
            **(sections or {})})
        channel = f"fakeclock-{os.getpid()}-{id(self)}"
        enc = create("encoder", "can_card", interface="virtual", channel=channel,
                     counts_per_rev=cfg["robot"]["counts_per_rev"],
                     stale_after_s=cfg["encoder"]["stale_after"],
                     max_wheel_speed=cfg["robot"]["wheel_speed_max"])
        plc = create("plc", "s7", host="127.0.0.1", port=plc_port,
                     timeout_s=cfg["plc"]["timeout"])
        self.emu = EncoderCardEmulator(interface="virtual", channel=channel,
                                       sign_l=encoder_sign_l)
        self.svc = Service(cfg, devices={"plc": plc, "encoder": enc})
        self.plant = WheelPlant(cfg["robot"], lifted=lifted)
        self.peer = peer
        self.gyro = gyro
        self.period = self.svc.period
        self.t0 = time.monotonic()
        self.svc.t0_clock = self.t0  # loop time 0 at tick 0 of the fake clock
        self.k = 0
        self.frames_on = True
        self.svc.start_devices()

    def tick(self) -> PlcCommand:
        """One tick of the service; the plant follows its command. Returns the command."""
        svc, p = self.svc, self.period
        now = self.t0 + self.k * p
        if self.frames_on:
            self.emu.publish(now - self.t0, self.plant.theta[0], self.plant.theta[1],
                             self.plant.om if self.gyro else None)
        svc.step(now, p)
        svc.sup.drain_events()
        cmd = svc.plc.command
        brake = not cmd.brake_release or not cmd.enable
        T_l, T_r = (0.0, 0.0) if brake else (cmd.torque_l, cmd.torque_r)
        self.plant.step(T_l, T_r, p)
        if brake:  # the brakes hold the sprockets
            self.plant.w = [0.0, 0.0]
        if self.peer is not None:
            prog = self.peer.program
            prog.meas_speed_l, prog.meas_speed_r = self.plant.w
            prog.meas_torque_l, prog.meas_torque_r = T_l, T_r
        self.k += 1
        return cmd

    def state(self) -> str:
        return self.svc.sup.state.name

    def bring_up_running(self, run_ticks: int = 200) -> PlcCommand:
        """DISARMED (the PLC connector needs real time) -> arm -> the circle for
        ``run_ticks``; RuntimeError if any step is refused or it is not driving."""
        deadline = time.monotonic() + 15
        while self.state() != "DISARMED":
            if time.monotonic() > deadline:
                raise RuntimeError(f"not DISARMED: {self.svc.status()}")
            self.tick()
            time.sleep(0.001)
        for _ in range(20):
            self.tick()
        if not self.svc.handle_request("arm", {})["ok"]:
            raise RuntimeError("arm refused")
        for _ in range(60):
            self.tick()
        rep = self.svc.handle_request("start", {"trajectory": "circle"})
        if not rep["ok"]:
            raise RuntimeError(f"start refused: {rep}")
        cmd = self.svc.plc.command
        for _ in range(run_ticks):
            cmd = self.tick()
        if self.state() != "RUNNING" or not cmd.enable or (
                cmd.torque_l == 0.0 and cmd.torque_r == 0.0):
            raise RuntimeError(f"not driving: {self.state()}, {cmd.torque_l}")
        return cmd

    def ticks_to_zero(self, limit: int = 100) -> tuple[int, int]:
        """Ticks until the command torque is zero (1 = the first tick after the event),
        and until the supervisor left RUNNING; -1 where it did not happen."""
        zero = left = -1
        for i in range(1, limit + 1):
            cmd = self.tick()
            if zero < 0 and cmd.torque_l == 0.0 and cmd.torque_r == 0.0:
                zero = i
            if left < 0 and self.state() != "RUNNING":
                left = i
            if zero > 0 and left > 0:
                break
        return zero, left

    def close(self) -> None:
        for dev in self.svc.devices.values():
            dev.deactivate()
            dev.cleanup()
        self.emu.bus.shutdown()
