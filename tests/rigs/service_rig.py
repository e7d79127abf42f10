"""A test rig for the loop service: real protocol peers on loopback, the service as a
separate process, the operator socket to drive it."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from tmrctl.firmware.cli import ctl as ctl_client
from tmrctl.firmware.devices.encoder.frames import open_bus
from tmrctl.firmware.devices.plc.blocks import PlcCommand, unpack_command_into
from tmrctl.hil.peers.encoder.can_card import EncoderCardEmulator
from tmrctl.hil.peers.gnss.nmea import SimFix
from tmrctl.hil.peers.gnss.pty import PtyGnss
from tmrctl.hil.peers.plc.s7 import PeerProcess


class Rig:
    """Peers in this process (S7 PLC, encoder card on udp_multicast, GNSS on a pty) or an
    S7 peer process; the service under test in a subprocess."""

    def __init__(self, tmp: Path, plc_process: bool = False, extra: str = "",
                 gnss: bool = True) -> None:
        self.tmp = tmp
        self.can_port = 20000 + (os.getpid() * 7 + int(time.time() * 1000)) % 20000
        self.plc_proc: PeerProcess | None = None
        self.peer = None
        if plc_process:
            self.plc_port = 0
            self.start_plc_process()
        else:
            from tmrctl.hil.peers.plc.s7 import S7Peer

            self.peer = S7Peer().start()
            self.plc_port = self.peer.port
        self.bus = open_bus("udp_multicast", "239.74.163.9", {"port": self.can_port})
        self.emu = EncoderCardEmulator(self.bus)
        self.theta = 0.0
        self.enc_silent = False
        self.gnss_pos = (0.0, 0.0)
        self.gnss_heading: float | None = None  # dual-antenna heading (HDT) when set
        self.gnss_on = gnss
        self.pty = PtyGnss()
        self._stop = False
        self._threads = [threading.Thread(target=self._encoders, daemon=True),
                         threading.Thread(target=self._gnss, daemon=True)]
        for th in self._threads:
            th.start()
        self.ctl = str(tmp / "ctl.sock")
        cfg = f"""
[plc]
interface = "s7"
port = {self.plc_port}
[encoder]
interface = "udp_multicast"
channel = "239.74.163.9"
port = {self.can_port}
[gnss]
port = "{self.pty.port}"
# a bare pty peer: it sends NMEA as set up by hand and answers no UBX
configure = false
origin_lat = 48.0
origin_lon = 11.0
origin_h = 500.0
[safety]
# the emulated card is a Python thread of the test process: on a loaded CI machine a
# frame is sometimes 10 ms late, which is not what these tests are about
encoder_stale_ticks = 10
[service]
control_socket = "{self.ctl}"
telemetry_socket = "{tmp / 'tel.sock'}"
log_dir = "{tmp / 'logs'}"
status_period = 0.2
{extra}
"""
        self.cfg_path = tmp / "svc.toml"
        self.cfg_path.write_text(cfg)
        self.svc: subprocess.Popen[str] | None = None

    def start_plc_process(self) -> None:
        """The S7 peer as a process; again on the same port after kill_plc()."""
        self.plc_proc = PeerProcess("s7", self.plc_port)
        self.plc_port = self.plc_proc.port

    def kill_plc(self) -> None:
        assert self.plc_proc is not None
        self.plc_proc.kill()

    def _encoders(self) -> None:
        t0 = time.monotonic()
        while not self._stop:
            if not self.enc_silent:
                self.emu.publish(time.monotonic() - t0, self.theta, self.theta, 0.0)
            time.sleep(0.002)

    def _gnss(self) -> None:
        from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane

        ltp = LocalTangentPlane(48.0, 11.0, 500.0)
        t_utc = 36000.0
        while not self._stop:
            if self.gnss_on:
                lat, lon, h = ltp.to_geodetic(self.gnss_pos[0], self.gnss_pos[1], 0.0)
                try:
                    self.pty.send(SimFix(t_utc=t_utc, lat_deg=lat, lon_deg=lon, height=h,
                                         heading_rad=self.gnss_heading))
                except OSError:
                    pass
            t_utc += 0.1
            time.sleep(0.1)

    def start_service(self, env: dict[str, str] | None = None,
                      sets: tuple[str, ...] = ()) -> None:
        self.svc = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.host.cli", "run", "--config", str(self.cfg_path),
             *sum((["--set", x] for x in sets), [])],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, **(env or {})}, start_new_session=True)

    def request(self, cmd: str, **args: object) -> dict:
        reply = ctl_client.request(self.ctl, cmd, **args)
        if cmd == "start":  # a file: the outcome once it is loaded
            reply = ctl_client.wait_for_start(self.ctl, reply)
        return reply

    def wait_state(self, want: str, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        last: dict = {}
        while time.monotonic() < deadline:
            try:
                last = self.request("status")["status"]
                if last["supervisor"]["state"] == want:
                    return last
            except ctl_client.ControlConnectionError:
                pass
            time.sleep(0.05)
        raise AssertionError(f"state {want} not reached; last status {last}")

    def plc_command(self) -> PlcCommand:
        cmd = PlcCommand()
        assert self.peer is not None
        unpack_command_into(bytes(self.peer.command_db), cmd)
        return cmd

    def stop_service(self, sig: int = 15, timeout: float = 15.0) -> tuple[int, str, str]:
        assert self.svc is not None
        self.svc.send_signal(sig)
        out, err = self.svc.communicate(timeout=timeout)
        return self.svc.returncode, out, err

    def close(self) -> None:
        self._stop = True
        for th in self._threads:
            th.join(2)
        if self.svc is not None:
            try:
                os.killpg(self.svc.pid, 9)  # the service and its recorder
            except ProcessLookupError:
                pass
            self.svc.communicate(timeout=10)
        if self.peer is not None:
            self.peer.stop()
        if self.plc_proc is not None:
            self.plc_proc.kill()
        self.bus.shutdown()
        self.pty.close()
