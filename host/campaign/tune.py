"""`tmrctl tune SPEC.toml --controller smc|pid --trials N`: an Optuna study over named gain
ranges, each trial a small campaign on the Dask cluster, driven by ask/tell.

The study lives in a journal file in the out dir, so a stopped tune resumes where it
stopped. The starting gains (the config's) are the first trial, and the result is checked
on held-out draws against them: best.toml holds whichever of the two is better there.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware import config
from tmrctl.firmware.cli import args as cliargs
from tmrctl.host.campaign import runner as campaign
from tmrctl.host.campaign import spec as campaign_spec
from tmrctl.host.campaign.command import _positive_int as positive_int
from tmrctl.host.campaign.spec import CampaignSpec, SpecError, Variant

PROG = "tmrctl tune"
STUDY = "study.journal"
DEFAULT_GAINS: dict[str, dict[str, tuple[float, float, bool]]] = {
    "smc": {"controller.lambda1": (0.5, 10.0, True), "controller.k_y": (0.5, 8.0, True),
            "controller.mu1": (0.3, 6.0, True), "controller.mu3": (5.0, 100.0, True)},
    "pid": {"controller.kp": (2.0, 40.0, True), "controller.ki": (0.1, 60.0, True),
            "controller.k_y": (0.5, 8.0, True), "controller.inner_kp": (0.5, 8.0, True)},
}
"""Searched when the spec names no gains: (lo, hi, log scale)."""


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """The [tune] table: gains to search, the objective and the budget per trial."""

    gains: Mapping[str, Mapping[str, tuple[float, float, bool]]]
    draws: int = 16
    validation_draws: int = 32
    metric: str = "xt_ss_rms"  # steady-state cross-track RMS (tmrctl.firmware.metrics)
    quantile: float = 90.0
    torque_weight: float = 0.05
    sat_limit: float = 0.05
    penalty: float = 1.0
    sampler: str = "tpe"


def _gain_range(key: str, body: Any, where: str) -> tuple[float, float, bool]:
    spec = campaign_spec._schema_key(key, where)
    if isinstance(body, list) and len(body) == 2:
        body = {"lo": body[0], "hi": body[1]}
    if not isinstance(body, Mapping):
        raise SpecError(f"{where}.{key}: expected [lo, hi] or {{ lo = , hi = , log = }}")
    lo = campaign_spec._number(body, "lo", f"{where}.{key}")
    hi = campaign_spec._number(body, "hi", f"{where}.{key}")
    log = body.get("log", False)
    assert lo is not None and hi is not None
    if not isinstance(log, bool):
        raise SpecError(f"{where}.{key}.log: must be true or false")
    if not lo < hi:
        raise SpecError(f"{where}.{key}: empty range [{lo:g}, {hi:g}]")
    if log and lo <= 0:
        raise SpecError(f"{where}.{key}: a log range needs lo > 0")
    if isinstance(spec.default, bool) or not isinstance(spec.default, float):
        raise SpecError(f"{where}.{key}: not a real-valued key ({spec.allowed()})")
    if (spec.lo is not None and lo < spec.lo) or (spec.hi is not None and hi > spec.hi):
        raise SpecError(f"{where}.{key}: range [{lo:g}, {hi:g}] leaves the key's allowed "
                        f"range: {spec.allowed()}")
    return (lo, hi, log)


@functools.lru_cache(maxsize=1)
def metric_names() -> tuple[str, ...]:
    """The numeric metrics of `tmrctl sim` (what tmrctl.firmware.metrics.compute returns,
    asked of it on a few ticks of every recorded signal)."""
    from tmrctl.firmware import metrics
    from tmrctl.hil import sim

    sig = {name: np.zeros(8) for name in sim.SIGNALS}
    sig["t"] = np.arange(8) * 0.01
    m = metrics.compute(sig, 10.0)
    return tuple(k for k in m if k != "diverged_by")


def parse_tune(text: str, origin: str) -> tuple[CampaignSpec, TuneSpec]:
    """The campaign part and the [tune] part of a tune spec."""
    import tomllib

    spec = campaign_spec.parse(text, origin, extra_tables=("tune",))
    body = tomllib.loads(text).get("tune", {})
    if not isinstance(body, Mapping):
        raise SpecError("tune: must be a table")
    fields = {f.name for f in dataclasses.fields(TuneSpec)}
    extra = sorted(set(body) - fields)
    if extra:
        raise SpecError(f"tune: unknown field {extra[0]!r}; allowed: " + ", ".join(sorted(fields)))
    gains: dict[str, dict[str, tuple[float, float, bool]]] = {
        k: dict(v) for k, v in DEFAULT_GAINS.items()}
    raw = body.get("gains", {})
    if not isinstance(raw, Mapping):
        raise SpecError("tune.gains: must be tables [tune.gains.smc] / [tune.gains.pid]")
    for ctl, ranges in raw.items():
        if ctl not in DEFAULT_GAINS or not isinstance(ranges, Mapping) or not ranges:
            raise SpecError(f"tune.gains.{ctl}: expected a non-empty table under smc or pid")
        gains[ctl] = {k: _gain_range(k, v, f"tune.gains.{ctl}") for k, v in ranges.items()}
    kw: dict[str, Any] = {"gains": gains}
    for name, lo, hi in (("draws", 1, 100_000), ("validation_draws", 1, 100_000)):
        v = body.get(name, getattr(TuneSpec, name))
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise SpecError(f"tune.{name}: got {v!r}; allowed: a whole number in [{lo}, {hi}]")
        kw[name] = v
    for name, lo, hi in (("quantile", 0.0, 100.0), ("torque_weight", 0.0, 1e6),
                         ("sat_limit", 0.0, 1.0), ("penalty", 0.0, 1e6)):
        v = body.get(name, getattr(TuneSpec, name))
        if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
            raise SpecError(f"tune.{name}: got {v!r}; allowed: a number in [{lo:g}, {hi:g}]")
        kw[name] = float(v)
    metric = body.get("metric", TuneSpec.metric)
    names = metric_names()
    if not isinstance(metric, str) or metric not in names:
        raise SpecError(f"tune.metric: got {metric!r}; allowed: a `tmrctl sim` metric: "
                        + ", ".join(names))
    kw["metric"] = metric
    sampler = body.get("sampler", "tpe")
    if sampler not in ("tpe", "cmaes"):
        raise SpecError(f"tune.sampler: got {sampler!r}; allowed: 'tpe', 'cmaes'")
    kw["sampler"] = sampler
    return spec, TuneSpec(**kw)


def objective(rows: Sequence[dict[str, Any]], ts: TuneSpec) -> float:
    """The ``quantile`` of the metric over the draws plus ``torque_weight`` times the mean
    torque_hp_rms; a diverged, failed or saturated run (sat_frac above ``sat_limit``)
    counts ``penalty`` for its metric (the metric's name is checked when the spec is read)."""
    metric = ts.metric
    vals, hp = [], []
    for r in rows:
        v = r.get(metric)
        bad = (campaign._failed(r) or v is None or not math.isfinite(v)
               or (r.get("sat_frac") or 0.0) > ts.sat_limit)
        vals.append(ts.penalty if bad else float(v))
        h = r.get("torque_hp_rms")
        hp.append(h if h is not None and math.isfinite(h) else 0.0)
    if not vals:
        return math.inf
    return float(np.percentile(vals, ts.quantile) + ts.torque_weight * np.mean(hp))


def _evaluate(client: Any, spec: CampaignSpec, sets: Mapping[str, Any], draws: int,
              seed: int, name: str, chunks: int) -> Any:
    """Submit one small campaign; returns its futures."""
    items = [(r, name) for r in range(draws)]
    size = max(1, math.ceil(draws / max(1, chunks)))
    var = [Variant(name, dict(sets))]
    return [client.submit(campaign.run_batch, spec.text, items[i:i + size], var, seed,
                          pure=False, retries=2) for i in range(0, draws, size)]


def _gather(futs: Sequence[Any]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for f in futs:
        rows.extend(f.result())
    return rows


def _start_sets(spec: CampaignSpec, ctl: str, ranges: Mapping[str, Any]) -> dict[str, Any]:
    base = config.load(base=spec.base)
    out: dict[str, Any] = {"controller.type": ctl}
    for key in ranges:
        section, name = key.rsplit(".", 1)
        out[key] = getattr(config.section(base, section), name)
    return out


def _clip_start(sets: dict[str, Any], ranges: Mapping[str, tuple[float, float, bool]]
                ) -> dict[str, float]:
    return {k: min(max(float(sets[k]), lo), hi) for k, (lo, hi, _) in ranges.items()}


def write_best(path: Path, ctl: str, sets: Mapping[str, Any], note: str) -> None:
    """best.toml: a config file `tmrctl sim --config` and the service take."""
    by_section: dict[str, dict[str, Any]] = {}
    for key, v in sets.items():
        section, name = key.split(".", 1)
        by_section.setdefault(section, {})[name] = v
    by_section.setdefault("controller", {})["type"] = ctl
    lines = [f"# {note}"]
    for section, body in by_section.items():
        lines.append(f"[{section}]")
        for k, v in body.items():
            lines.append(f"{k} = {json.dumps(v)}")
    path.write_text("\n".join(lines) + "\n")


def _figures(study: Any, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    written = []
    if done:
        vals = [t.value for t in done]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([t.number for t in done], vals, ".", label="trial")
        ax.plot([t.number for t in done], np.minimum.accumulate(vals), "-", label="best so far")
        ax.set_xlabel("trial")
        ax.set_ylabel("objective")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.savefig(out / "history.png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        written.append("history.png")
    if len(done) >= 4:
        try:
            imp = optuna.importance.get_param_importances(study)
        except (RuntimeError, ValueError, ImportError) as e:
            print(f"{PROG}: no parameter importances: {e}", file=sys.stderr)
            return written
        fig, ax = plt.subplots(figsize=(6, 0.5 + 0.4 * len(imp)))
        names = list(imp)[::-1]
        ax.barh(names, [imp[n] for n in names])
        ax.set_xlabel("importance (fANOVA)")
        fig.savefig(out / "importance.png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        written.append("importance.png")
    return written


def main(argv: list[str] | None = None) -> int:
    p = cliargs.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("spec", metavar="SPEC.toml")
    p.add_argument("--controller", choices=("smc", "pid"), required=True)
    p.add_argument("--trials", type=positive_int, required=True)
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--workers", type=positive_int)
    p.add_argument("--scheduler", metavar="ADDRESS")
    p.add_argument("--sampler", choices=("tpe", "cmaes"), help="override the spec's sampler")
    a = p.parse_args(argv)
    try:
        spec, ts = parse_tune(campaign_spec.read_text(a.spec), a.spec)
        if a.scheduler is not None:
            campaign.check_address(a.scheduler)
    except (SpecError, campaign.CampaignError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    if a.sampler:
        ts = dataclasses.replace(ts, sampler=a.sampler)
    out = Path(a.out) if a.out else Path("runs") / time.strftime(
        f"tune-{a.controller}-%Y%m%d-%H%M%S")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{PROG}: error: --out {out}: {e.strerror}", file=sys.stderr)
        return 2
    return _run(spec, ts, a, out)


def _run(spec: CampaignSpec, ts: TuneSpec, a: argparse.Namespace, out: Path) -> int:
    import logging

    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend
    from tqdm import tqdm

    optuna.logging.set_verbosity(logging.WARNING)
    ranges = ts.gains[a.controller]
    start = _start_sets(spec, a.controller, ranges)
    storage = JournalStorage(JournalFileBackend(str(out / STUDY)))
    sampler = (optuna.samplers.CmaEsSampler(seed=spec.seed, warn_independent_sampling=False)
               if ts.sampler == "cmaes" else optuna.samplers.TPESampler(seed=spec.seed))
    study = optuna.create_study(study_name=f"tmrctl-{a.controller}", storage=storage,
                                sampler=sampler, direction="minimize", load_if_exists=True)
    for t in study.trials:  # a stopped tune leaves trials RUNNING: they are lost work
        if t.state == optuna.trial.TrialState.RUNNING:
            study.tell(t.number, state=optuna.trial.TrialState.FAIL)
    if not study.trials:
        study.enqueue_trial(_clip_start(start, ranges))
    client = cluster = None
    t0 = time.monotonic()
    try:
        client, cluster = campaign.connect(a.scheduler, a.workers)
        workers = max(1, len(client.scheduler_info().get("workers", {})) or 1)
        complete = sum(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
        bar = tqdm(total=a.trials, initial=min(complete, a.trials), unit="trial",
                   file=sys.stderr, disable=None)
        inflight: dict[Any, tuple[Any, list[Any]]] = {}
        todo = a.trials - complete
        while todo > 0 or inflight:
            while todo > 0 and len(inflight) < workers:
                trial = study.ask()
                sets = {"controller.type": a.controller}
                for key, (lo, hi, log) in ranges.items():
                    sets[key] = trial.suggest_float(key, lo, hi, log=log)
                futs = _evaluate(client, spec, sets, ts.draws, spec.seed, "trial", 1)
                inflight[trial.number] = (trial, futs)
                todo -= 1
            number = next((n for n, (_, futs) in inflight.items()
                           if all(f.done() for f in futs)), None)
            if number is None:
                time.sleep(0.02)
                continue
            trial, futs = inflight.pop(number)
            value = objective(_gather(futs), ts)
            study.tell(trial, value)
            bar.update(1)
            bar.set_postfix(best=f"{study.best_value:.4g}", refresh=False)
        bar.close()
        best = {"controller.type": a.controller, **study.best_params}
        # held-out draws: a seed no training trial used
        vseed = int(np.random.SeedSequence(spec.seed, spawn_key=(2**31 - 1,))
                    .generate_state(1)[0])
        f_best = _evaluate(client, spec, best, ts.validation_draws, vseed, "tuned", workers)
        f_start = _evaluate(client, spec, start, ts.validation_draws, vseed, "start", workers)
        v_best, v_start = objective(_gather(f_best), ts), objective(_gather(f_start), ts)
    except campaign.CampaignError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; the study is in {out / STUDY}; run again to resume",
              file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    keep_tuned = v_best <= v_start
    chosen = best if keep_tuned else start
    note = (f"tmrctl tune --controller {a.controller}: "
            + (f"tuned gains, validation objective {v_best:.4g} against the starting gains' "
               f"{v_start:.4g}" if keep_tuned else
               f"tuning did not beat the starting gains on held-out draws ({v_best:.4g} "
               f"against {v_start:.4g}); these are the starting gains"))
    write_best(out / "best.toml", a.controller, {k: v for k, v in chosen.items()
                                                  if k != "controller.type"}, note)
    figs = _figures(study, out)
    result = {"controller": a.controller, "trials": len(study.trials),
              "best_training_objective": study.best_value, "best_params": study.best_params,
              "validation": {"tuned": v_best, "start": v_start, "draws": ts.validation_draws,
                             "seed": vseed}, "chosen": "tuned" if keep_tuned else "start",
              "objective": dataclasses.asdict(ts) | {"gains": None},
              "wall_s": time.monotonic() - t0}
    (out / "tune.json").write_text(json.dumps(result, indent=1) + "\n")
    print(note)
    for k, v in chosen.items():
        print(f"  {k} = {v}")
    print(f"wrote {out}/: best.toml, tune.json, {STUDY}" + "".join(f", {f}" for f in figs)
          + f" ({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
