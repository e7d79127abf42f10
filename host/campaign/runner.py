"""Monte Carlo campaigns: many simulated runs drawn from a spec, run on Dask workers (an
embedded ``LocalCluster`` by default, or any ``dask scheduler``), with every run's row
written to Parquet as its batch finishes.

Results live in ``DIR/runs.parquet/``, a Parquet dataset folder with one part file per
finished batch. A part file is written to a temporary name and renamed, so a killed
campaign loses at most the batches in flight, and ``--resume`` runs exactly the
(run, variant) pairs that no part file holds yet.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from tmrctl.firmware.config import Config
from tmrctl.host.campaign.spec import CampaignSpec, SpecError, Variant, parse

RESULTS = "runs.parquet"
SPEC_COPY = "spec.toml"
META = "campaign.json"
NONDETERMINISTIC = ("wall_s",)
"""Columns of `tmrctl sim` metrics left out of a row: they differ from one machine to
the next, and a row must be the same wherever it was computed."""

ADDRESS_RE = re.compile(r"^(tcp|tls|inproc|ucx)://[\w.\-\[\]:]+$|^[\w.\-]+:\d{1,5}$")


class CampaignError(RuntimeError):
    """A campaign that cannot start or continue; the message names the problem."""


@functools.lru_cache(maxsize=8)
def _spec(text: str) -> CampaignSpec:
    return parse(text, extra_tables=("tune",))


def evaluate(cfg: Config, label: str) -> tuple[dict[str, Any], str]:
    """Every metric of `tmrctl sim` for one config, and the engine that computed them:
    "batch" (tmrctl.hil.batch, held equal to the object path by tests), or "object: WHY"
    where the batch engine does not implement what the config uses."""
    from tmrctl.hil import batch
    from tmrctl.host.analysis import evaluate as analysis

    try:
        return batch.evaluate(cfg), "batch"
    except batch.Unsupported as e:
        return analysis.run_one(cfg, label, progress=False)[1], f"object: {e}"


def run_one(spec: CampaignSpec, run: int, variant: str) -> dict[str, Any]:
    """Simulate one (run, variant) and return its row: run, variant, seed, the draw
    (``draw.section.key`` columns), the engine, and every metric of `tmrctl sim`."""
    from tmrctl.hil import sim

    seed, values = spec.draw(run)
    row: dict[str, Any] = {"run": run, "variant": variant, "seed": seed, "error": ""}
    row.update({f"draw.{k}": v for k, v in values.items()})
    try:
        cfg = spec.config(run, variant)
        m, row["engine"] = evaluate(cfg, variant)
    except (SpecError, sim.ScenarioError) as e:
        row["error"] = str(e)[:500]
        row["diverged"] = True
        return row
    for k, v in m.items():
        if k not in NONDETERMINISTIC:
            row[k] = v
    return row


def run_batch(spec_text: str, items: Sequence[tuple[int, str]],
              variants: Sequence[Variant] | None = None, seed: int | None = None
              ) -> list[dict[str, Any]]:
    """A worker's task: the rows of a batch of (run, variant) pairs. ``variants`` and
    ``seed`` replace the spec's (tuning's trials and held-out validation draws)."""
    from tmrctl.firmware import nearest

    nearest.compile_now()  # the metrics' search: a campaign's runs are many
    spec = _spec(spec_text)
    if variants is not None:
        spec = dataclasses.replace(spec, variants=tuple(variants))
    if seed is not None:
        spec = dataclasses.replace(spec, seed=seed)
    return [run_one(spec, run, variant) for run, variant in items]


# --- the results table --------------------------------------------------------------------

TEXT_COLUMNS = ("variant", "error", "engine", "diverged_by", "actuator_abuse", "controller",
                "plant", "terrain", "sensing", "trajectory")
"""Columns that are text even in a batch where every value is missing (None), so that part
files of different batches have the same types."""


def _column_types(rows: Sequence[dict[str, Any]]) -> dict[str, str]:
    kinds: dict[str, str] = {}
    for row in rows:
        for k, v in row.items():
            if k in TEXT_COLUMNS:
                kinds[k] = "string"
            elif v is None:
                kinds.setdefault(k, "float")
            elif isinstance(v, bool):
                kinds[k] = "bool" if kinds.get(k, "bool") == "bool" else "string"
            elif isinstance(v, int) and k in ("run", "seed"):
                kinds[k] = "int"
            elif isinstance(v, int | float):
                if kinds.get(k) not in ("string",):
                    kinds[k] = "float"
            else:
                kinds[k] = "string"
    return kinds


def to_table(rows: Sequence[dict[str, Any]]) -> Any:
    """Rows as a pyarrow Table: numbers as float64 (missing as NaN), run and seed as int64,
    flags as bool, text as string, so every part file has the same types."""
    import pyarrow as pa

    kinds = _column_types(rows)
    cols: dict[str, Any] = {}
    for k, kind in kinds.items():
        vals = [row.get(k) for row in rows]
        if kind == "float":
            cols[k] = pa.array([math.nan if v is None else float(v) for v in vals],
                               pa.float64())
        elif kind == "int":
            cols[k] = pa.array([int(v) for v in vals], pa.int64())
        elif kind == "bool":
            cols[k] = pa.array([bool(v) for v in vals], pa.bool_())
        else:
            cols[k] = pa.array(["" if v is None else str(v) for v in vals], pa.string())
    return pa.table(cols)


def _part_name(items: Sequence[tuple[int, str]]) -> str:
    h = hashlib.sha256(repr(sorted(items)).encode()).hexdigest()[:12]
    return f"part-{min(r for r, _ in items):08d}-{h}.parquet"


def write_part(out: Path, items: Sequence[tuple[int, str]],
               rows: Sequence[dict[str, Any]]) -> Path:
    """Write one batch's rows as a part file, atomically."""
    import pyarrow.parquet as pq

    d = out / RESULTS
    d.mkdir(parents=True, exist_ok=True)
    final = d / _part_name(items)
    tmp = d / f".{final.name}.tmp"
    pq.write_table(to_table(rows), tmp)
    os.replace(tmp, final)
    return final


def read_results(out: str | Path) -> Any:
    """Every finished row, sorted by run then variant (a pyarrow Table; empty if none)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    d = Path(out) / RESULTS
    parts = sorted(d.glob("part-*.parquet")) if d.is_dir() else []
    if not parts:
        return pa.table({"run": pa.array([], pa.int64()), "variant": pa.array([], pa.string())})
    tables = [pq.read_table(p) for p in parts]
    table = pa.concat_tables(tables, promote_options="permissive")
    return table.sort_by([("run", "ascending"), ("variant", "ascending")])


def done_items(out: Path) -> set[tuple[int, str]]:
    t = read_results(out)
    return set(zip(t.column("run").to_pylist(), t.column("variant").to_pylist(), strict=True))


# --- running --------------------------------------------------------------------------------

def check_address(address: str) -> str:
    """A scheduler address as Dask takes it; refuses what cannot be one."""
    a = address.strip()
    if not ADDRESS_RE.match(a):
        raise CampaignError(f"--scheduler {address!r}: not a scheduler address "
                            "(expected tcp://HOST:PORT)")
    return a if "://" in a else f"tcp://{a}"


def connect(scheduler: str | None, workers: int | None) -> tuple[Any, Any]:
    """A Dask client: to ``scheduler``, or to an embedded LocalCluster with one worker
    process per core (``workers`` overrides). Returns (client, cluster or None)."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        address = check_address(scheduler)
        _probe(address)
        try:
            return Client(address, timeout="10s"), None
        except (OSError, TimeoutError) as e:
            raise CampaignError(f"--scheduler {address}: cannot reach the scheduler: "
                                f"{str(e).splitlines()[0][:200]}") from None
    import dask

    n = workers or len(os.sched_getaffinity(0))
    with dask.config.set(EMBEDDED_DASK_CONFIG):  # the nannies pass it on to their workers
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR,
                               host="127.0.0.1")
    return Client(cluster), cluster


EMBEDDED_DASK_CONFIG = {
    # each worker's event loop samples the task thread's stack every 10 ms for the
    # dashboard's profile, which the embedded cluster does not serve: about 2 % of a core
    "distributed.worker.profile.enabled": False,
    # host and process statistics for the dashboard (psutil, every 0.5 s), memory checks
    # (every 0.1 s, in the workers and in their nannies) and the event loop's health
    # check (every 20 ms): together another 2 % of a core in each worker and in the
    # command's process; a campaign's workers hold a few hundred MB, so checked every
    # second is soon enough
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.tick.interval": "500ms",
    # Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536, to hand freed memory
    # back to the system early; setting it fixes glibc's mmap threshold at 128 kB, so that
    # every array of a run's signals (a lap is 15.7 k samples, 126 kB) is a fresh mmap
    # and its pages faulted in again: a quarter more CPU a run. glibc's own adaptive
    # threshold reuses that memory, and a worker's memory stays flat without it
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}
"""Dask settings of the embedded cluster (a cluster given by ``--scheduler`` keeps its
own; docs/campaigns.md gives them for ``dask worker``)."""


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail at once on a TCP address nothing listens on (Dask's own connect retries for
    its whole timeout)."""
    import socket

    scheme, _, rest = address.partition("://")
    if scheme != "tcp":
        return
    host, _, port = rest.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as e:
        raise CampaignError(f"--scheduler {address}: cannot reach the scheduler: "
                            f"{getattr(e, 'strerror', None) or e}") from None


def batches(items: Sequence[tuple[int, str]], size_runs: int, taper_workers: int = 0
            ) -> list[list[tuple[int, str]]]:
    """Group items by run into batches of ``size_runs`` runs (all variants of a run stay
    together, so a worker builds each draw once). With ``taper_workers``, the last
    batches shrink (see :func:`taper`) so that that many workers finish together."""
    order = list(dict.fromkeys(r for r, _ in items))
    sizes = taper(len(order), size_runs, taper_workers) if taper_workers else None
    out: list[list[tuple[int, str]]] = []
    cur: list[tuple[int, str]] = []
    runs: set[int] = set()
    for it in items:
        limit = sizes[min(len(out), len(sizes) - 1)] if sizes else size_runs
        if it[0] not in runs and len(runs) >= limit:
            out.append(cur)
            cur, runs = [], set()
        cur.append(it)
        runs.add(it[0])
    if cur:
        out.append(cur)
    return out


TAPER_MIN_RUNS = 2  # a task's own cost (scheduling, its part file) is a few ms


def taper(runs: int, size_runs: int, workers: int) -> list[int]:
    """Runs per task for ``runs`` runs: ``size_runs`` each until the last ones, which
    hold at most the remaining runs over twice the workers (guided self-scheduling), down
    to TAPER_MIN_RUNS. Equal tasks would leave a worker idle for up to a whole task at
    the end while another finishes its last; tapered, the idle time is a small task's."""
    out: list[int] = []
    left = runs
    while left > 0:
        k = min(size_runs, max(TAPER_MIN_RUNS, math.ceil(left / (2 * max(1, workers)))),
                left)
        out.append(k)
        left -= k
    return out


TASK_RUNS_BATCH = 50  # batch engine: ~20 ms a run, so a task of ~1 s
TASK_RUNS_OBJECT = 10  # object path: ~1 s a run
TASKS_PER_WORKER = 4  # at least, so that workers finish together and a loss costs little


def task_runs(spec: CampaignSpec, pairs: int, workers: int) -> int:
    """Runs per task: the spec's batch_size, else sized for the engine that runs the spec
    (larger tasks on the batch engine, whose runs are fast) and for the workers."""
    if spec.batch_size is not None:
        return spec.batch_size
    from tmrctl.hil import batch

    try:
        fast = all(batch.unsupported(spec.config(0, v.name)) is None for v in spec.variants)
    except SpecError:
        fast = False
    cap = TASK_RUNS_BATCH if fast else TASK_RUNS_OBJECT
    runs = math.ceil(pairs / max(1, len(spec.variants)))
    return max(1, min(cap, math.ceil(runs / (TASKS_PER_WORKER * max(1, workers)))))


def _workers(client: Any) -> int:
    try:
        return len(client.scheduler_info().get("workers", {})) or 1
    except (OSError, TimeoutError, AttributeError):
        return 1


def prepare_out(out: Path, spec: CampaignSpec, resume: bool) -> None:
    """Create the out dir, or check that it holds this campaign when resuming."""
    meta = out / META
    if meta.exists():
        try:
            old = json.loads(meta.read_text())
        except (OSError, ValueError):
            raise CampaignError(f"{meta}: unreadable; not a campaign folder") from None
        if not resume:
            raise CampaignError(f"{out} already holds a campaign; use --resume to finish "
                                "it, or another --out")
        if old.get("digest") != spec.digest:
            raise CampaignError(f"{out} holds another campaign (spec changed); --resume "
                                "needs the same spec")
    elif resume and (out / RESULTS).exists():
        raise CampaignError(f"{out}: no {META}; not a campaign folder")
    elif out.exists() and not out.is_dir():
        raise CampaignError(f"--out {out}: not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / SPEC_COPY).write_text(spec.text)
        meta.write_text(json.dumps({"digest": spec.digest, "runs": spec.runs,
                                    "seed": spec.seed,
                                    "variants": [v.name for v in spec.variants]}) + "\n")
    except OSError as e:
        raise CampaignError(f"--out {out}: cannot write: {e.strerror}") from None


def execute(spec: CampaignSpec, out: Path, client: Any,
            progress: Callable[[int, int, int], None] | None = None) -> int:
    """Run every pair not yet in ``out`` on ``client``; each finished batch is written at
    once. Returns the number of rows written. ``progress(done, total, failures)``."""
    from distributed import as_completed

    done = done_items(out)
    todo = [it for it in spec.items() if it not in done]
    total = len(spec.items())
    failures = _failures(out)
    if progress:
        progress(len(done), total, failures)
    if not todo:
        return 0
    workers = _workers(client)
    groups = batches(todo, task_runs(spec, len(todo), workers),
                     0 if spec.batch_size is not None else workers)
    futures = {}
    for g in groups:
        key = f"tmrctl-campaign-{spec.digest}-{_part_name(g)}"
        fut = client.submit(run_batch, spec.text, g, key=key, pure=False, retries=2)
        futures[fut] = g
    written = 0
    count = len(done)
    for fut in as_completed(futures):
        g = futures[fut]
        rows = fut.result()
        write_part(out, g, rows)
        written += len(rows)
        count += len(rows)
        failures += sum(1 for r in rows if _failed(r))
        if progress:
            progress(count, total, failures)
        fut.release()
    return written


def _failed(row: dict[str, Any]) -> bool:
    return bool(row.get("diverged")) or bool(row.get("error"))


def _failures(out: Path) -> int:
    t = read_results(out)
    if t.num_rows == 0:
        return 0
    names = t.column_names
    div = t.column("diverged").to_pylist() if "diverged" in names else [False] * t.num_rows
    err = t.column("error").to_pylist() if "error" in names else [""] * t.num_rows
    return sum(1 for d, e in zip(div, err, strict=True) if d or e)


def run_config(out: str | Path, run: int, variant: str | None = None
               ) -> tuple[Config, str]:
    """The config of run ``run`` of the campaign in ``out`` (for `tmrctl sim
    --from-campaign`); ``variant`` defaults to the spec's first."""
    path = Path(out) / SPEC_COPY
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        raise CampaignError(f"{out}: no readable {SPEC_COPY}; not a campaign folder") from None
    try:
        spec = parse(text, str(path))
    except SpecError as e:
        raise CampaignError(str(e)) from None
    try:
        runs = int(json.loads((Path(out) / META).read_text())["runs"])
    except (OSError, ValueError, KeyError, TypeError):
        runs = spec.runs
    if not 0 <= run < runs:
        raise CampaignError(f"--run {run}: the campaign has runs 0 to {runs - 1}")
    name = variant if variant is not None else spec.variants[0].name
    try:
        return spec.config(run, name), name
    except SpecError as e:
        raise CampaignError(str(e)) from None


def iter_rows(out: str | Path) -> Iterable[dict[str, Any]]:
    t = read_results(out)
    yield from t.to_pylist()
