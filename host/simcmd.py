"""`tmrctl sim`: run the controller against the simulated robot and report like Table 3."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from tmrctl.firmware import config
from tmrctl.firmware.cli.args import output_file_problem
from tmrctl.firmware.config import Config
from tmrctl.hil import sim
from tmrctl.host.analysis.evaluate import ENGINES, run_one

HELP = "run the hierarchical controller on the simulated robot (one figure-8 lap by default)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=("smc", "pid"), help="control law (default smc)")
    p.add_argument("--plant", choices=("terrain", "prescribed"),
                   help="terrain: slip from shear traction; prescribed: the paper's Fig 7 "
                   "test, s = 0.2 cos(t) (default terrain)")
    p.add_argument("--terrain", metavar="NAME|FILE",
                   help="asphalt, lawn, dry_sand, wet_clay or a terrain TOML (default lawn)")
    p.add_argument("--sensing", choices=("ideal", "rtk"),
                   help="ideal: the true state; rtk: encoders, RTK GNSS, gyro (default ideal)")
    p.add_argument("--trajectory", metavar="NAME|FILE.csv",
                   help="figure8 (default), circle, line, or a CSV of t,x,y or x,y[,v]")
    p.add_argument("--duration", type=float, metavar="S", help="seconds (default one lap)")
    p.add_argument("--inner-rate", type=float, metavar="HZ", help="inner loop rate (500)")
    p.add_argument("--seed", type=int, help="sensor noise seed")
    p.add_argument("--robot", metavar="FILE.toml", help="robot parameters file")
    p.add_argument("--config", metavar="FILE.toml", help="a full tmrctl config file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set robot.m=19.6 (repeatable)")
    p.add_argument("--out", metavar="DIR", help="write metrics.json, figures and the MCAP "
                   "log here (default runs/sim-<time>)")
    p.add_argument("--json", metavar="FILE", help="also write the metrics to FILE")
    p.add_argument("--compare", action="store_true",
                   help="run the SMC, the PID with the tuned gains (controller.kp/ki) and "
                   "the PID with the paper's gains (controller.paper_kp/ki) on the same "
                   "scenario and print them side by side")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--from-campaign", metavar="DIR",
                   help="re-run one run of the campaign in DIR (with --run K)")
    p.add_argument("--run", type=int, metavar="K", help="the campaign run to re-run")
    p.add_argument("--variant", metavar="NAME",
                   help="the campaign variant to re-run (default the spec's first)")
    p.add_argument("--no-log", action="store_true", help="skip the MCAP log")
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="auto (default): the compiled batch engine where it runs the "
                   "scenario and is compiled, else the object path (and the engine is "
                   "compiled in the background for the next run); batch: the engine, "
                   "compiled first if need be; object: the firmware's ControlStack "
                   "stepped in Python. Both give the same run")


def _overrides(a: argparse.Namespace) -> list[str]:
    sets: list[str] = []
    for opt, key in (("controller", "controller.type"), ("plant", "sim.plant"),
                     ("terrain", "sim.terrain"), ("sensing", "sim.sensing"),
                     ("trajectory", "sim.trajectory"), ("duration", "sim.duration"),
                     ("inner_rate", "controller.inner_rate"), ("seed", "sim.seed")):
        v = getattr(a, opt)
        if v is not None:
            sets.append(f"{key}={json.dumps(v)}")
    return sets + list(a.set)


def _variants(cfg: Config, compare: bool) -> dict[str, Config]:
    """The runs: the configured controller, or with --compare the SMC, the PID with the
    configured (tuned) gains and the PID with the paper's gains (Table 2), named."""
    def with_(kind: str, **gains: float) -> Config:
        return config.replace(cfg, {"controller.type": kind,
                                    **{f"controller.{k}": v for k, v in gains.items()}})

    if not compare:
        return {cfg.controller.type.upper(): cfg}
    ct = cfg.controller
    return {
        "SMC": with_("smc"),
        f"PID (tuned: kp {ct.kp:g}, ki {ct.ki:g})": with_("pid"),
        f"PID (paper's gains: kp {ct.paper_kp:g}, ki {ct.paper_ki:g})":
            with_("pid", kp=ct.paper_kp, ki=ct.paper_ki),
    }


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name.split(":")[0]).strip("_").lower()


def _campaign_config(a: argparse.Namespace) -> Config:
    from tmrctl.host.campaign import runner as campaign

    if a.run is None:
        raise ValueError("--from-campaign needs --run K")
    if a.config or a.robot or _overrides(a):
        raise ValueError("--from-campaign takes the run's whole config from the campaign; "
                         "it cannot be combined with --config, --robot, --set or scenario "
                         "options")
    try:
        cfg, _ = campaign.run_config(a.from_campaign, a.run, a.variant)
    except campaign.CampaignError as e:
        raise ValueError(str(e)) from None
    return cfg


def _engine_note(res: sim.SimResult, m: dict[str, Any]) -> str:
    """Which engine ran, for the printed line."""
    if m["engine"] == "batch":
        load = res.info.get("load_s", 0.0)
        return "batch engine" + (f"; its compiled code loaded in {load:.2f} s" if load else "")
    return m["engine"].replace("object", "object path", 1)


def main(a: argparse.Namespace) -> int:
    from tmrctl.host.analysis.table import format_table
    from tmrctl.host.log import sim_log as simlog

    try:
        cfg = _campaign_config(a) if a.from_campaign else config.load(a.config, a.robot,
                                                                       _overrides(a))
        cfgs = {}
        for name, c in _variants(cfg, a.compare).items():
            sc = sim.build(c)  # validate the whole scenario before running anything
            if a.engine == "batch":
                from tmrctl.hil import batch

                why = batch.scenario_unsupported(sc)
                if why is not None:
                    raise ValueError(f"--engine batch: the batch engine does not run {why}")
            cfgs[name] = c
    except (config.ConfigError, sim.ScenarioError, ValueError) as e:
        for line in str(e).splitlines():
            print(f"tmrctl sim: error: {line}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path("runs") / time.strftime("sim-%Y%m%d-%H%M%S")
    bad = output_file_problem(a.json) if a.json else None
    if bad:  # said now, not after the run
        print(f"tmrctl sim: error: --json {bad}", file=sys.stderr)
        return 2
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"tmrctl sim: error: cannot create {out}: {e.strerror}", file=sys.stderr)
        return 2
    results, table = {}, {}
    for name, c in cfgs.items():
        res, m = run_one(c, name, record_inputs=not a.no_log, engine=a.engine,
                         compile_later=True)
        results[name], table[name] = res, m
    print(format_table(table))
    for name, m in table.items():
        if m["diverged"]:
            print(f"{name}: DIVERGED: {m['diverged_by']}", file=sys.stderr)
        if m["actuator_abuse"]:
            print(f"{name}: WARNING: {m['actuator_abuse']}", file=sys.stderr)
        print(f"{name}: {m['sim_s']:.1f} s simulated in {m['wall_s']:.3f} s "
              f"({m['sim_s'] / max(m['wall_s'], 1e-9):.0f} x real time; "
              f"{_engine_note(results[name], m)})")
    single = len(table) == 1
    payload = next(iter(table.values())) if single else table
    (out / "metrics.json").write_text(json.dumps(payload, indent=2) + "\n")
    if a.json:
        Path(a.json).write_text(json.dumps(payload, indent=2) + "\n")
    if not a.no_log:
        for name, res in results.items():
            path = out / ("run.mcap" if single else f"run_{_slug(name)}.mcap")
            simlog.write(path, res.signals, res.cfg, res.info, table[name])
    if not a.no_figures:
        from tmrctl.host.analysis import figures

        figures.all_figures({n: r.signals for n, r in results.items()}, out)
    print(f"wrote {out}/: metrics.json" + ("" if a.no_log else ", MCAP log")
          + ("" if a.no_figures else ", figures"))
    return 1 if any(m["diverged"] for m in table.values()) else 0
