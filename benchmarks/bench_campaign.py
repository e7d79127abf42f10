"""Campaign throughput (issue 15): the batch engine against the object path, the 1000-run
campaign (figure-8, 500 Hz inner, 1 kHz plant, RTK, four terrains, mass +/- 20 %) on the
embedded cluster against today's `tmrctl sim` run in two processes, worker scaling,
memory per worker, `tmrctl tune` 100 x 16, and `tmrctl sim` at 1 kHz (the command's own
figure and its end-to-end wall time, on the batch engine and on the object path).

    python benchmarks/bench_campaign.py engine          # per-core rates, engine vs object
    python benchmarks/bench_campaign.py campaign        # 1000 runs, embedded default
    python benchmarks/bench_campaign.py baseline        # tmrctl sim per run, 2 processes
    python benchmarks/bench_campaign.py scaling         # 1 worker against 2
    python benchmarks/bench_campaign.py memory          # worker RSS over the runs
    python benchmarks/bench_campaign.py tune            # 100 trials x 16 runs
    python benchmarks/bench_campaign.py sim             # tmrctl sim, one lap at 1 kHz, both
                                                        # engines, with and without figures
    python benchmarks/bench_campaign.py all

Each section prints its figures and the ratio against its baseline, measured in the same
run; ``--repeat N`` gives the median of N passes. The load average is printed with each
section: on a shared machine the wall-clock figures are what that load allowed, and the
CPU-time figures (``engine``) are the per-core rates.

Targets: 1000 runs <= 30 s wall with start-up; >= 3 M plant ticks/s per core; two workers
>= 1.8 x one; memory per worker flat; tune 100 x 16 <= 5 min; sim >= 50 x real time.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

SPEC = """\
[campaign]
runs = {runs}
seed = 1
controllers = ["smc"]
[base]
sim = {{ trajectory = "figure8", sensing = "rtk", plant_rate = 1000.0 }}
controller = {{ inner_rate = 500.0 }}
[vary]
"sim.terrain" = {{ dist = "choice", values = ["asphalt", "lawn", "dry_sand", "wet_clay"] }}
"robot.m" = {{ dist = "uniform", lo = 13.04, hi = 19.56 }}
"""
TERRAINS = ("asphalt", "lawn", "dry_sand", "wet_clay")
LAP_PLANT_TICKS = 31416  # one figure-8 lap at 1 kHz


def load() -> str:
    return "load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def median_of(repeat: int, fn, *args) -> tuple[float, list[float]]:
    xs = [fn(*args) for _ in range(repeat)]
    return statistics.median(xs), xs


CPU: list[float] = []  # CPU seconds of each campaign's whole process tree


def campaign(tmp: Path, runs: int, workers: int | None, tag: str) -> float:
    """Wall time of `tmrctl campaign` as a user runs it (start-up included); its CPU time
    (the command, the cluster's nannies and workers) is appended to CPU."""
    spec = tmp / f"{tag}.toml"
    spec.write_text(SPEC.format(runs=runs))
    out = tmp / f"{tag}-{time.monotonic_ns()}"
    cmd = [sys.executable, "-m", "tmrctl.host.campaign.command", str(spec), "--out", str(out),
           "--no-report"] + (["--workers", str(workers)] if workers else [])
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    CPU.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
    return wall


def sec_engine(a: argparse.Namespace) -> None:
    """Per-core rates (CPU time) of the engine's closed loop, of a whole run on the engine
    (config, build, loop and metrics) and of the object path, on the same draws."""
    from tmrctl.hil import batch
    from tmrctl.host import simcmd
    from tmrctl.host.campaign import spec as campaign_spec

    spec = campaign_spec.parse(SPEC.format(runs=100))
    cfgs = [spec.config(k, "SMC") for k in range(a.engine_runs)]
    batch.evaluate(cfgs[0])  # compiled code loaded, reference table built
    loop_cpu = whole_cpu = 0.0
    for cfg in cfgs:
        loop_cpu += batch.run(cfg).info["loop_cpu_s"]
        c0 = time.process_time()
        batch.evaluate(cfg)
        whole_cpu += time.process_time() - c0
    k_obj = max(2, a.engine_runs // 10)
    c0 = time.process_time()
    for cfg in cfgs[:k_obj]:
        simcmd.run_one(cfg, "x", progress=False, engine="object")
    obj_cpu = (time.process_time() - c0) / k_obj
    n = len(cfgs)
    ticks = LAP_PLANT_TICKS * n
    per_run = whole_cpu / n
    print(f"[engine] {load()}")
    print(f"  closed loop on the engine: {ticks / loop_cpu / 1e6:.2f} M plant ticks/s per "
          f"core (target >= 3), {1e3 * loop_cpu / n:.1f} ms CPU a lap")
    print(f"  whole run on the engine (build, loop, metrics): {1e3 * per_run:.1f} ms CPU, "
          f"{LAP_PLANT_TICKS / per_run / 1e6:.2f} M plant ticks/s per core")
    print(f"  object path (tmrctl sim's evaluation): {1e3 * obj_cpu:.0f} ms CPU a run; "
          f"engine / object: {obj_cpu / per_run:.1f} x per run, "
          f"{obj_cpu / (loop_cpu / n):.0f} x on the loop alone")


def sec_campaign(a: argparse.Namespace, tmp: Path) -> None:
    CPU.clear()
    med, xs = median_of(a.repeat, campaign, tmp, a.runs, None, "full")
    cpu = statistics.median(CPU)
    print(f"[campaign] {load()}")
    print(f"  {a.runs} runs, embedded default (2 workers), start-up included: median "
          f"{med:.1f} s wall of {[round(x, 1) for x in xs]} (target <= 30 s for 1000); "
          f"{a.runs * LAP_PLANT_TICKS / med / 2 / 1e6:.2f} M plant ticks/s per core "
          "(wall, start-up included)")
    print(f"  CPU time of the whole campaign (command, nannies, workers): {cpu:.1f} s, "
          f"{cpu / a.runs * 1e3:.0f} ms a run; on 2 free cores that is about "
          f"{cpu / 2:.1f} s wall plus the serial part of start-up")
    b = baseline(tmp, a.baseline_runs)
    per = b / a.baseline_runs
    print(f"  baseline: tmrctl sim per run in 2 processes, {a.baseline_runs} runs in {b:.1f} s"
          f" = {per * 1000:.0f} s per 1000 runs; campaign speed-up {per * a.runs / med:.1f} x")


def baseline(tmp: Path, runs: int) -> float:
    """`tmrctl sim` per run as it was before it ran on the batch engine (the object path),
    two at a time (one process per core)."""
    def one(k: int) -> None:
        m = 13.04 + (19.56 - 13.04) * (k % 7) / 6
        subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "sim", "--sensing", "rtk",
                        "--terrain", TERRAINS[k % 4], "--set", f"robot.m={m}", "--seed",
                        str(k + 1), "--no-figures", "--no-log", "--engine", "object",
                        "--out", str(tmp / f"b{k}")],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(2) as ex:
        list(ex.map(one, range(runs)))
    return time.perf_counter() - t0


EXEC_CPU: list[tuple[float, float]] = []  # (workers' CPU s, command's CPU s) per pass


def _execute_time(runs: int, workers: int) -> float:
    """Wall time of the campaign's work on an already started embedded cluster (the
    command's own ``connect``; no start-up). The CPU time of the workers and of this
    process (client, scheduler, nannies) is appended to EXEC_CPU."""
    from tmrctl.host.campaign import runner as camp
    from tmrctl.host.campaign import spec as campaign_spec

    spec = campaign_spec.parse(SPEC.format(runs=runs))
    client, cluster = camp.connect(None, workers)
    try:
        with tempfile.TemporaryDirectory() as d:
            # every worker warm: compiled code loaded, the reference table built
            client.run(camp.run_batch, spec.text, [(0, "SMC")])
            camp.prepare_out(Path(d) / "w", spec.with_runs(workers * 2), False)
            camp.execute(spec.with_runs(workers * 2), Path(d) / "w", client)
            camp.prepare_out(Path(d) / "o", spec, False)
            w0 = sum(client.run(time.process_time).values())
            c0 = time.process_time()
            t0 = time.perf_counter()
            camp.execute(spec, Path(d) / "o", client)
            wall = time.perf_counter() - t0
            EXEC_CPU.append((sum(client.run(time.process_time).values()) - w0,
                             time.process_time() - c0))
            return wall
    finally:
        client.close()
        cluster.close()


def _plain_worker(text: str, runs: list[int], barrier, results) -> None:
    from tmrctl.host.campaign import runner as camp

    camp.run_batch(text, [(runs[0], "SMC")])  # compiled code loaded, reference table built
    barrier.wait()
    c0 = time.process_time()
    camp.run_batch(text, [(r, "SMC") for r in runs])
    results.put((time.process_time() - c0, time.monotonic()))


def _plain_time(runs: int, procs: int) -> float:
    """The machine's own scaling, no Dask: the campaign's runs split evenly over
    ``procs`` plain processes started together. Returns the wall time of the slowest;
    its CPU time per run is appended to PLAIN_CPU."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(procs + 1), ctx.Queue()
    text = SPEC.format(runs=runs)
    ps = [ctx.Process(target=_plain_worker, args=(text, list(range(k, runs, procs)), barrier,
                                                  results)) for k in range(procs)]
    for p in ps:
        p.start()
    barrier.wait()
    t0 = time.monotonic()
    got = [results.get() for _ in ps]
    for p in ps:
        p.join()
    PLAIN_CPU.append(sum(c for c, _ in got) / runs)
    return max(t for _, t in got) - t0


PLAIN_CPU: list[float] = []


def sec_scaling(a: argparse.Namespace, tmp: Path) -> None:
    n = a.scaling_runs
    PLAIN_CPU.clear()
    p1, _ = median_of(a.repeat, _plain_time, n, 1)
    p2, _ = median_of(a.repeat, _plain_time, n, 2)
    pc1, pc2 = (statistics.median(PLAIN_CPU[:a.repeat]) * 1e3,
                statistics.median(PLAIN_CPU[a.repeat:]) * 1e3)
    EXEC_CPU.clear()
    w1, x1 = median_of(a.repeat, _execute_time, n, 1)
    cpu1 = EXEC_CPU[:]
    EXEC_CPU.clear()
    w2, x2 = median_of(a.repeat, _execute_time, n, 2)
    cpu2 = EXEC_CPU[:]
    c1, y1 = median_of(a.repeat, campaign, tmp, n, 1, "w1")
    c2, y2 = median_of(a.repeat, campaign, tmp, n, 2, "w2")

    def per_run(cpu: list[tuple[float, float]]) -> str:
        wk = statistics.median(c[0] for c in cpu) / n * 1e3
        cmd = statistics.median(c[1] for c in cpu)
        return f"workers {wk:.1f} ms CPU a run, the command's process {cmd:.1f} s CPU"

    print(f"[scaling] {load()}")
    print(f"  {n} runs on a started cluster: 1 worker {w1:.1f} s {[round(x, 1) for x in x1]},"
          f" 2 workers {w2:.1f} s {[round(x, 1) for x in x2]}: {w1 / w2:.2f} x "
          "(target >= 1.8)")
    print(f"  CPU, 1 worker: {per_run(cpu1)}; 2 workers: {per_run(cpu2)}")
    print(f"  the machine's own scaling (no Dask): the runs in 1 plain process {p1:.1f} s "
          f"({pc1:.1f} ms CPU a run), split over 2 started together {p2:.1f} s ({pc2:.1f} ms "
          f"CPU a run): {p1 / p2:.2f} x")
    print(f"  the same as `tmrctl campaign` with start-up: 1 worker {c1:.1f} s "
          f"{[round(x, 1) for x in y1]}, 2 workers {c2:.1f} s {[round(x, 1) for x in y2]}: "
          f"{c1 / c2:.2f} x")


def sec_memory(a: argparse.Namespace) -> None:
    """RSS of one embedded worker (MB, the command's own cluster settings) after every
    block of runs."""
    import psutil

    from tmrctl.host.campaign import runner as camp
    from tmrctl.host.campaign import spec as campaign_spec

    spec = campaign_spec.parse(SPEC.format(runs=a.memory_runs))
    out = []
    cl, c = camp.connect(None, 1)
    try:
        for block in range(0, a.memory_runs, 50):
            items = [(r, "SMC") for r in range(block, min(a.memory_runs, block + 50))]
            cl.submit(camp.run_batch, spec.text, items, pure=False).result()
            rss = cl.run(lambda: psutil.Process().memory_info().rss / 1e6)
            out.append(round(next(iter(rss.values()))))
    finally:
        cl.close()
        c.close()
    print(f"[memory] worker RSS after each 50 runs (MB): {out}")


def sec_tune(a: argparse.Namespace, tmp: Path) -> None:
    spec = tmp / "tune.toml"
    spec.write_text(SPEC.format(runs=1) + "[tune]\ndraws = 16\nvalidation_draws = 16\n")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tmrctl.host.campaign.tune", str(spec), "--controller",
                    "pid", "--trials", str(a.trials), "--out", str(tmp / f"tune{t0}")],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    print(f"[tune] {load()}")
    print(f"  tmrctl tune {a.trials} trials x 16 runs (+ 2 x 16 validation): {wall:.0f} s "
          f"(target <= 300 s for 100 trials); {wall / (a.trials * 16 + 32) * 1e3:.0f} ms a "
          "run, start-up included")


def sim_command(tmp: Path, tag: str, *extra: str) -> tuple[float, float, str]:
    """`tmrctl sim`, one lap at 1 kHz inner, terrain plant, RTK, MCAP written, as a user runs
    it: (the command's own x real time, its wall time from process start to exit, the
    engine it names)."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "sim", "--sensing", "rtk",
                        "--set", "controller.inner_rate=1000", *extra, "--out",
                        str(tmp / f"sim-{tag}-{time.monotonic_ns()}")],
                       capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    got = re.search(r"\((\d+) x real time; ([^;)]+)", p.stdout)
    return float(got.group(1)), wall, got.group(2)


def sec_sim(a: argparse.Namespace, tmp: Path) -> None:
    from tmrctl.hil import batch

    if not batch.compiled():  # a first run on a fresh install compiles: not timed here
        sim_command(tmp, "warm", "--engine", "batch", "--no-figures", "--no-log")
    print(f"[sim] {load()}")
    rows = {}
    for k in range(a.repeat):  # interleaved, so that the machine's load hits all alike
        for name, extra in (("batch engine, no figures", ("--no-figures",)),
                            ("batch engine, figures", ()),
                            ("object path, no figures", ("--engine", "object",
                                                          "--no-figures")),
                            ("object path, figures", ("--engine", "object"))):
            rows.setdefault(name, []).append(sim_command(tmp, str(k), *extra))
    print(f"  tmrctl sim, one lap (31.4 s), 1 kHz inner, terrain plant, RTK, MCAP written; "
          f"median of {a.repeat}:")
    for name, rs in rows.items():
        x = statistics.median(r[0] for r in rs)
        wall = statistics.median(r[1] for r in rs)
        print(f"    {name:26s} the command's figure {x:5.0f} x real time (target >= 50); "
              f"end to end {wall:5.2f} s wall ({31.4 / wall:4.1f} x real time); "
              f"engine: {rs[0][2]}")
    base = statistics.median(r[1] for r in rows["object path, no figures"])
    fast = statistics.median(r[1] for r in rows["batch engine, no figures"])
    print(f"  end to end, no figures: batch engine {base / fast:.2f} x the object path")
    print(f"  {load()}")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("sections", nargs="*", default=["engine", "campaign"],
                   choices=("engine", "campaign", "scaling", "memory", "tune", "sim", "all",
                            "baseline"))
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--baseline-runs", type=int, default=20)
    p.add_argument("--engine-runs", type=int, default=40)
    p.add_argument("--scaling-runs", type=int, default=1000)
    p.add_argument("--memory-runs", type=int, default=300)
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args()
    secs = set(a.sections)
    if "all" in secs:
        secs = {"engine", "campaign", "scaling", "memory", "tune", "sim"}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if "engine" in secs:
            sec_engine(a)
        if "campaign" in secs:
            sec_campaign(a, tmp)
        elif "baseline" in secs:
            b = baseline(tmp, a.baseline_runs)
            print(f"[baseline] {load()}: {a.baseline_runs} runs in {b:.1f} s = "
                  f"{b / a.baseline_runs * 1000:.0f} s per 1000 runs")
        if "scaling" in secs:
            sec_scaling(a, tmp)
        if "memory" in secs:
            sec_memory(a)
        if "tune" in secs:
            sec_tune(a, tmp)
        if "sim" in secs:
            sec_sim(a, tmp)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
