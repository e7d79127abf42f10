"""Issue 11, findings 7 to 10: hostile or careless input to every `tmrctl` command gets one
line naming the problem and exit 2: never a traceback, a hang, or a silent success.

Commands that would start devices, a bench or a run are run as subprocesses with a
timeout (a regression is a hang, which the timeout turns into a failure); the others run
in process through ``tmrctl.host.cli.main`` (an exception escaping it is the traceback).
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tmrctl.host import cli
from tmrctl.host.log.scan import MAGIC

BINARY = bytes(random.Random(11).randrange(256) for _ in range(600))


def run_proc(*args: str, timeout: float = 60.0) -> tuple[int, str, str]:
    """``tmrctl ARGS`` in a subprocess; (exit code, stderr, stdout)."""
    p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", *args], capture_output=True,
                       text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    return p.returncode, p.stderr, p.stdout


def run_inproc(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``tmrctl ARGS`` through cli.main; (exit code, stderr, stdout)."""
    try:
        code = cli.main(list(args))
    except SystemExit as e:  # argparse errors
        code = e.code if isinstance(e.code, int) else 2
    out = capsys.readouterr()
    return code, out.err, out.out


def assert_refused(code: int, err: str, out: str, needle: str, max_lines: int = 1) -> None:
    """Exit 2, no traceback, and stderr is at most ``max_lines`` lines, one naming it."""
    text = err + out
    assert "Traceback" not in text, text
    assert code == 2, text
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert any(needle.lower() in ln.lower() for ln in lines), f"no line names {needle!r}:\n{text}"
    assert len(lines) <= max_lines, f"{len(lines)} lines on stderr:\n{err}"


# ------------------------------------------------------------------ files to feed the tools
@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("hostile")
    f: dict[str, Path] = {}

    def put(name: str, data: bytes | str) -> None:
        p = d / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        f[name] = p

    put("binary.toml", BINARY)
    put("latin1.toml", b'[sim]\nterrain = "caf\xe9"\n')
    put("deep.toml", "[sim]\nx = " + "[" * 2000 + "]" * 2000 + "\n")
    put("bigint.toml", "[robot]\nm = " + "7" * 4400 + "\n")
    put("binary.csv", BINARY)
    put("nul.csv", b"t,x,y\n0,0,0\n1,\x00,0\n2,2,0\n")
    put("span.csv", "t,x,y\n0,0,0\n5000000,1,0\n10000000,2,0\n")
    put("huge.csv", "t,x,y\n0,0,0\n1,1e308,0\n2,1e308,1e308\n")
    put("hugewp.csv", "x,y\n0,0\n1e308,0\n")
    put("slowwp.csv", "x,y,v\n0,0,1e-9\n10,0,1e-9\n")
    put("metrics.json", json.dumps({"e_max": "lots", "e_mean": 0.1, "controller": "smc"}))
    put("junk.mcap", MAGIC + BINARY)
    put("empty.mcap", b"")
    # the MCAP header record (opcode 1, length, profile "", library "x") and nothing more
    put("header.mcap", MAGIC + b"\x01" + (9).to_bytes(8, "little") + (0).to_bytes(4, "little")
        + (1).to_bytes(4, "little") + b"x")
    put("notasocket", "keep me\n")
    put("bom.csv", "\ufefft,x,y\n" + "".join(f"{0.1 * i:.1f},{0.1 * i:.2f},0\n"
                                              for i in range(40)))
    f["dir"] = d
    f["fifo"] = d / "fifo.csv"
    os.mkfifo(f["fifo"])  # nothing ever writes to it: a read would block forever
    f["fifo.toml"] = d / "fifo.toml"
    os.mkfifo(f["fifo.toml"])
    return f


# --------------------------------------------- tools that read input and stop (in process)
INPROC = [
    ("config check binary", ["config", "check", "{binary.toml}"], "binary.toml"),
    ("config check non-utf8", ["config", "check", "{latin1.toml}"], "UTF-8"),
    ("config check deep", ["config", "check", "{deep.toml}"], "nested"),
    ("config check bigint", ["config", "check", "{bigint.toml}"], "digits"),
    ("config --set bigint", ["config", "check", "/dev/null", "--set", "robot.m=" + "7" * 4400],
     "robot.m"),
    ("config check telemetry_udp", ["config", "check", "/dev/null", "--set",
                                    "service.telemetry_udp=garbage"], "telemetry_udp"),
    ("config check telemetry_udp port", ["config", "check", "/dev/null", "--set",
                                         'service.telemetry_udp="127.0.0.1:99999"'],
     "telemetry_udp"),
    ("config check lockstep_socket", ["config", "check", "/dev/null", "--set",
                                      'service.lockstep_socket="{notasocket}"'],
     "not a socket"),
    ("config check fifo", ["config", "check", "{fifo.toml}"], "not a regular file"),
    ("config check bench.can_port", ["config", "check", "/dev/null", "--set",
                                     "bench.can_port=80"], "bench.can_port"),
    ("sim --terrain fifo", ["sim", "--terrain", "{fifo.toml}"], "not a regular file"),
    ("config check /dev/zero", ["config", "check", "/dev/zero"], "bytes"),
    ("config NUL in a path", ["config", "check", "/dev/null", "--set",
                              'sim.trajectory="a\\u0000.csv"'], "control characters"),
    ("sim --config binary", ["sim", "--config", "{binary.toml}"], "binary.toml"),
    ("sim --robot binary", ["sim", "--robot", "{binary.toml}"], "binary.toml"),
    ("sim --terrain binary", ["sim", "--terrain", "{binary.toml}"], "binary.toml"),
    ("sim --terrain deep", ["sim", "--terrain", "{deep.toml}"], "deep.toml"),
    ("sim csv binary", ["sim", "--trajectory", "{binary.csv}"], "binary.csv"),
    ("sim csv nul", ["sim", "--trajectory", "{nul.csv}"], "nul.csv"),
    ("sim csv span", ["sim", "--trajectory", "{span.csv}"], "span.csv"),
    ("sim csv 1e308", ["sim", "--trajectory", "{huge.csv}"], "huge.csv"),
    ("sim csv waypoints 1e308", ["sim", "--trajectory", "{hugewp.csv}"], "hugewp.csv"),
    ("sim csv waypoints slow", ["sim", "--trajectory", "{slowwp.csv}"], "slowwp.csv"),
    ("sim --json missing dir", ["sim", "--duration", "0.5", "--json", "{dir}/no/such/m.json"],
     "does not exist"),
    ("sim --duration nan", ["sim", "--duration", "nan"], "sim.duration"),
    ("replay --from nan", ["replay", "{junk.mcap}", "--from", "nan"], "--from"),
    ("replay --to inf", ["replay", "{junk.mcap}", "--to", "inf"], "--to"),
    ("replay junk", ["replay", "{junk.mcap}"], "junk.mcap"),
    ("replay empty", ["replay", "{empty.mcap}"], "empty.mcap"),
    ("replay header only", ["replay", "{header.mcap}"], "header.mcap"),
    ("replay /dev/null", ["replay", "/dev/null"], "/dev/null"),
    ("replay fifo", ["replay", "{fifo}"], "not a regular file"),
    ("replay --csv --out file", ["replay", "{junk.mcap}", "--csv", "all", "--out",
                                 "{notasocket}"], "--out"),
    ("replay --json missing dir", ["replay", "{junk.mcap}", "--json", "{dir}/no/x.json"],
     "--json"),
    ("sim csv fifo", ["sim", "--trajectory", "{fifo}"], "not a regular file"),
    ("replay /dev/zero", ["replay", "/dev/zero"], "/dev/zero"),
    ("report junk", ["report", "{junk.mcap}"], "junk.mcap"),
    ("report empty", ["report", "{empty.mcap}"], "empty.mcap"),
    ("report header only", ["report", "{header.mcap}"], "header.mcap"),
    ("report string metric", ["report", "{metrics.json}"], "e_max"),
    ("report --from nan", ["report", "{metrics.json}", "--from", "nan"], "--from"),
]


def _fill(args: list[str], names: dict[str, Path | str]) -> list[str]:
    out = []
    for a in args:
        for k, v in names.items():
            a = a.replace("{" + k + "}", str(v))
        out.append(a)
    return out


@pytest.mark.parametrize("args, needle", [c[1:] for c in INPROC], ids=[c[0] for c in INPROC])
def test_refused_in_process(files, capsys, monkeypatch, tmp_path, args, needle):
    monkeypatch.chdir(tmp_path)  # sim writes runs/ here if it ever got that far
    code, err, out = run_inproc(capsys, *_fill(args, files))
    # config check lists every problem, then a count
    assert_refused(code, err, out, needle, 2 if args[0] == "config" else 1)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_csv_with_a_bom_is_read(files):
    from tmrctl.firmware.control import reference

    traj = reference.from_csv(files["bom.csv"])
    assert traj.duration == pytest.approx(3.9)
    assert traj.sample(2.0)[0] == pytest.approx(2.0, abs=1e-6)


# --------------------------- tools that would start devices, a bench or a run (subprocess)
PROC = [
    ("run --config binary", ["run", "--config", "{binary.toml}"], "binary.toml"),
    ("run --duration nan", ["run", "--config", "/dev/null", "--duration", "nan"],
     "--duration"),
    ("run --duration -1", ["run", "--config", "/dev/null", "--duration", "-1"], "--duration"),
    ("run telemetry_udp", ["run", "--config", "/dev/null", "--set",
                           "service.telemetry_udp=garbage"], "telemetry_udp"),
    ("hil --config binary", ["hil", "--config", "{binary.toml}"], "binary.toml"),
    ("hil bench.can_port", ["hil", "--duration", "1", "--workdir", "{tmp}/w", "--set",
                           "bench.can_port=80"], "bench.can_port"),
    ("hil --duration nan", ["hil", "--duration", "nan", "--workdir", "{tmp}/w"], "--duration"),
    ("hil --duration -1", ["hil", "--duration", "-1", "--workdir", "{tmp}/w"], "--duration"),
    ("hil --truth missing dir", ["hil", "--duration", "1", "--workdir", "{tmp}/w", "--truth",
                                 "{tmp}/no/such/t.npz"], "does not exist"),
    ("hil --workdir file", ["hil", "--duration", "1", "--workdir", "{notasocket}"],
     "not a directory"),
    ("demo --config binary", ["demo", "--config", "{binary.toml}"], "binary.toml"),
    ("demo missing trajectory", ["demo", "--trajectory", "{tmp}/nope.csv", "--out",
                                 "{tmp}/d"], "nope.csv"),
    ("demo missing terrain", ["demo", "--terrain", "{tmp}/nope.toml", "--out", "{tmp}/d"],
     "nope.toml"),
    ("demo lockstep plc-slow", ["demo", "--lockstep", "--fault", "plc-slow@2:1", "--out",
                                "{tmp}/d"], "plc-slow"),
    ("demo --duration nan", ["demo", "--duration", "nan", "--out", "{tmp}/d"], "duration"),
    # valid over the 2 s lap, not over the bench's 3 s more: the bench refuses, the demo
    # passes its exit code and its line on
    ("demo passes the bench's refusal on", ["demo", "--lockstep", "--duration", "2", "--set",
                                            "sim.plant=prescribed", "--set",
                                            'sim.slip_left="0.1*sqrt(3-t)"', "--out",
                                            "{tmp}/d"], "t=3.0001"),
    ("hil --lockstep plc-slow", ["hil", "--lockstep", "--fault", "plc-slow@2:1", "--workdir",
                                 "{tmp}/w"], "plc-slow"),
    ("ctl --timeout -1", ["ctl", "--socket", "{tmp}/ctl.sock", "--timeout", "-1", "status"],
     "--timeout"),
    ("ctl --timeout nan", ["ctl", "--socket", "{tmp}/ctl.sock", "--timeout", "nan", "status"],
     "--timeout"),
    ("record --rotate-mb -1", ["record", "--socket", "{tmp}/r.sock", "--out", "{tmp}/r",
                               "--rotate-mb", "-1"], "--rotate-mb"),
    ("record --flush-s nan", ["record", "--socket", "{tmp}/r.sock", "--out", "{tmp}/r",
                              "--flush-s", "nan"], "--flush-s"),
    ("record --duration -1", ["record", "--socket", "{tmp}/r.sock", "--out", "{tmp}/r",
                              "--duration", "-1"], "--duration"),
    ("record no source", ["record", "--out", "{tmp}/r"], "--socket"),
    ("record bad udp", ["record", "--udp", "nowhere", "--out", "{tmp}/r"], "HOST:PORT"),
    ("record missing metadata", ["record", "--socket", "{tmp}/r.sock", "--out", "{tmp}/r",
                                 "--metadata", "{tmp}/none.json"], "none.json"),
    ("record binary metadata", ["record", "--socket", "{tmp}/r.sock", "--out", "{tmp}/r",
                                "--metadata", "{binary.csv}"], "binary.csv"),
    ("record out is a file", ["record", "--socket", "{tmp}/r.sock", "--out",
                              "{notasocket}/x"], "notasocket"),
]


@pytest.mark.parametrize("args, needle", [c[1:] for c in PROC], ids=[c[0] for c in PROC])
def test_refused_in_a_subprocess(files, tmp_path, args, needle):
    code, err, out = run_proc(*_fill(args, {**files, "tmp": tmp_path}))
    # the demo says that the bench failed, then passes the bench's own line on
    assert_refused(code, err, out, needle, 2 if "passes" in needle or needle == "t=3.0001"
                   else 1)
    assert files["notasocket"].read_text() == "keep me\n"


def test_lockstep_socket_path_holding_a_file_is_refused_not_deleted(files, tmp_path):
    code, err, out = run_proc("run", "--config", "/dev/null", "--set",
                              f'service.lockstep_socket="{files["notasocket"]}"', "--set",
                              f'service.control_socket="{tmp_path}/ctl.sock"', "--set",
                              "service.record=false", "--duration", "1", timeout=60)
    assert_refused(code, err, out, "lockstep_socket")
    assert files["notasocket"].read_text() == "keep me\n"


def test_lockstep_socket_path_holding_a_stale_socket_is_reused(tmp_path):
    from tmrctl.firmware.runtime.lockstep import SocketLockstepClock

    path = tmp_path / "svc.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.close()  # a stale socket left by a killed service
    clock = SocketLockstepClock(str(path), 0.002, timeout_s=0.1)
    try:
        assert os.path.exists(path)
    finally:
        clock.close()
