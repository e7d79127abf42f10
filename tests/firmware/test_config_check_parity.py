"""`config check` refuses what `tmrctl run` refuses before it starts, and `record`
refuses a status descriptor it cannot write to."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tmrctl.host.cli import main as cli_main


def _cfg(tmp_path, body: str):
    p = tmp_path / "c.toml"
    p.write_text(body)
    return p


@pytest.mark.parametrize("body,needle", [
    ('[service]\nautostart = "missing.csv"\ntrajectory_dir = "{d}"\n', "service.autostart"),
    ('[service]\ncontrol_socket = "{d}/plain"\n', "not a socket"),
])
def test_config_check_refuses_what_run_refuses(tmp_path, capfd, body, needle):
    (tmp_path / "plain").write_text("keep me\n")
    cfg = _cfg(tmp_path, body.format(d=tmp_path))
    assert cli_main(["config", "check", str(cfg)]) == 2
    err = capfd.readouterr().err
    assert needle in err and "Traceback" not in err
    assert (tmp_path / "plain").read_text() == "keep me\n"  # refused, never replaced
    # and run refuses the same config before it starts anything
    r = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "run", "--config", str(cfg),
                        "--set", "gnss.enabled=false"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def test_config_check_accepts_a_loadable_autostart_file(tmp_path, capfd):
    (tmp_path / "p.csv").write_text("x,y\n0,0\n5,0\n10,0\n")
    cfg = _cfg(tmp_path, f'[service]\nautostart = "p.csv"\ntrajectory_dir = "{tmp_path}"\n')
    assert cli_main(["config", "check", str(cfg)]) == 0, capfd.readouterr().err


@pytest.mark.parametrize("fd", ["999", "1"])
def test_record_refuses_a_status_fd_it_cannot_use(tmp_path, capfd, fd):
    code = cli_main(["record", "--socket", str(tmp_path / "t.sock"), "--out", str(tmp_path),
                     "--status-fd", fd])
    assert code == 2
    err = capfd.readouterr().err
    assert "--status-fd" in err and "Traceback" not in err
