"""Recovery, degraded start and PC-PLC consistency: the real bench (`tmrctl hil`, real
time) and the real service (`tmrctl run`) as processes, driven over the control socket."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tmrctl.firmware import config as config_mod
from tmrctl.firmware.cli import ctl as ctl_client
from tmrctl.hil import bench as bench_mod


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Site:
    """A bench config with fixed ports, and the service config that goes with it."""

    def __init__(self, tmp: Path, extra: str = "") -> None:
        self.tmp = tmp
        self.work = tmp / "bench"
        self.work.mkdir()
        self.ctl = str(tmp / "ctl.sock")
        self.plc_port = _free_tcp_port()
        self.can_port = bench_mod.free_udp_port()
        self.bench_toml = tmp / "bench.toml"
        self.bench_toml.write_text(f"""
[bench]
plc_port = {self.plc_port}
can_port = {self.can_port}
[safety]
encoder_stale_ticks = 10  # a loaded CI machine: not what these tests are about
[plc]
timeout = 0.05
watchdog = 0.3
link_grace = 0.2
[service]
control_socket = "{self.ctl}"
telemetry_socket = "{tmp / 'tel.sock'}"
log_dir = "{tmp / 'logs'}"
record = false
require_recording = false
realtime = false
status_period = 0.2
{extra}
""")
        self.cfg = config_mod.load(self.bench_toml)
        self.bench: subprocess.Popen[str] | None = None
        self.svc: subprocess.Popen[str] | None = None

    def planned_service_toml(self) -> Path:
        """The service.toml the bench will write, before the bench ever ran."""
        ep = {"plc": {"interface": "s7", "host": "127.0.0.1", "port": self.plc_port},
              "encoder": {"channel": bench_mod.CAN_GROUP, "port": self.can_port},
              "gnss": {"port": str(self.work / "gnss")}, "lockstep": ""}
        path = self.tmp / "planned.toml"
        bench_mod.write_service_toml(path, self.cfg, ep)
        return path

    def start_bench(self, *sets: str) -> dict:
        self.bench = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.host.cli", "hil", "--config", str(self.bench_toml),
             "--workdir", str(self.work), "--duration", "120",
             *[x for s in sets for x in ("--set", s)]],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        line = self.bench.stdout.readline()
        assert line, self.bench.stderr.read()
        return json.loads(line)

    def stop_bench(self) -> None:
        assert self.bench is not None
        self.bench.send_signal(signal.SIGTERM)
        self.bench.communicate(timeout=15)
        self.bench = None

    def start_service(self, config: Path) -> None:
        self.svc = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.host.cli", "run", "--config", str(config)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)

    def request(self, cmd: str, **args: object) -> dict:
        return ctl_client.request(self.ctl, cmd, **args)

    def status(self, timeout: float = 15.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.request("status")["status"]
            except ctl_client.ControlConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def wait(self, pred, timeout: float = 15.0) -> dict:  # noqa: ANN001
        deadline = time.monotonic() + timeout
        st = self.status()
        while not pred(st):
            if time.monotonic() > deadline:
                raise AssertionError(f"condition not reached; last status {st}")
            time.sleep(0.1)
            st = self.status()
        return st

    def close(self) -> tuple[int, str]:
        out = ""
        rc = 0
        for proc in (self.svc, self.bench):
            if proc is None:
                continue
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                _, err = proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
                _, err = proc.communicate(timeout=5)
            if proc is self.svc:
                rc, out = proc.returncode, err
        self.svc = self.bench = None
        return rc, out


def _state(want: str):  # noqa: ANN202
    return lambda st: st["supervisor"]["state"] == want


def _all_healthy(st: dict) -> bool:
    return not st["missing"] and all(v == "OK" for v in st["devices"].values())


@pytest.fixture
def site(tmp_path):
    s = Site(tmp_path)
    yield s
    s.close()


def test_service_before_bench_then_bench_restart_under_armed(site):
    """Degraded start: no devices, status lists them, arm refused; the bench comes up:
    healthy, arm works. The bench restarts under the ARMED service: FAULT, the links come
    back by themselves, reset gives DISARMED, arm works. One service process throughout."""
    site.start_service(site.planned_service_toml())
    st = site.status()
    assert st["supervisor"]["state"] == "STARTING"
    assert set(site.wait(lambda s: len(s["missing"]) == 3)["device_health"]) == {
        "plc", "encoder", "gnss"}
    missing = " ".join(site.status()["missing"])
    assert "plc LOST" in missing and "Connection refused" in missing
    assert "gnss LOST" in missing
    refused = site.request("arm")
    assert not refused["ok"] and "plc LOST" in refused["error"]
    pid = site.svc.pid

    site.start_bench()
    site.wait(lambda s: _all_healthy(s) and s["supervisor"]["state"] == "DISARMED", 20)
    assert site.request("arm")["ok"], site.status()
    site.wait(_state("ARMED"))

    site.stop_bench()  # the bench goes away under the ARMED service
    st = site.wait(_state("FAULT"), 5)
    assert "PLC link lost" in st["supervisor"]["reason"]
    assert site.request("disarm")["ok"]  # accepted in every state
    refused = site.request("reset")
    assert not refused["ok"] and "link still down" in refused["error"]

    site.start_bench()  # same ports, same GNSS link: the adapters reconnect by themselves
    st = site.wait(_all_healthy, 20)
    assert st["supervisor"]["state"] == "FAULT"  # latched until the operator resets
    assert site.request("reset")["ok"]
    site.wait(_state("DISARMED"))
    assert site.request("arm")["ok"], site.status()
    site.wait(_state("ARMED"))
    assert site.svc.pid == pid and site.svc.poll() is None  # never restarted
    rc, err = site.close()
    assert rc == 0, err
    # one line per link change, no per-retry flood from snap7
    assert err.count("Connection refused") <= 4, err
    assert "snap7" not in err, err
    assert "refused arm: cannot arm: plc LOST" in err


def test_plc_watchdog_differing_from_the_config_refuses_arm_with_both_values(tmp_path):
    s = Site(tmp_path)
    try:
        s.start_bench("plc.watchdog=0.08")  # the bench's PLC: 80 ms, the service: 50 ms
        cfg = tmp_path / "bench" / "service.toml"
        text = cfg.read_text().replace("watchdog = 0.08", "watchdog = 0.05")
        assert text != cfg.read_text()
        svc_cfg = tmp_path / "svc.toml"
        svc_cfg.write_text(text)
        s.start_service(svc_cfg)
        s.wait(lambda st: _all_healthy(st) and st["supervisor"]["state"] == "DISARMED", 20)
        r = s.request("arm")
        assert not r["ok"]
        assert "PLC watchdog time 80 ms differs from plc.watchdog = 50 ms" in r["error"]
        assert s.status()["supervisor"]["state"] == "DISARMED"
    finally:
        s.close()


def test_bench_service_toml_drives_the_bench_as_it_is(site):
    """`tmrctl hil` writes service.toml beside endpoints.json; `tmrctl run` takes it."""
    site.start_bench()
    cfg = site.work / "service.toml"
    assert (site.work / "endpoints.json").exists()
    loaded = config_mod.load(cfg)
    assert loaded.plc.port == site.plc_port
    assert Path(loaded.gnss.port).resolve() == Path(
        json.loads((site.work / "endpoints.json").read_text())["gnss"]["pty"])
    mode = os.stat(loaded.gnss.port).st_mode & 0o777
    assert mode == 0o660
    site.start_service(cfg)
    site.wait(lambda st: _all_healthy(st) and st["supervisor"]["state"] == "DISARMED", 20)
    assert site.request("arm")["ok"]
    site.wait(_state("ARMED"))


# A loaded CI machine (the bench is a Python process beside the service on 2 shared
# cores): late frames and slow PLC replies are not what this test is about. Bench and
# service get the same PLC watchdog, so the PC-PLC check still holds.
LOADED_MACHINE = ("safety.encoder_stale_ticks=10", "plc.timeout=0.05", "plc.watchdog=0.3",
                  "plc.link_grace=0.2")


def test_the_example_config_drives_the_bench_through_tmrctl_run(tmp_path):
    """docs/examples/tmrctl.toml with its SITE values replaced by the bench's: the bench
    runs the same file (its PLC then has the example's watchdog and torque limit)."""
    import re

    example = Path(__file__).resolve().parents[3] / "docs" / "examples" / "tmrctl.toml"
    text = example.read_text()
    s = Site(tmp_path)
    site = {
        r'^host = "192\.168\.0\.10"': 'host = "127.0.0.1"',
        r"^port = 102\b": f"port = {s.plc_port}",
        r'^interface = "socketcan"': 'interface = "udp_multicast"',
        r'^channel = "can0"': f'channel = "{bench_mod.CAN_GROUP}"\nport = {s.can_port}',
        r'^port = "/dev/serial/by-id/[^"]*"': f'port = "{s.work / "gnss"}"',
        r'^control_socket = "[^"]*"': f'control_socket = "{s.ctl}"',
        r'^telemetry_socket = "[^"]*"': f'telemetry_socket = "{tmp_path / "tel.sock"}"',
        r'^log_dir = "[^"]*"': f'log_dir = "{tmp_path / "logs"}"',
    }
    for pattern, repl in site.items():
        text, n = re.subn(pattern, repl, text, count=1, flags=re.M)
        assert n == 1, pattern
    cfg = tmp_path / "site.toml"
    cfg.write_text(text)
    assert config_mod.load(cfg).plc.port == s.plc_port
    try:
        s.bench_toml = cfg
        # the bench puts the robot at the start of the circle the operator then starts
        # (the example's reduced limits are for paths at its trajectory.speed, 0.5 m/s)
        s.start_bench(f"bench.plc_port={s.plc_port}", f"bench.can_port={s.can_port}",
                      "sim.trajectory=circle", *LOADED_MACHINE[2:])
        s.svc = subprocess.Popen(
            [sys.executable, "-m", "tmrctl.host.cli", "run", "--config", str(cfg),
             *[x for kv in LOADED_MACHINE for x in ("--set", kv)]],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        s.wait(lambda st: _all_healthy(st) and st["supervisor"]["state"] == "DISARMED", 20)
        assert s.request("arm")["ok"], s.status()
        s.wait(_state("ARMED"))
        r = s.request("start", trajectory="circle")
        assert r["ok"], r
        time.sleep(3.0)
        st = s.status()
        assert st["supervisor"]["state"] in ("RUNNING", "DEGRADED"), st["supervisor"]["reason"]
        assert st["trajectory"] == "circle"
        assert s.request("stop")["ok"]
    finally:
        rc, err = s.close()
    assert rc == 0, err
    assert list((tmp_path / "logs").glob("*.mcap"))  # the example's recorder wrote a log
