"""The loop service stepped tick by tick on a fake clock, against real adapters.

For exact reaction times in tests and benchmarks: ``Service.tick`` runs with ``now = t0 +
k * period`` while the S7 adapter talks to a real PLC peer and the CAN card adapter reads
a virtual bus fed by an encoder card emulator in this process (the frames are there at
once, so tick counts are exact). ``robot_plant`` (the simulator's terrain plant) closes
the loop: the command torques drive the tracks, whose angles the emulated card reports.
"""

from __future__ import annotations

import os
import time
from typing import Any

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.config import Config
from tmrctl.firmware.devices.base import create
from tmrctl.firmware.devices.plc.blocks import PlcCommand
from tmrctl.firmware.runtime.service import Service
from tmrctl.hil import terrain as terrain_mod
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator
from tmrctl.hil.plant import LiftedPlant, Plant, TerrainPlant
from tmrctl.hil.sim import plant_params


def robot_plant(cfg: Config, lifted: bool = False, phi0: float = 0.0
                ) -> Plant:
    """The simulator's own plant for a fake-clock or benchmark loop: the terrain plant on
    ``sim.terrain`` (brakes modelled) or, ``lifted``, the robot on stands."""
    pp = plant_params(cfg)
    ter = terrain_mod.load(cfg.sim.terrain)
    if lifted:
        return LiftedPlant(pp, ter, phi=phi0)
    plant = TerrainPlant(pp, ter, cfg.sim.sigma, phi=phi0)
    plant.brake_torque = cfg.sim.brake_torque
    return plant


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
                     counts_per_rev=cfg.robot.counts_per_rev,
                     stale_after_s=cfg.encoder.stale_after,
                     max_wheel_speed=cfg.robot.wheel_speed_max)
        plc = create("plc", "s7", host="127.0.0.1", port=plc_port,
                     timeout_s=cfg.plc.timeout)
        self.emu = EncoderCardEmulator(interface="virtual", channel=channel,
                                       sign_l=encoder_sign_l)
        self.svc = Service(cfg, devices={"plc": plc, "encoder": enc})
        self.plant = robot_plant(cfg, lifted)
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
            pl = self.plant
            self.emu.publish(now - self.t0, pl.theta_l, pl.theta_r, pl.w if self.gyro else None)
        svc.step(now, p)
        svc.sup.drain_events()
        cmd = svc.plc.command
        brake = not cmd.brake_release or not cmd.enable
        T_l, T_r = (0.0, 0.0) if brake else (cmd.torque_l, cmd.torque_r)
        pl = self.plant
        pl.brake = brake
        pl.step(p, T_l, T_r)
        if brake and isinstance(pl, LiftedPlant):  # the brakes hold the free sprockets
            pl.w_l = pl.w_r = 0.0
        if self.peer is not None:
            prog = self.peer.program
            prog.meas_speed_l, prog.meas_speed_r = pl.w_l, pl.w_r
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
