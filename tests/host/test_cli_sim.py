"""`tmrctl sim` end to end, and its handling of bad input (exit 2, one clear error)."""

import json
import subprocess
import sys

import pytest

from tmrctl.firmware import config
from tmrctl.host.log.mcap_log import iter_messages
from tmrctl.host.log.scan import read_metadata


def tmrctl(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "tmrctl.host.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=240)


def test_sim_writes_metrics_figures_and_log(tmp_path):
    out = tmp_path / "run"
    js = tmp_path / "m.json"
    p = tmrctl("sim", "--duration", "8", "--sensing", "rtk", "--out", str(out),
               "--json", str(js), "--set", "robot.m=19.6")
    assert p.returncode == 0, p.stderr
    assert "Maximum error" in p.stdout and "SMC" in p.stdout
    m = json.loads((out / "metrics.json").read_text())
    for key in ("e_max", "e_mean", "e_mse", "ss_rms", "ss_max", "obs_max", "obs_rms",
                "torque_tv", "torque_hp_rms", "sat_frac", "diverged", "sim_s", "wall_s"):
        assert key in m
    assert m["sim_s"] == pytest.approx(8.0) and m["diverged"] is False
    assert json.loads(js.read_text()) == m
    for png in ("trajectory", "tracking_xy", "slip", "wheel_speeds", "torques"):
        assert (out / f"{png}.png").stat().st_size > 10_000
    meta = read_metadata(out / "run.mcap")
    assert json.loads(meta["config.robot"]["m"]) == 19.6
    counts: dict[str, int] = {}
    schemas = {}
    for topic, schema, _t, _msg in iter_messages(out / "run.mcap"):
        counts[topic] = counts.get(topic, 0) + 1
        schemas[topic] = schema
    assert counts["/tick"] == 4000  # every inner tick at 500 Hz
    assert schemas["/pose"] == "foxglove.PoseInFrame"
    assert schemas["/tf"] == "foxglove.FrameTransform"


def test_compare_runs_both_side_by_side(tmp_path):
    p = tmrctl("sim", "--compare", "--duration", "6", "--out", str(tmp_path), "--no-figures",
               "--no-log")
    assert p.returncode == 0, p.stderr
    header = p.stdout.splitlines()[0]
    assert "SMC" in header and "PID (tuned" in header and "PID (paper's gains" in header
    m = json.loads((tmp_path / "metrics.json").read_text())
    cfg = config.load().controller
    tuned = f"PID (tuned: kp {cfg.kp:g}, ki {cfg.ki:g})"
    assert set(m) == {"SMC", tuned, "PID (paper's gains: kp 15, ki 1)"}
    assert m[tuned]["controller"] == "pid" and m["SMC"]["controller"] == "smc"


def test_either_engine_gives_the_same_run_and_says_which_ran(tmp_path):
    got = {}
    for engine in ("batch", "object"):
        out = tmp_path / engine
        p = tmrctl("sim", "--duration", "3", "--sensing", "rtk", "--engine", engine,
                   "--no-figures", "--out", str(out))
        assert p.returncode == 0, p.stderr
        note = "batch engine" if engine == "batch" else "object path"
        assert f"x real time; {note}" in p.stdout, p.stdout
        m = json.loads((out / "metrics.json").read_text())
        assert m["engine"] == engine
        msgs = [(topic, t, msg) for topic, _, t, msg in iter_messages(out / "run.mcap")]
        assert sum(1 for x in msgs if x[0] == "/input") == 1500
        got[engine] = m, msgs
    (m_b, msgs_b), (m_o, msgs_o) = got["batch"], got["object"]
    assert {k: v for k, v in m_b.items() if k not in ("wall_s", "engine")} == \
        {k: v for k, v in m_o.items() if k not in ("wall_s", "engine")}
    assert msgs_b == msgs_o
    p = tmrctl("sim", "--engine", "batch", "--plant", "prescribed", "--out", str(tmp_path))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "--engine batch: the batch engine does not run the prescribed plant" in p.stderr


@pytest.mark.parametrize("args, needle", [
    (["--engine", "warp"], "invalid choice: 'warp'"),
    (["--terrain", "moon"], "unknown terrain 'moon'"),
    (["--set", "robot.mass=3"], "unknown key robot.mass"),
    (["--set", "robot.m=nan"], "robot.m"),
    (["--set", "controller.inner_rate=10"], "controller.inner_rate"),
    (["--trajectory", "missing.csv"], "missing.csv"),
    (["--robot", "nope.toml"], "nope.toml: no such file"),
])
def test_bad_input_is_one_clear_error(tmp_path, args, needle):
    p = tmrctl("sim", "--out", str(tmp_path / "o"), *args)
    assert p.returncode == 2
    assert needle in p.stderr
    assert "Traceback" not in p.stderr


def test_malformed_csv_and_nan_in_config_file(tmp_path):
    csv = tmp_path / "bad.csv"
    csv.write_text("t,x,y\n0,0,0\n1,oops,0\n2,2,0\n")
    p = tmrctl("sim", "--trajectory", str(csv), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "line 3: not a number" in p.stderr
    assert "Traceback" not in p.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text("[robot]\nJ = nan\n")
    p = tmrctl("sim", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "robot.J" in p.stderr and "not a finite" in p.stderr
    assert "Traceback" not in p.stderr


def test_custom_terrain_and_csv_trajectory(tmp_path):
    ter = tmp_path / "mud.toml"
    ter.write_text('[terrain]\nname = "mud"\nmu = 0.45\nK = 0.02\nmu_roll = 0.1\nmu_t = 0.4\n')
    csv = tmp_path / "wp.csv"
    csv.write_text("x,y,v\n0,0,0.8\n4,0,0.8\n8,2,1.0\n14,2,1.0\n")
    p = tmrctl("sim", "--terrain", str(ter), "--trajectory", str(csv), "--out",
               str(tmp_path / "o"), "--no-figures", "--no-log")
    assert p.returncode == 0, p.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["terrain"] == "mud" and m["trajectory"] == "wp.csv" and not m["diverged"]
    assert m["ss_max"] < 0.1
