"""`tmrctl report`: runs side by side (logs, metrics.json, directories), Markdown, HTML
and JSON output, and clear errors for what it cannot read."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.writer import Writer

from tmrctl.firmware import config
from tmrctl.host.analysis import evaluate, report
from tmrctl.host.analysis.table import format_markdown
from tmrctl.host.log import sim_log as simlog


def sim_log(path: Path, *sets: str, duration: float = 3.0) -> tuple[Path, dict]:
    cfg = config.load(overrides=[f"sim.duration={duration}", *sets])
    res, m = evaluate.run_one(cfg, "test", record_inputs=False)
    simlog.write(path, res.signals, res.cfg, res.info, m)
    return path, m


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    smc = sim_log(d / "run_smc.mcap", "controller.type='smc'")
    pid = sim_log(d / "run_pid.mcap", "controller.type='pid'")
    (d / "metrics.json").write_text(json.dumps({"SMC": smc[1], "PID": pid[1]}))
    return d, smc, pid


def cli(capsys, *args: str) -> tuple[int, str, str]:
    code = report.main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_two_logs_side_by_side_like_table_3(runs, capsys, tmp_path):
    d, (smc_path, smc_m), (pid_path, pid_m) = runs
    page, js = tmp_path / "r.html", tmp_path / "r.json"
    code, out, err = cli(capsys, str(smc_path), str(pid_path), "--html", str(page),
                         "--json", str(js), "--md", str(tmp_path / "r.md"))
    assert code == 0, err
    data = json.loads(js.read_text())
    assert list(data) == ["SMC", "PID"]
    for name, m in (("SMC", smc_m), ("PID", pid_m)):
        for key in ("e_max", "e_mean", "ss_rms", "torque_tv", "sat_frac"):
            assert data[name][key] == m[key], (name, key)  # metrics from the log's ticks
    # the table is tmrctl.host.analysis.table's, on those metrics
    table = out.split("\n\n")[0].strip()
    assert table == format_markdown({n: {k: v for k, v in data[n].items() if k != "source"}
                                     for n in data})
    assert (tmp_path / "r.md").read_text().strip() == table
    assert "controller.type: SMC=smc, PID=pid" in out
    html = page.read_text()
    assert html.count("<tr>") >= 13 and "Maximum error" in html
    assert html.count("data:image/png;base64,") == 5 and "controller.type" in html


def test_metrics_files_and_directories(runs, capsys, tmp_path):
    d, (smc_path, smc_m), _ = runs
    single = tmp_path / "metrics.json"
    single.write_text(json.dumps(smc_m))
    code, out, err = cli(capsys, str(d / "metrics.json"), str(single), "--names",
                         "smc-cmp,pid-cmp,smc-one", "--html", str(tmp_path / "m.html"))
    assert code == 0, err
    assert out.splitlines()[0] == "| Metric | smc-cmp | pid-cmp | smc-one |"
    assert "No figures" in (tmp_path / "m.html").read_text()
    code, out, err = cli(capsys, str(d))  # a directory: its logs
    assert code == 0, err
    assert out.splitlines()[0] == "| Metric | PID | SMC |"


def test_window_applies_to_logs(runs, capsys, tmp_path):
    d, (smc_path, smc_m), _ = runs
    js = tmp_path / "w.json"
    code, out, err = cli(capsys, str(smc_path), "--from", "1", "--to", "2", "--json", str(js))
    assert code == 0, err
    m = json.loads(js.read_text())["SMC"]
    assert m["ticks"] == 500 and m["e_max"] != smc_m["e_max"]


@pytest.mark.parametrize("make, needle", [
    (lambda p: p / "missing.mcap", "no such file or directory"),
    (lambda p: (p / "bad.json").write_text("{nope") and p / "bad.json", "not valid JSON"),
    (lambda p: (p / "other.json").write_text('{"a": 1}') and p / "other.json",
     "no metrics in it"),
    (lambda p: p, "holds neither"),
])
def test_unreadable_runs_exit_2_with_a_message(capsys, tmp_path, make, needle):
    code, out, err = cli(capsys, str(make(tmp_path)))
    assert code == 2 and needle in err


def test_foreign_mcap_and_bad_names_in_a_real_process(runs, tmp_path):
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/chatter", "json", w.register_schema("std_msgs/String",
                                                                      "jsonschema", b"{}"))
        w.add_message(cid, 1, b'{"data": "hi"}', 1)
        w.finish()
    p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "report", str(other)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "not a tmrctl log" in p.stderr and "Traceback" not in p.stderr
    d, (smc_path, _), _ = runs
    p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "report", str(smc_path),
                        "--names", "A,B"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--names gives 2 names for 1 runs" in p.stderr
