"""The batch engine (tmrctl.hil.batch) against the object path (tmrctl.hil.sim with the
firmware's ControlStack): every metric of `tmrctl sim` within 1e-6 relative, every
recorded signal and every recorded step input, on the same run, over terrains, sensings,
trajectories, rates and both controllers; the same MCAP log from either, re-run to a
match; `tmrctl sim` on the engine, falling back to the object path for what the engine
does not run or has not compiled; and the campaign's per-run fallback, which its summary
reports."""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tmrctl.firmware import config
from tmrctl.hil import batch, sim
from tmrctl.host import simcmd
from tmrctl.host.analysis import replay
from tmrctl.host.campaign import report as campaign_report
from tmrctl.host.campaign import runner as campaign
from tmrctl.host.campaign import spec as campaign_spec

REL = 1e-6

# (name, overrides): a spread of terrains, sensings, controllers, trajectories and rates
CASES = [
    ("lawn-ideal-smc", {"sim": {"terrain": "lawn", "sensing": "ideal"}}),
    ("lawn-ideal-pid", {"sim": {"terrain": "lawn", "sensing": "ideal"},
                        "controller": {"type": "pid"}}),
    ("asphalt-rtk-smc", {"sim": {"terrain": "asphalt", "sensing": "rtk"}}),
    ("asphalt-rtk-pid", {"sim": {"terrain": "asphalt", "sensing": "rtk"},
                         "controller": {"type": "pid"}}),
    ("wetclay-rtk-smc", {"sim": {"terrain": "wet_clay", "sensing": "rtk"}}),
    ("wetclay-ideal-pid", {"sim": {"terrain": "wet_clay", "sensing": "ideal"},
                           "controller": {"type": "pid"}}),
    ("sand-rtk-smc-latency", {"sim": {"terrain": "dry_sand", "sensing": "rtk"},
                              "sensors": {"gnss_latency": 0.2, "gnss_rate": 5.0},
                              "estimator": {"gnss_latency": 0.2}}),
    ("sand-rtk-pid-latency-mismatch", {"sim": {"terrain": "dry_sand", "sensing": "rtk"},
                                       "sensors": {"gnss_latency": 0.12},
                                       "controller": {"type": "pid"}}),
    ("mud-rtk-smc", {"sim": {"terrain": "mud", "sensing": "rtk"}}),
    ("mud-rtk-pid", {"sim": {"terrain": "mud", "sensing": "rtk"}, "controller": {"type": "pid"}}),
    ("mud-ideal-smc", {"sim": {"terrain": "mud", "sensing": "ideal"}}),
    ("slope-rtk-smc", {"sim": {"terrain": "lawn_slope10", "sensing": "rtk"}}),
    ("lawn-rtk-nogyro-smc", {"sim": {"sensing": "rtk"}, "sensors": {"gyro": False}}),
    ("lawn-rtk-nogyro-pid", {"sim": {"sensing": "rtk"}, "sensors": {"gyro": False},
                             "controller": {"type": "pid"}}),
    ("lawn-rtk-heading-smc", {"sim": {"sensing": "rtk"}, "sensors": {"heading": True}}),
    ("lawn-rtk-noisy-pid", {"sim": {"sensing": "rtk", "seed": 7},
                            "sensors": {"gnss_noise": 0.05, "gyro_bias": -0.03},
                            "controller": {"type": "pid"}}),
    ("circle-rtk-smc-1k", {"sim": {"trajectory": "circle", "sensing": "rtk",
                                   "plant_rate": 2000.0}, "controller": {"inner_rate": 1000.0}}),
    ("line-ideal-pid-250", {"sim": {"trajectory": "line", "sensing": "ideal"},
                            "controller": {"type": "pid", "inner_rate": 250.0}}),
    ("circle-wetclay-rtk-pid-softstart", {"sim": {"trajectory": "circle", "sensing": "rtk",
                                                  "terrain": "wet_clay", "soft_start": True},
                                          "controller": {"type": "pid"}}),
    ("lawn-rtk-smc-mismatch", {"sim": {"sensing": "rtk"}, "plant": {"m": 19.0, "J": 0.07},
                               "robot": {"m": 15.0}}),
    ("lawn-rtk-smc-nocrab-offset", {"sim": {"sensing": "rtk", "initial_offset": [0.3, -0.4, 0.5]},
                                    "controller": {"crab_feedforward": False,
                                                   "slip_compensation": False}}),
    ("asphalt-rtk-smc-fast-outer", {"sim": {"terrain": "asphalt", "sensing": "rtk"},
                                    "controller": {"outer_rate": 250.0}}),
    # a run the loop gives up on: it leaves the path and the run stops early
    ("diverging-pid", {"sim": {"trajectory": "line", "sensing": "ideal",
                               "initial_offset": [0.0, 4.9, 0.8]},
                       "controller": {"type": "pid", "kp": 0.2, "ki": 0.0}}),
]
DURATION = 6.5  # s: past metrics.SS_START, so the steady-state metrics are compared too
FULL_LAPS = ("mud-rtk-smc", "lawn-rtk-noisy-pid")  # these run a whole figure-8 lap


def _cfg(name: str, over: dict) -> dict:
    over = {s: dict(v) for s, v in over.items()}
    if name not in FULL_LAPS:
        over.setdefault("sim", {}).setdefault("duration", DURATION)
    return config.load(base=over)


def _close(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= REL * max(abs(a), abs(b), 1e-300)
    return a == b


def test_twin_draws_the_noise_of_python_random():
    for seed in (0, 1, 2**31 - 1):
        r = random.Random(seed)
        r.gauss(0.0, 1.0)  # a cached second value in the state
        mt, rs = batch.rng_state(r)
        got = [batch.rng_gauss(mt, rs, 0.5, 2.0) for _ in range(1500)]
        assert got == [r.gauss(0.5, 2.0) for _ in range(1500)]
        assert batch.rng_random(mt, rs) == r.random()


@pytest.mark.parametrize("name,over", CASES, ids=[c[0] for c in CASES])
def test_engine_equals_the_object_path(name, over):
    cfg = _cfg(name, over)
    assert batch.unsupported(cfg) is None
    ref, m_obj = simcmd.run_one(cfg, name, record_inputs=True, progress=False,
                                engine="object")
    res = batch.run(cfg, record_inputs=True)
    m_eng = batch.evaluate(cfg)
    assert m_obj["engine"] == "object" and m_eng["engine"] == "batch"
    # the same run: the same signals, tick for tick
    assert len(res.signals["t"]) == len(ref.signals["t"])
    for sig in sim.SIGNALS:
        a, b = ref.signals[sig], res.signals[sig]
        scale = max(1.0, float(np.nanmax(np.abs(a))) if np.isfinite(a).any() else 1.0)
        assert np.array_equal(np.isnan(a), np.isnan(b)), sig
        assert np.nanmax(np.abs(a - b), initial=0.0) <= REL * scale, sig
    # and every metric of `tmrctl sim` (wall time aside)
    assert set(m_eng) == set(m_obj)
    bad = {k: (m_obj[k], m_eng[k]) for k in m_obj
           if k not in ("wall_s", "engine") and not _close(m_obj[k], m_eng[k])}
    assert not bad, bad
    # and every tick's step input as the object path recorded it, for replay --rerun
    assert list(res.info["inputs"]) == list(sim.StepInput.FIELDS)
    assert res.info["inputs"] == ref.info["inputs"]
    if name == "diverging-pid":
        assert m_obj["diverged"] and len(ref.signals["t"]) < round(DURATION * 500)
    if cfg.sim.sensing == "rtk":
        assert res.info["gnss_fixes"] == ref.info["gnss_fixes"] > 0
        assert res.info["gyro_bias_est"] == pytest.approx(ref.info["gyro_bias_est"], rel=REL)


def test_engine_follows_a_csv_path(tmp_path: Path):
    path = tmp_path / "path.csv"
    path.write_text("x,y\n0,0\n3,0\n5,2\n5,5\n2,6\n")
    cfg = config.load(base={"sim": {"trajectory": str(path), "sensing": "rtk"},
                            "trajectory": {"speed": 0.6}})
    _, m_obj = simcmd.run_one(cfg, "csv", progress=False, engine="object")
    m_eng = batch.evaluate(cfg)
    assert all(_close(m_obj[k], m_eng[k]) for k in m_obj if k not in ("wall_s", "engine"))


FALLBACK_SPEC = """\
[campaign]
runs = 2
seed = 3
controllers = ["smc"]
[base]
sim = { sensing = "rtk", duration = 5.5 }
[vary]
"sim.terrain" = { dist = "choice", values = ["lawn", "mud"] }
[[variant]]
name = "PRESCRIBED"
set = { "sim.plant" = "prescribed", "sim.slip_left" = "0.1 + 0.05*sin(t)" }
"""


def test_what_the_engine_does_not_run_takes_the_object_path_and_says_so():
    spec = campaign_spec.parse(FALLBACK_SPEC)
    cfg = spec.config(1, "PRESCRIBED")
    assert "prescribed" in batch.unsupported(cfg)
    with pytest.raises(batch.Unsupported):
        batch.run(cfg)
    m, engine = campaign.evaluate(cfg, "PRESCRIBED")
    assert engine.startswith("object: ") and "prescribed" in engine
    _, m_obj = simcmd.run_one(cfg, "x", progress=False)
    assert m_obj["engine"] == engine  # run_one falls back alike, and says why
    assert all(m[k] == m_obj[k] for k in m if k != "wall_s")
    rows = campaign.run_batch(spec.text, spec.items())
    by = {(r["run"], r["variant"]): r for r in rows}
    assert by[(0, "SMC")]["engine"] == by[(1, "SMC")]["engine"] == "batch"
    assert by[(0, "PRESCRIBED")]["engine"].startswith("object: ")
    # the rows of the engine are the object path's rows
    smc = spec.config(1, "SMC")
    _, m_smc = simcmd.run_one(smc, "x", progress=False, engine="object")
    assert all(_close(by[(1, "SMC")][k], m_smc[k]) for k in m_smc
               if k not in (*campaign.NONDETERMINISTIC, "engine"))
    text = campaign_report.format_summary(campaign_report.summarize(rows))
    assert "2 runs on the object path: the batch engine does not run the prescribed" in text
    assert "SMC: 2 runs" in text and text.count("object path") == 1


def test_task_size_follows_the_engine():
    spec = campaign_spec.parse(FALLBACK_SPEC.replace("runs = 2", "runs = 1000"))
    assert campaign.task_runs(spec, 2000, 2) == campaign.TASK_RUNS_OBJECT  # has a fallback
    fast = campaign_spec.parse(FALLBACK_SPEC.split("[[variant]]")[0]
                               .replace("runs = 2", "runs = 1000"))
    assert campaign.task_runs(fast, 1000, 2) == campaign.TASK_RUNS_BATCH
    assert campaign.task_runs(fast, 16, 2) == 2  # four tasks per worker at least
    assert campaign.task_runs(fast.with_runs(3), 3, 2) == 1


# --- `tmrctl sim` on the engine: the same run, the same log, re-run to a match ------------

LOG_CASES = [  # ideal, RTK with gyro and heading, RTK without gyro (None in the inputs)
    ("ideal-pid", {"sim": {"sensing": "ideal"}, "controller": {"type": "pid"}}),
    ("rtk-heading-smc", {"sim": {"sensing": "rtk"}, "sensors": {"heading": True}}),
    ("rtk-nogyro-smc", {"sim": {"sensing": "rtk", "terrain": "wet_clay"},
                        "sensors": {"gyro": False}}),
]
RUN_ONLY = ("engine", "broke_off", "loop_cpu_s", "load_s")  # facts of the run, not of it


@pytest.mark.parametrize("name,over", LOG_CASES, ids=[c[0] for c in LOG_CASES])
def test_the_engines_log_is_the_object_paths_and_reruns_to_a_match(name, over, tmp_path,
                                                                    capsys):
    from tmrctl.host.log import sim_log
    from tmrctl.host.log.mcap_log import iter_messages
    from tmrctl.host.log.scan import read_metadata

    over = {s: dict(v) for s, v in over.items()}
    over["sim"]["duration"] = 3.0
    cfg = config.load(base=over)
    logs = {}
    for engine in ("object", "batch"):
        res, m = simcmd.run_one(cfg, name, record_inputs=True, progress=False, engine=engine)
        assert m["engine"] == engine and res.info["engine"] == engine
        (tmp_path / engine).mkdir()
        logs[engine] = sim_log.write(tmp_path / engine / "run.mcap", res.signals, res.cfg,
                                     res.info, m)
    got = {e: list(iter_messages(p)) for e, p in logs.items()}
    assert len(got["batch"]) == len(got["object"]) > 2 * 1500
    assert got["batch"] == got["object"]  # every message, in the same order
    meta = {e: read_metadata(p) for e, p in logs.items()}
    for rec in ("run", "metrics"):
        for m in meta.values():
            for k in (*RUN_ONLY, "wall_s"):
                m[rec].pop(k, None)
    assert meta["batch"] == meta["object"]
    js = tmp_path / "rerun.json"
    code = replay.main([str(logs["batch"]), "--rerun", "--quiet", "--json", str(js)])
    capsys.readouterr()
    rr = json.loads(js.read_text())["rerun"]
    assert code == 0 and rr["matches"] and rr["compared"] == 1500 and rr["unmatched"] == 0


def test_run_one_takes_the_engine_when_it_is_compiled():
    cfg = _cfg("lawn-rtk", {"sim": {"sensing": "rtk"}})
    batch.run(_cfg("x", {"sim": {"duration": 0.1}}))  # compiled (or loaded) here
    assert batch.compiled()
    assert len(batch.closed_loop.signatures) == 1  # _example_args has a run's types
    res, m = simcmd.run_one(cfg, "x", progress=False)
    assert m["engine"] == "batch" and res.info["load_s"] == 0.0
    if batch.JIT["cache"]:  # and a fresh process finds it in numba's cache on disk
        p = subprocess.run([sys.executable, "-c", "from tmrctl.hil import batch; "
                            "print(batch.compiled())"], capture_output=True, text=True,
                           timeout=120, check=True)
        assert p.stdout.split() == ["True"]
    _, m_obj = simcmd.run_one(cfg, "x", progress=False, engine="object")
    assert all(_close(m[k], m_obj[k]) for k in m if k not in ("wall_s", "engine"))


def test_a_nan_in_the_step_ends_the_engines_run_as_the_object_paths():
    cfgs = [_cfg("x", {"sim": {"duration": 1.0, "sensing": s}}) for s in ("ideal", "rtk")]
    for cfg in cfgs:
        got = []
        for run in (sim.run, batch.run_scenario):
            sc = sim.build(cfg)
            sc.stack.ctrl.lower_r.x2 = math.nan  # the speed loop's integral blows up at once
            got.append(run(sc))
        obj, eng = got
        assert eng.info["diverged_by"] == obj.info["diverged_by"]
        assert "NaN in the control step at t=0.000" in eng.info["diverged_by"]
        assert eng.diverged and len(eng.signals["t"]) == 1 and eng.signals["T_r"][0] == 0.0
        assert all(np.array_equal(eng.signals[k], obj.signals[k], equal_nan=True)
                   for k in sim.SIGNALS)


COLD = """
import json, sys
from tmrctl.firmware import config
from tmrctl.hil import batch
from tmrctl.host.analysis import evaluate
cfg = config.load(base={"sim": {"duration": 0.5, "sensing": "rtk"}})
before = batch.compiled()
res, m = evaluate.run_one(cfg, "x", progress=False)
print(json.dumps({"before": before, "engine": m["engine"], "cache": batch.JIT["cache"]}))
"""


def test_a_cold_cache_takes_the_object_path_and_an_unwritable_one_still_runs(tmp_path):
    """A first run must not wait for the compilation (tens of seconds): the object path
    runs, saying why. Where numba can cache nowhere the engine still imports."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "empty"))
    p = subprocess.run([sys.executable, "-c", COLD], env=env, capture_output=True,
                       text=True, timeout=120, check=True)
    got = json.loads(p.stdout.splitlines()[-1])
    assert got == {"before": False, "engine": "object: the batch engine is not compiled "
                   "yet (numba's cache is cold)", "cache": True}
    assert not any((tmp_path / "empty").rglob("*.nbi"))  # nothing compiled meanwhile
    ro = tmp_path / "ro"
    ro.write_text("")  # a file: no cache folder can be made under it
    # the install's own folder left out of numba's choice: as if it were read-only (a
    # read-only install with a writable home caches in the home: checked by hand)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(ro / "numba"), HOME=str(ro),
               XDG_CACHE_HOME=str(ro),
               NUMBA_CACHE_LOCATOR_CLASSES="UserProvidedCacheLocator,UserWideCacheLocator")
    p = subprocess.run([sys.executable, "-c", COLD], env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.splitlines()[-1])["cache"] is False


def test_one_compilation_at_a_time(tmp_path):
    import fcntl

    fd = os.open(batch._lock_path(), os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        assert batch.compile_into_cache() is False  # another process holds the lock
    finally:
        os.close(fd)
