"""The example config, `tmrctl config keys --toml` / `example`, and docs that must agree
with the code (issue 12, findings 4 and 12)."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

from tmrctl.firmware import config
from tmrctl.firmware.cli.config_check import example_text
from tmrctl.firmware.io import telemetry as tm

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "examples" / "tmrctl.toml"
UNIT = (ROOT / "docs" / "systemd" / "tmrctl.service").read_text()


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tmrctl.host.cli", *args],
                          capture_output=True, text=True, timeout=60)


def test_config_keys_toml_is_valid_toml_of_every_default():
    p = _cli("config", "keys", "--toml")
    assert p.returncode == 0, p.stderr
    doc = tomllib.loads(p.stdout)
    names = set(doc) | {f"{sec}.{k}" for sec, body in doc.items()
                        for k, v in body.items() if isinstance(v, dict)}  # [gnss.ntrip]
    assert names == set(config.SCHEMA)
    assert doc["controller"]["slip_compensation"] is True  # `True` was not TOML
    # and it loads back as the defaults
    loaded = config.defaults()
    problems: list[str] = []
    config.merge(loaded, doc, "keys", problems)
    assert not problems and loaded == config.defaults()
    # the plain listing is valid TOML as well now
    assert tomllib.loads(_cli("config", "keys").stdout)


def test_the_example_passes_config_check_and_is_what_config_example_prints():
    p = _cli("config", "check", str(EXAMPLE))
    assert p.returncode == 0, p.stderr
    p = _cli("config", "example")
    assert p.returncode == 0 and p.stdout == EXAMPLE.read_text() == example_text()


def test_the_example_uses_the_units_paths_and_marks_every_site_value():
    cfg = config.load(EXAMPLE)
    assert "--config /etc/tmrctl/tmrctl.toml" in UNIT
    assert re.search(r"^RuntimeDirectory=tmrctl$", UNIT, re.M)
    assert cfg.service.control_socket.startswith("/run/tmrctl/")
    assert cfg.service.telemetry_socket.startswith("/run/tmrctl/")
    assert re.search(r"^LogsDirectory=tmrctl$", UNIT, re.M)
    assert cfg.service.log_dir == "/var/log/tmrctl"
    text = EXAMPLE.read_text()
    for key in ("host", "channel", "port = \"/dev/serial/by-id/", "origin_lat",
                "torque_max", "watchdog"):
        line = next(i for i, ln in enumerate(text.splitlines()) if ln.startswith(key))
        window = "\n".join(text.splitlines()[max(0, line - 3):line + 1])
        assert "SITE" in window, key


def test_docs_agree_with_the_code():
    assert config.SCHEMA["service"]["log_dir"].default == "/var/log/tmrctl"  # the unit's
    plc_md = (ROOT / "docs" / "plc.md").read_text()
    ms = config.SCHEMA["plc"]["timeout"].default * 1e3
    assert f"`plc.timeout` (default {ms:g} ms)" in plc_md
    assert "device_id" not in plc_md and "`plc.unit`" in plc_md
    tel = (ROOT / "docs" / "telemetry.md").read_text()
    assert f"## Wire format, version {tm.VERSION}" in tel
    assert f"| 4 | 1 | u8 | version | `{tm.VERSION}` |" in tel
    install = (ROOT / "docs" / "install.md").read_text()
    assert "frames from the drives" not in install
    host = (ROOT / "docs" / "host-tools.md").read_text()
    assert "On a robot log it exits 2" not in host
    bench = (ROOT / "hil" / "bench.py").read_text()
    assert "service.endpoints" not in bench and "service.toml" in bench
