"""One simulated run and its metrics: the one evaluation used by `tmrctl sim`, campaigns,
tuning, the replay's re-simulation and reports.

A run goes to the batch engine (tmrctl.hil.batch, a compiled twin of the object path held
equal to it by tests/hil/test_batch_engine.py, recorded inputs included) whenever the
engine runs its config and its compiled code is at hand; otherwise to the object path
(tmrctl.hil.sim.run: the firmware's ControlStack stepped in Python). Both give the same
signals, inputs and metrics; ``metrics["engine"]`` says which ran.
"""

from __future__ import annotations

from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.hil import sim

ENGINES = ("auto", "batch", "object")
"""auto: the batch engine if it runs the config and is compiled (in this process or in
numba's cache on disk), else the object path; batch: the engine, compiled first if need
be (tens of seconds, once); object: the object path."""


def run_one(cfg: Config, label: str, record_inputs: bool = False,
            progress: bool = True, engine: str = "auto", compile_later: bool = False
            ) -> tuple[sim.SimResult, dict[str, Any]]:
    """Build and run one scenario; returns the result and its metrics (the one evaluation
    used by `tmrctl sim`, campaigns and tuning). ``engine``: one of ENGINES; the metrics'
    ``engine`` is "batch", or "object: WHY" where auto fell back ("object" if asked for).
    ``compile_later``: where auto fell back only because the engine is not compiled yet,
    compile it in a background process for the next run (`tmrctl sim` does). Raises
    ScenarioError for a bad scenario and, with engine "batch", batch.Unsupported."""
    from tmrctl.host.progress import ProgressBar

    if engine not in ENGINES:
        raise ValueError(f"engine {engine!r} not one of {', '.join(ENGINES)}")
    sc = sim.build(cfg)
    res, why, cold = None, "", False
    if engine != "object":
        from tmrctl.hil import batch

        try:
            res = batch.run_scenario(sc, record_inputs, compile_now=engine == "batch")
        except batch.NotCompiled as e:
            why, cold = str(e), True
        except batch.Unsupported as e:
            if engine == "batch":
                raise
            why = str(e)
    if res is None:
        res = sim.run(sc, ProgressBar(f"sim {label}") if progress else None,
                      record_inputs=record_inputs)
        # after the run, not beside it: the compilation takes a core for tens of seconds
        if cold and compile_later and batch.compile_in_background():
            why += "; compiling it in the background for the next run"
    m = sim.result_metrics(res)
    m["engine"] = "batch" if res.info["engine"] == "batch" else (
        f"object: {why}" if why else "object")
    return res, m
