"""The receiver as in the field: configured at start by the service (bench F9P on a pty),
misconfiguration reported, refusals and silence as start-up errors naming the key."""

from __future__ import annotations

import os
import time

import pytest

from tests.rigs.service_rig import Rig
from tmrctl.firmware.devices.gnss.geodesy import LocalTangentPlane
from tmrctl.firmware.devices.gnss.ubx_config import RELPOSNED_KEY
from tmrctl.hil.peers.gnss.f9p import F9pEmulator
from tmrctl.hil.peers.gnss.nmea import SimFix


class F9pRig(Rig):
    """The service rig with the bench's F9P behind the pty instead of a bare sender."""

    def __init__(self, tmp, f9p: F9pEmulator, configure: bool, extra: str = "") -> None:
        self.f9p = f9p
        self.sent_epochs = 0
        self.heading: float | None = None  # simulated dual-antenna heading, ENU yaw
        super().__init__(tmp, extra=extra)
        text = self.cfg_path.read_text()
        self.cfg_path.write_text(text.replace("configure = false",
                                              f"configure = {str(configure).lower()}"))

    def _gnss(self) -> None:
        ltp = LocalTangentPlane(48.0, 11.0, 500.0)
        t0 = time.monotonic()
        k = 0
        while not self._stop:
            answer = self.f9p.feed(self.pty.receive(0.0), time.monotonic() - t0)
            if answer:
                self.pty.send_bytes(answer)
            t = k * 0.05
            if time.monotonic() - t0 >= t:
                k += 1
                if self.f9p.due(t):
                    sol = self.f9p.solution(t)
                    lat, lon, h = ltp.to_geodetic(0.001 * k, 0.0, 0.0)
                    fix = SimFix(36000.0 + t, lat, lon, h, sol.quality, std_east=0.01,
                                 std_north=0.01, std_up=0.02, speed_mps=0.0,
                                 heading_rad=self.heading)
                    self.pty.send_bytes(b"".join(self.f9p.sentences(fix)))
                    self.sent_epochs += 1
            time.sleep(0.005)


def _wait_check(rig: Rig, timeout: float = 15.0) -> dict:
    deadline = time.monotonic() + timeout
    st: dict = {}
    while time.monotonic() < deadline:
        try:
            st = rig.request("status")["status"]
            if st["gnss"]["fix_check"] is not None:
                return st
        except Exception:  # noqa: BLE001 - not up yet
            pass
        time.sleep(0.1)
    raise AssertionError(f"no fix check verdict; last status {st}")


def test_service_configures_a_factory_default_receiver(tmp_path):
    f9p = F9pEmulator()  # 1 Hz, 5 decimals, GSV/GSA, no GST
    rig = F9pRig(tmp_path, f9p, configure=True)
    try:
        rig.start_service()
        st = _wait_check(rig)
        assert st["gnss"]["fix_check"] == ""
        assert f9p.acks >= 15 and f9p.naks == 0
        assert f9p.config["CFG_RATE_MEAS"] == 100 and f9p.config["CFG_NMEA_HIGHPREC"] == 1
        assert f9p.config["CFG_MSGOUT_NMEA_ID_GST_UART1"] == 1
        assert f9p.config["CFG_MSGOUT_NMEA_ID_GSV_UART1"] == 0
        assert f9p.config[RELPOSNED_KEY] == 0  # no dual-antenna heading configured
        n0 = rig.sent_epochs
        time.sleep(1.0)
        assert 8 <= rig.sent_epochs - n0 <= 12  # 10 Hz
        code, _out, err = rig.stop_service()
        assert code == 0
        assert "receiver configured" in err and "misconfigured" not in err
    finally:
        rig.close()


def test_dual_antenna_heading_comes_from_relposned(tmp_path):
    """sensors.heading: the service turns NAV-RELPOSNED on (acknowledged) and its
    heading reaches the estimator; the receiver sends no HDT then."""
    f9p = F9pEmulator()
    rig = F9pRig(tmp_path, f9p, configure=True, extra="[sensors]\nheading = true")
    rig.heading = -2.0  # ENU yaw: facing south-south-west (compass 204.6 deg)
    try:
        rig.start_service()
        st = _wait_check(rig)
        assert st["gnss"]["fix_check"] == "" and f9p.naks == 0
        assert f9p.config[RELPOSNED_KEY] == 1
        assert RELPOSNED_KEY in f9p.valsets[-2]  # acknowledged before the baud rate
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            pose = rig.request("status")["status"]["pose"]
            if abs(pose[2] - rig.heading) < 0.01:
                break
            time.sleep(0.1)
        assert abs(pose[2] - rig.heading) < 0.01, pose
        code, _out, err = rig.stop_service()
        assert code == 0 and "UBX-NAV-RELPOSNED" in err
    finally:
        rig.close()


def test_unconfigured_factory_receiver_is_reported(tmp_path):
    rig = F9pRig(tmp_path, F9pEmulator(), configure=False)
    try:
        rig.start_service()
        st = _wait_check(rig)
        verdict = st["gnss"]["fix_check"]
        assert "1.0 Hz" in verdict and "5-decimal" in verdict
        _code, _out, err = rig.stop_service()
        assert "receiver misconfigured (gnss.configure = false)" in err
    finally:
        rig.close()


@pytest.mark.parametrize("case", ["silent", "nak"])
def test_configuration_failure_is_one_line_naming_the_key(tmp_path, case):
    if case == "silent":
        rig = Rig(tmp_path)  # a bare pty: answers nothing
        rig.cfg_path.write_text(rig.cfg_path.read_text().replace(
            "configure = false", "configure = true\nconfig_timeout = 0.2"))
    else:  # 50 Hz is beyond the receiver: CFG-RATE-MEAS 20 ms is refused
        rig = F9pRig(tmp_path, F9pEmulator(), configure=True,
                     extra="[sensors]\ngnss_rate = 50.0")
    try:
        rig.start_service()
        _out, err = rig.svc.communicate(timeout=20)
        assert rig.svc.returncode == 2
        line = [ln for ln in err.splitlines() if "CFG-RATE-MEAS" in ln]
        assert len(line) == 1 and "Traceback" not in err
        assert ("did not acknowledge" if case == "silent" else "ACK-NAK") in line[0]
    finally:
        rig.close()


def test_loose_password_file_is_refused_at_start(tmp_path):
    pw = tmp_path / "ntrip.pw"
    pw.write_text("s3cret!\n")
    os.chmod(pw, 0o644)
    rig = Rig(tmp_path, extra=f'[gnss.ntrip]\nenabled = true\nhost = "127.0.0.1"\n'
                              f'mountpoint = "BENCH"\nuser = "robot"\n'
                              f'password_file = "{pw}"')
    try:
        rig.start_service()
        _out, err = rig.svc.communicate(timeout=20)
        assert rig.svc.returncode == 2
        assert "mode 0644 is too open" in err and "Traceback" not in err
        assert "s3cret" not in err and "robot" not in err
    finally:
        rig.close()


def _child_cmdlines(pid: int) -> list[str]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    out.append(f.read().replace(b"\0", b" ").decode(errors="replace"))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _ntrip_extra(port: int, password_file: str = "", mountpoint: str = "BENCH") -> str:
    return (f'[gnss.ntrip]\nenabled = true\nhost = "127.0.0.1"\nport = {port}\n'
            f'mountpoint = "{mountpoint}"\nuser = "robot"\npassword_file = "{password_file}"\n'
            "backoff_min = 0.2\nbackoff_max = 0.8\ntimeout = 1.0\n")


@pytest.mark.parametrize("case", ["password", "mountpoint", "unreachable"])
def test_caster_refusal_is_one_line_in_status_and_log_and_retried(tmp_path, case):
    from tests.firmware.devices.test_ntrip import Ticker
    from tmrctl.hil.peers.gnss.ntrip_caster import BenchCaster
    from tmrctl.hil.peers.gnss.rtcm_base import BaseStation

    caster = BenchCaster(BaseStation(48.0, 11.0, 500.0), user="robot", password="right")
    ticker = Ticker(caster)
    pw = tmp_path / "pw"
    pw.write_text("right\n" if case != "password" else "wrong-one\n")
    os.chmod(pw, 0o600)
    port = caster.port
    if case == "unreachable":
        ticker.close()  # nobody listens there any more
    want = {"password": "credentials refused", "mountpoint": "no such mountpoint",
            "unreachable": "unreachable"}[case]
    rig = Rig(tmp_path, extra=_ntrip_extra(port, str(pw),
                                           "NOPE" if case == "mountpoint" else "BENCH"))
    try:
        rig.start_service()
        rig.wait_state("DISARMED", timeout=15)
        time.sleep(2.5)
        # the companion's command line (readable by every local user) holds no credential
        lines = _child_cmdlines(rig.svc.pid)
        assert any("tmrctl.firmware.devices.gnss.ntrip" in c for c in lines), lines
        assert not any("robot" in c for c in lines), lines
        st = rig.request("status")["status"]["gnss"]["corrections"]
        assert st["state"] == "error" and want in st["message"]
        assert "retrying in" in st["message"] and "\n" not in st["message"]
        assert st["age_s"] is not None and st["frames"] == 0
        _code, _out, err = rig.stop_service()
        lines = [ln for ln in err.splitlines() if want in ln]
        assert lines and all("retrying in" in ln for ln in lines)
        for secret in ("robot", "right", "wrong-one", "Basic"):
            assert secret not in err and secret not in st["message"]
    finally:
        rig.close()
        if case != "unreachable":
            ticker.close()


def test_hostile_caster_does_not_disturb_the_loop(tmp_path):
    from tests.firmware.devices.test_ntrip import Hostile

    flood = Hostile("flood")
    # the PLC peer in its own process: the flood's sender thread here would otherwise
    # slow the PLC's answers through this process's GIL, which is not the loop's doing
    rig = Rig(tmp_path, plc_process=True, extra=_ntrip_extra(flood.port))
    try:
        rig.start_service()
        rig.wait_state("DISARMED", timeout=15)
        shares = []  # as tests/firmware/runtime/test_service_timing.py: up to three 5 s windows
        for _ in range(3):
            before = rig.request("status")["status"]["timing"]
            time.sleep(5.0)
            tm = rig.request("status")["status"]["timing"]
            ticks = tm["ticks"] - before["ticks"]
            skipped = tm["skipped"] - before["skipped"]
            shares.append((tm["overruns"] - before["overruns"] + skipped) / (ticks + skipped))
            if shares[-1] < 0.10:
                break
        st = rig.request("status")["status"]["gnss"]["corrections"]
        assert flood.sent > 2**20  # it did flood
        assert shares[-1] < 0.10, (shares, tm)
        assert ticks >= 0.8 * 5.0 * 500
        assert st["state"] == "error", st  # the flood was cut; reconnects go on
        rc, _, err = rig.stop_service()
        assert rc == 0, err
        assert "more than corrections (64 kB/s limit)" in err
    finally:
        rig.close()
        flood.close()


def test_probe_gnss_configure_reports_each_key_and_the_check(tmp_path):
    import subprocess
    import sys
    import threading

    from tmrctl.hil.peers.gnss.pty import PtyGnss

    f9p = F9pEmulator()
    stop = threading.Event()
    with PtyGnss() as pty:
        def serve() -> None:  # the bench receiver on the pty, in real time
            t0 = time.monotonic()
            k = 0
            while not stop.is_set():
                t = time.monotonic() - t0
                answer = f9p.feed(pty.receive(0.005), t)
                if answer:
                    pty.send_bytes(answer)
                while k * 0.05 <= t:
                    tk = k * 0.05
                    k += 1
                    if f9p.due(tk):
                        fix = SimFix(36000.0 + tk, 48.1 + 1e-7 * k, 11.5, 520.0,
                                     std_east=0.01, std_north=0.01, std_up=0.02,
                                     heading_rad=-2.0)
                        pty.send_bytes(b"".join(f9p.sentences(fix)))

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        try:
            r = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "probe", "gnss",
                                "--port", pty.port, "--configure", "--heading",
                                "--duration", "4"],  # configuration, then 12 fixes
                               capture_output=True, text=True, timeout=60)
        finally:
            stop.set()
            th.join(2)
    assert r.returncode == 0, r.stderr
    assert "configure: CFG_RATE_MEAS = 100: ACK" in r.stdout
    assert "configure: CFG_NMEA_HIGHPREC = 1: ACK" in r.stdout
    assert "check: 10 Hz high-precision fixes, as configured" in r.stdout
    assert f9p.config["CFG_RATE_MEAS"] == 100
    assert f"configure: {RELPOSNED_KEY} = 1: ACK" in r.stdout
    assert "heading=-2.0000 rad" in r.stdout  # the fixes carry RELPOSNED's heading


def test_probe_ntrip_sourcetable_and_stream(tmp_path):
    import subprocess
    import sys

    from tests.firmware.devices.test_ntrip import Ticker
    from tmrctl.hil.peers.gnss.ntrip_caster import BenchCaster
    from tmrctl.hil.peers.gnss.rtcm_base import BaseStation

    caster = BenchCaster(BaseStation(48.1, 11.5, 520.0))
    tk = Ticker(caster, speed=5.0)
    try:
        cmd = [sys.executable, "-m", "tmrctl.host.cli", "probe", "ntrip", "--caster",
               f"127.0.0.1:{caster.port}"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        assert r.returncode == 0 and r.stdout.startswith("STR;BENCH;"), r.stderr
        r = subprocess.run([*cmd, "--mountpoint", "BENCH", "--duration", "1.5"],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        for mt in ("1005", "1077", "1097", "1127", "1230"):
            assert f"RTCM {mt}:" in r.stdout
        assert "base station 42: lat 48.10000000 lon 11.50000000" in r.stdout
        r = subprocess.run([*cmd, "--mountpoint", "NOPE"], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2 and "no such mountpoint" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    finally:
        tk.close()
