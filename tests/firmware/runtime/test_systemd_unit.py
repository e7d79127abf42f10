"""docs/systemd/tmrctl.service: `systemd-analyze verify` must print nothing, plus content rules.

`systemd-analyze verify` exits 0 on misspelt keys (it only warns), so the check fails on
ANY output, and a deliberately misspelt copy proves the check can fail.
"""

from __future__ import annotations

import inspect
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tmrctl.firmware.runtime.realtime import setup_realtime

UNIT = Path(__file__).resolve().parents[3] / "docs" / "systemd" / "tmrctl.service"
EXEC = "/usr/local/bin/tmrctl"


def systemd_analyze() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        pytest.fail(
            "systemd-analyze is not installed: `apt-get install -y systemd` "
            "(Debian/Ubuntu package 'systemd') is needed to check the unit file"
        )
    return path


def verify(text: str, tmp_path: Path, exec_path: str | None = None) -> tuple[int, str]:
    """Run `systemd-analyze verify` on ``text``, its ExecStart pointed at ``exec_path``.

    By default a fake executable in ``tmp_path`` (the real one is not installed here).
    """
    if exec_path is None:
        fake = tmp_path / "tmrctl"
        fake.write_text("#!/bin/sh\nexit 0\n")
        fake.chmod(0o755)
        exec_path = str(fake)
    assert EXEC in text
    unit = tmp_path / "tmrctl.service"
    unit.write_text(text.replace(EXEC, exec_path))
    env = dict(os.environ, SYSTEMD_LOG_COLOR="0", SYSTEMD_PAGER="")
    proc = subprocess.run(
        [systemd_analyze(), "verify", "--man=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    return proc.returncode, (proc.stdout + proc.stderr).strip()


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> every value (repeated keys kept in order)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            out.setdefault(section, {})
            continue
        assert section is not None, f"key outside a section: {line}"
        key, sep, value = line.partition("=")
        assert sep, f"not key=value: {line}"
        out[section].setdefault(key.strip(), []).append(value.strip())
    return out


@pytest.fixture(scope="module")
def unit_text() -> str:
    return UNIT.read_text()


def test_systemd_analyze_is_available():
    assert os.access(systemd_analyze(), os.X_OK)


def test_unit_verifies_without_any_output(unit_text, tmp_path):
    rc, output = verify(unit_text, tmp_path)
    assert rc == 0 and output == "", output


def test_misspelt_key_is_caught(unit_text, tmp_path):
    bad = unit_text.replace("\nWatchdogSec=", "\nWatchdogSecs=", 1)
    assert bad != unit_text
    rc, output = verify(bad, tmp_path)
    assert output != "" and "WatchdogSecs" in output  # rc is 0 here: output is the signal


def test_missing_executable_is_caught(unit_text, tmp_path):
    rc, output = verify(unit_text, tmp_path, exec_path=str(tmp_path / "no-such-binary"))
    assert output != "" and "no-such-binary" in output


def test_required_settings(unit_text):
    u = parse_unit(unit_text)
    s = u["Service"]

    def one(key: str) -> str:
        assert key in s, f"{key} missing"
        assert len(s[key]) == 1, f"{key} given more than once"
        return s[key][0]

    assert one("Type") == "notify"
    assert one("NotifyAccess") == "main"
    assert one("ExecStart") == f"{EXEC} run --config /etc/tmrctl/tmrctl.toml"
    assert one("WatchdogSec") == "2"
    assert one("Restart") == "on-failure"
    assert one("RestartSec") == "1"
    assert one("TimeoutStopSec") == "10"
    assert one("KillMode") == "control-group"
    assert one("LimitMEMLOCK") == "infinity"
    assert int(one("LimitRTPRIO")) == 90
    # the default control-thread priority must fit under the unit's RTPRIO limit
    default_prio = inspect.signature(setup_realtime).parameters["priority"].default
    assert default_prio <= int(one("LimitRTPRIO"))
    assert set(one("AmbientCapabilities").split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert one("User") == "tmrctl"
    assert "dialout" in one("SupplementaryGroups").split()
    assert one("RuntimeDirectory") == "tmrctl"
    assert one("RuntimeDirectoryMode") == "0750"
    assert one("LogsDirectory") == "tmrctl" and one("StateDirectory") == "tmrctl"
    families = set(one("RestrictAddressFamilies").split())
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"}
    for key, value in (
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("NoNewPrivileges", "yes"),
        ("PrivateTmp", "yes"),
        ("ProtectKernelTunables", "yes"),
    ):
        assert one(key) == value, key
    allowed = " ".join(s.get("DeviceAllow", []))
    for group in ("char-ttyACM", "char-ttyUSB"):
        assert group in allowed
    assert u["Install"]["WantedBy"] == ["multi-user.target"]


def test_settings_that_break_realtime_or_serial_are_absent(unit_text):
    s = parse_unit(unit_text)["Service"]
    assert "CPUSchedulingPolicy" not in s  # would make every thread FIFO (GIL fights)
    assert "CPUSchedulingPriority" not in s
    assert s.get("RestrictRealtime", ["no"]) == ["no"]  # yes forbids SCHED_FIFO
    assert s.get("PrivateDevices", ["no"]) == ["no"]  # yes hides /dev/ttyACM*
    assert "MemoryDenyWriteExecute" not in s
