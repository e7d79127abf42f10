"""Campaign throughput: the issue's 1000-run campaign (figure-8, 500 Hz inner, 1 kHz plant,
RTK, four terrains, mass +/- 20 %) on the embedded cluster, against today's `tmrctl sim`
run in two processes (the baseline), plus worker scaling and memory per worker.

    python benchmarks/bench_campaign.py                 # 1000 runs; baseline on 40
    python benchmarks/bench_campaign.py --runs 200      # a shorter pass
    python benchmarks/bench_campaign.py --tune          # also 100 trials x 16 runs

Targets (issue 15): 1000 runs <= 30 s wall with start-up; >= 3 M plant ticks/s per core;
two workers >= 1.8 x one; memory per worker flat; tune 100 x 16 <= 5 min.
"""

from __future__ import annotations

import argparse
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
batch_size = 10
[base]
sim = {{ trajectory = "figure8", sensing = "rtk", plant_rate = 1000.0 }}
controller = {{ inner_rate = 500.0 }}
[vary]
"sim.terrain" = {{ dist = "choice", values = ["asphalt", "lawn", "dry_sand", "wet_clay"] }}
"robot.m" = {{ dist = "uniform", lo = 13.04, hi = 19.56 }}
"""
TERRAINS = ("asphalt", "lawn", "dry_sand", "wet_clay")


def campaign(tmp: Path, runs: int, workers: int | None, tag: str) -> float:
    spec = tmp / f"{tag}.toml"
    spec.write_text(SPEC.format(runs=runs))
    cmd = [sys.executable, "-m", "tmrctl.host.campaign.command", str(spec), "--out",
           str(tmp / tag), "--no-report"] + (["--workers", str(workers)] if workers else [])
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def baseline(tmp: Path, runs: int) -> float:
    """`tmrctl sim` per run, two at a time (one process per core)."""
    def one(k: int) -> None:
        m = 13.04 + (19.56 - 13.04) * (k % 7) / 6
        subprocess.run([sys.executable, "-m", "tmrctl.host.cli", "sim", "--sensing", "rtk",
                        "--terrain", TERRAINS[k % 4], "--set", f"robot.m={m}", "--seed",
                        str(k + 1), "--no-figures", "--no-log", "--out", str(tmp / f"b{k}")],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(2) as ex:
        list(ex.map(one, range(runs)))
    return time.perf_counter() - t0


def worker_memory(runs: int) -> list[float]:
    """RSS of each embedded worker (MB) after every block of runs."""
    from distributed import Client, LocalCluster

    from tmrctl.host.campaign import runner as camp
    from tmrctl.host.campaign import spec as campaign_spec

    spec = campaign_spec.parse(SPEC.format(runs=runs))
    out = []
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as c, \
            Client(c) as cl:
        import psutil

        for block in range(0, runs, 20):
            items = [(r, "SMC") for r in range(block, min(runs, block + 20))]
            cl.submit(camp.run_batch, spec.text, items, pure=False).result()
            rss = cl.run(lambda: psutil.Process().memory_info().rss / 1e6)
            out.append(round(next(iter(rss.values())), 1))
    return out


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--baseline-runs", type=int, default=40)
    p.add_argument("--tune", action="store_true")
    a = p.parse_args()
    lap_ticks = 31.4159 * 1000  # plant ticks per lap at 1 kHz
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        wall = campaign(tmp, a.runs, None, "full")
        print(f"campaign, {a.runs} runs, embedded default: {wall:.1f} s wall "
              f"(target <= 30 s for 1000); {a.runs * lap_ticks / wall / 2 / 1e6:.2f} M plant "
              "ticks/s per core (target >= 3)")
        b = baseline(tmp, a.baseline_runs)
        per = b / a.baseline_runs
        print(f"baseline: tmrctl sim in 2 processes, {a.baseline_runs} runs in {b:.1f} s = "
              f"{per * 1000:.0f} s per 1000 runs; campaign / baseline speed-up "
              f"{per * a.runs / wall:.2f} x")
        n = max(20, a.runs // 5)
        w1 = campaign(tmp, n, 1, "w1")
        w2 = campaign(tmp, n, 2, "w2")
        print(f"scaling on {n} runs: 1 worker {w1:.1f} s, 2 workers {w2:.1f} s: "
              f"{w1 / w2:.2f} x (target >= 1.8; start-up included)")
        if a.tune:
            spec = tmp / "tune.toml"
            spec.write_text(SPEC.format(runs=1) + "[tune]\ndraws = 16\nvalidation_draws = 16\n")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "tmrctl.host.campaign.tune", str(spec),
                            "--controller", "pid", "--trials", "100", "--out",
                            str(tmp / "tune")], check=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
            print(f"tune 100 trials x 16 runs: {time.perf_counter() - t0:.0f} s "
                  "(target <= 300 s)")
    try:
        mem = worker_memory(100)
        print(f"worker RSS after each 20 runs (MB): {mem}")
    except ImportError:
        print("worker memory: psutil not installed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
