"""How `tmrctl demo` starts its processes: preloaded commands (``tmrctl --preload``) run
as if started with the arguments they get on stdin; a refused demo leaves nothing."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

TMRCTL = [sys.executable, "-m", "tmrctl.host.cli"]


def preloaded(command: str, stdin: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*TMRCTL, "--preload", command, "label"], input=stdin,
                          capture_output=True, text=True, timeout=60)


def test_a_preloaded_command_runs_as_if_started_with_its_arguments(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\ntype = 'nope'\n")
    direct = subprocess.run([*TMRCTL, "config", "check", str(bad)], capture_output=True,
                            text=True, timeout=60)
    late = preloaded("config", json.dumps(["check", str(bad)]) + "\n")
    assert direct.returncode != 0
    assert (late.returncode, late.stdout, late.stderr) == (
        direct.returncode, direct.stdout, direct.stderr)


@pytest.mark.parametrize("stdin", ["not json\n", '{"a": 1}\n', "[1, 2]\n"])
def test_a_preloaded_command_refuses_bad_arguments_in_one_line(stdin):
    p = preloaded("run", stdin)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0 and "JSON list of strings" in p.stderr


def test_a_preloaded_command_without_arguments_ends_quietly():
    p = preloaded("run", "")  # the demo gave up (a refused scenario): EOF
    assert (p.returncode, p.stdout, p.stderr) == (0, "", "")
    p = subprocess.run([*TMRCTL, "--preload", "nope"], input="", capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "nope" in p.stderr


def test_a_refused_scenario_leaves_no_workdir_and_no_process(tmp_path):
    out = tmp_path / "d"
    p = subprocess.run([*TMRCTL, "demo", "--lockstep", "--trajectory",
                        str(tmp_path / "nope.csv"), "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "nope.csv" in p.stderr
    assert not out.exists()
    # the preloaded bench and service end by themselves (EOF) once their imports are done
    deadline = time.monotonic() + 20.0
    while True:
        left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
        if left.stdout.strip() == "" or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert left.stdout.strip() == ""
