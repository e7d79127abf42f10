"""Campaigns and tuning: reproducible rows on an embedded and on a real Dask cluster,
exactly-once results through a killed worker and a resumed campaign, a tune whose
best.toml the simulator takes, and bad specs refused before anything starts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tmrctl.host.campaign import command as campaigncmd
from tmrctl.host.campaign import runner as campaign
from tmrctl.host.campaign import spec as campaign_spec
from tmrctl.host.campaign import tune
from tmrctl.host.cli import main as cli_main

SPEC = """\
[campaign]
runs = {runs}
seed = 11
controllers = ["smc", "pid"]
batch_size = {batch}
[base]
sim = {{ trajectory = "figure8", sensing = "rtk", duration = {duration} }}
controller = {{ inner_rate = 250.0 }}
[vary]
"sim.terrain" = {{ dist = "choice", values = ["asphalt", "lawn", "dry_sand", "wet_clay"] }}
"robot.m" = {{ dist = "uniform", lo = 13.04, hi = 19.56 }}
"sensors.gnss_noise" = {{ dist = "loguniform", lo = 0.005, hi = 0.02 }}
"sensors.gyro_bias" = {{ dist = "normal", mean = 0.0, std = 0.01, lo = -0.02, hi = 0.02 }}
"""


def _spec(tmp: Path, runs: int = 40, batch: int = 4, duration: float = 0.6) -> Path:
    p = tmp / "spec.toml"
    p.write_text(SPEC.format(runs=runs, batch=batch, duration=duration))
    return p


def _rows(out: Path) -> list[dict]:
    return campaign.read_results(out).to_pylist()


def _same(a: list[dict], b: list[dict]) -> bool:
    """Row tables equal value for value (repr: NaN equals NaN, floats to the last bit)."""
    return repr(a) == repr(b)


class DaskCluster:
    """A real `dask scheduler` and `dask worker` processes on 127.0.0.1."""

    def __init__(self, tmp: Path, workers: int = 2, nanny: bool = True) -> None:
        self.file = tmp / "scheduler.json"
        env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
        dask = [sys.executable, "-m", "dask"]
        self.procs = [subprocess.Popen(
            [*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(self.file)], stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, env=env)]
        deadline = time.monotonic() + 60
        while not self.file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        self.address = json.loads(self.file.read_text())["address"]
        for _ in range(workers):
            self.procs.append(subprocess.Popen(
                [*dask, "worker", "--scheduler-file", str(self.file), "--nthreads", "1",
                 "--no-dashboard", "--host", "127.0.0.1",
                 *(["--nanny"] if nanny else ["--no-nanny"])],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(workers, timeout=60)

    def worker_pids(self) -> list[int]:
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            return sorted(c.run(os.getpid).values())

    def close(self) -> None:
        for p in reversed(self.procs):
            p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    tmp = tmp_path_factory.mktemp("camp")
    out = tmp / "embedded"
    assert campaigncmd.main([str(_spec(tmp)), "--out", str(out), "--workers", "2",
                             "--no-report"]) == 0
    return tmp, _rows(out)


def test_embedded_campaign_has_one_row_per_run_and_variant(uninterrupted):
    _, rows = uninterrupted
    assert sorted((r["run"], r["variant"]) for r in rows) == \
        sorted((r, v) for r in range(40) for v in ("SMC", "PID"))
    smc = {r["run"]: r for r in rows if r["variant"] == "SMC"}
    pid = {r["run"]: r for r in rows if r["variant"] == "PID"}
    # both controllers saw the same draw and the same noise seed
    for k in range(40):
        assert smc[k]["seed"] == pid[k]["seed"]
        assert smc[k]["draw.robot.m"] == pid[k]["draw.robot.m"]
        assert 13.04 <= smc[k]["draw.robot.m"] <= 19.56
        assert -0.02 <= smc[k]["draw.sensors.gyro_bias"] <= 0.02
        assert smc[k]["e_max"] != pid[k]["e_max"]
    assert len({r["draw.sim.terrain"] for r in rows}) == 4
    assert "wall_s" not in rows[0]


def test_real_dask_cluster_gives_identical_rows(uninterrupted):
    tmp, rows = uninterrupted
    cl = DaskCluster(tmp)
    try:
        out = tmp / "cluster"
        assert campaigncmd.main([str(_spec(tmp)), "--out", str(out), "--scheduler",
                                 cl.address, "--no-report"]) == 0
    finally:
        cl.close()
    assert _same(_rows(out), rows)


def test_a_run_reruns_alone_to_the_same_metrics(uninterrupted, tmp_path):
    tmp, rows = uninterrupted
    row = next(r for r in rows if r["run"] == 7 and r["variant"] == "PID")
    out = tmp_path / "rerun"
    assert cli_main(["sim", "--from-campaign", str(tmp / "embedded"), "--run", "7",
                     "--variant", "PID", "--out", str(out), "--no-figures"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["e_max"] == pytest.approx(row["e_max"], rel=1e-12)
    assert (out / "run.mcap").stat().st_size > 0


def test_killed_worker_costs_only_time(tmp_path):
    spec = _spec(tmp_path, runs=24, batch=1, duration=2.0)
    cl = DaskCluster(tmp_path, nanny=False)
    out = tmp_path / "out"
    try:
        proc = subprocess.Popen([sys.executable, "-m", "tmrctl.host.campaign.command", str(spec),
                                 "--out", str(out), "--scheduler", cl.address,
                                 "--no-report"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        parts = out / campaign.RESULTS
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list(parts.glob("part-*"))) < 2:
            time.sleep(0.05)
        victim = cl.worker_pids()[0]
        os.kill(victim, signal.SIGKILL)
        at_kill = len(list(parts.glob("part-*")))
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        assert cl.worker_pids() != [] and victim not in cl.worker_pids()
    finally:
        cl.close()
    rows = _rows(out)
    assert at_kill < 24  # the kill came mid-campaign
    assert sorted((r["run"], r["variant"]) for r in rows) == \
        sorted((r, v) for r in range(24) for v in ("SMC", "PID"))


def test_stopped_campaign_resumes_to_the_same_table(uninterrupted, tmp_path):
    tmp, rows = uninterrupted
    spec = tmp_path / "spec.toml"
    spec.write_text((tmp / "spec.toml").read_text())
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "tmrctl.host.campaign.command", str(spec),
                             "--out", str(out), "--workers", "1", "--no-report"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    parts = out / campaign.RESULTS
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(parts.glob("part-*"))) < 2:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len(_rows(out))
    assert 0 < partial < 80
    assert campaigncmd.main([str(spec), "--out", str(out), "--no-report"]) == 2
    assert campaigncmd.main([str(spec), "--out", str(out), "--resume", "--workers", "2",
                             "--no-report"]) == 0
    assert _same(_rows(out), rows)


def test_tune_gives_a_best_toml_the_simulator_takes(tmp_path):
    spec = tmp_path / "tune.toml"
    spec.write_text("""\
[campaign]
seed = 5
[base]
sim = { trajectory = "circle", sensing = "rtk", duration = 6.0 }
controller = { inner_rate = 250.0 }
[vary]
"robot.m" = { dist = "uniform", lo = 14.0, hi = 18.0 }
[tune]
draws = 2
validation_draws = 4
[tune.gains.pid]
"controller.kp" = { lo = 2.0, hi = 40.0, log = true }
"controller.k_y" = [0.5, 8.0]
""")
    out = tmp_path / "tune"
    assert tune.main([str(spec), "--controller", "pid", "--trials", "20", "--out", str(out),
                      "--workers", "2"]) == 0
    res = json.loads((out / "tune.json").read_text())
    assert res["trials"] == 20
    chosen = res["validation"][res["chosen"]]
    assert chosen <= res["validation"]["start"]
    assert (out / "history.png").stat().st_size > 0
    assert cli_main(["sim", "--config", str(out / "best.toml"), "--duration", "1",
                     "--no-figures", "--no-log", "--out", str(tmp_path / "s")]) == 0
    # the study resumes from its journal: 5 more trials, not 25
    assert tune.main([str(spec), "--controller", "pid", "--trials", "25", "--out", str(out),
                      "--workers", "1"]) == 0
    assert json.loads((out / "tune.json").read_text())["trials"] == 25


BAD = [
    ('"robot.nope" = { dist = "uniform", lo = 1, hi = 2 }', "unknown key robot.nope"),
    ('"robot.m" = { dist = "uniform", lo = 5, hi = 5 }', "empty range"),
    ('"robot.m" = { dist = "uniform", lo = 0.5, hi = 20 }', "allowed range"),
    ('"robot.m" = { dist = "gauss", mean = 16 }', "dist"),
    ('"sim.terrain" = { dist = "choice", values = ["lawn", "moon"] }', "moon"),
    ('"robot.m" = { dist = "normal", mean = 16, std = 0 }', "std"),
]


@pytest.mark.parametrize("line,needle", BAD)
def test_bad_spec_is_one_line_and_exit_2(tmp_path, capfd, line, needle):
    p = tmp_path / "bad.toml"
    p.write_text(f"[campaign]\nruns = 3\n[vary]\n{line}\n")
    assert campaigncmd.main([str(p), "--out", str(tmp_path / "o")]) == 2
    err = capfd.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,needle", [
    (["--runs", "0"], "at least 1"),
    (["--scheduler", "not an address"], "not a scheduler address"),
    (["--scheduler", "tcp://127.0.0.1:9"], "cannot reach"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path, capfd, args, needle):
    p = tmp_path / "s.toml"
    p.write_text("[campaign]\nruns = 2\n")
    out = tmp_path / "o"
    try:
        code = campaigncmd.main([str(p), "--out", str(out), *args])
    except SystemExit as e:  # argparse's own usage errors
        code = e.code
    assert code == 2
    err = capfd.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err
    assert not (out / campaign.RESULTS).exists()


def test_zero_runs_in_the_spec_is_refused(tmp_path):
    with pytest.raises(campaign_spec.SpecError, match="campaign.runs"):
        campaign_spec.parse("[campaign]\nruns = 0\n")


def test_example_spec_runs_as_it_is(tmp_path, capsys):
    assert campaigncmd.main(["--example"]) == 0
    text = capsys.readouterr().out
    spec = campaign_spec.parse(text)
    assert spec.runs > 0 and len(spec.variants) == 2
    # and its draws are what the spec says, reproducibly
    assert spec.draw(3) == campaign_spec.parse(text).draw(3)
    assert spec.draw(3) != spec.draw(4)


TUNE_SPEC = """\
[campaign]
runs = 2
[base]
sim = { duration = 1.0 }
[tune]
draws = 2
"""


def test_tune_objective_is_the_steady_state_cross_track_metric(tmp_path, capfd):
    _, ts = tune.parse_tune(TUNE_SPEC, "t")
    assert ts.metric == "xt_ss_rms" and ts.metric in tune.metric_names()
    rows = [{"xt_ss_rms": 0.01 * k, "ss_rms": 1.0, "torque_hp_rms": 0.0, "sat_frac": 0.0,
             "diverged": False, "error": ""} for k in range(1, 11)]
    assert tune.objective(rows, ts) == pytest.approx(np.percentile(
        [0.01 * k for k in range(1, 11)], 90.0))
    # a row without the metric (a run that could not be built) counts the penalty
    assert tune.objective([{"ss_rms": 0.001, "error": "x"}], ts) == ts.penalty
    # an unknown metric is refused when the spec is read, in one line, exit 2
    with pytest.raises(campaign_spec.SpecError, match="tune.metric: got 'ss_cross_rms'"):
        tune.parse_tune(TUNE_SPEC + 'metric = "ss_cross_rms"\n', "t")
    p = tmp_path / "t.toml"
    p.write_text(TUNE_SPEC + 'metric = "nope"\n')
    assert tune.main([str(p), "--controller", "pid", "--trials", "1",
                      "--out", str(tmp_path / "o")]) == 2
    err = capfd.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tune.metric" in err and "xt_ss_rms" in err
    assert not (tmp_path / "o").exists()


def test_part_files_of_different_batches_concatenate(tmp_path):
    # a batch where no run abused the drives and one where one did: the text columns keep
    # their type, so the dataset reads as one table
    a = [{"run": 0, "variant": "A", "seed": 1, "e_max": 0.1, "actuator_abuse": None,
          "diverged_by": None, "engine": "batch"}]
    b = [{"run": 1, "variant": "A", "seed": 2, "e_max": None, "actuator_abuse": "actuator abuse",
          "diverged_by": "stalled", "engine": "object: x"}]
    campaign.write_part(tmp_path, [(0, "A")], a)
    campaign.write_part(tmp_path, [(1, "A")], b)
    rows = campaign.read_results(tmp_path).to_pylist()
    assert [r["actuator_abuse"] for r in rows] == ["", "actuator abuse"]
    assert rows[1]["diverged_by"] == "stalled" and rows[1]["e_max"] != rows[1]["e_max"]


def test_last_tasks_taper_and_every_run_is_in_one_task():
    sizes = campaign.taper(1000, 50, 2)
    assert sum(sizes) == 1000 and max(sizes) == 50
    assert sizes == sorted(sizes, reverse=True)
    # the last round is small: a worker idles at most a small task's time at the end
    assert sizes[-4:] == [campaign.TAPER_MIN_RUNS] * 3 + [1]
    assert sum(s == 50 for s in sizes) >= 16
    items = [(r, v) for r in range(37) for v in ("A", "B")]
    groups = campaign.batches(items, 8, taper_workers=2)
    assert [it for g in groups for it in g] == items  # each once, in order
    assert [len({r for r, _ in g}) for g in groups] == campaign.taper(37, 8, 2)
    assert all(len(g) % 2 == 0 for g in groups)  # a run's variants stay together


def test_embedded_workers_run_without_the_dashboards_sampling_and_malloc_trim():
    client, cluster = campaign.connect(None, 1)
    try:
        got = client.run(lambda dask_worker: {k: pc.callback_time for k, pc
                                              in dask_worker.periodic_callbacks.items()})
        (ms,) = got.values()
        assert "profile" not in ms and "heartbeat" in ms
        assert ms["monitor"] >= 5000 and ms["memory_monitor"] >= 1000 and ms["tick"] >= 500
        # glibc keeps its adaptive mmap threshold (Dask's default fixes it: every array of
        # a run's signals would be a fresh mmap)
        env = client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
        assert list(env.values()) == [os.environ.get("MALLOC_TRIM_THRESHOLD_")]
    finally:
        client.close()
        cluster.close()
