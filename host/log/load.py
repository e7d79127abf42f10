"""Load a tmrctl MCAP log for the replay and report tools: check it, stream it once, and
keep only what the window needs (the tick columns, events, timing snapshots).

A log is accepted if it carries ``/tick`` messages of schema ``tmrctl.Tick``; its
``tmrctl.log`` metadata record names the schema version, which must be one this tmrctl
reads (``SUPPORTED_SCHEMA_VERSIONS``). Anything else is a :class:`LogError` (exit code 2
in the tools) whose message names the problem. A log cut off by a crash is read up to its
last complete chunk (``LogRun.truncated`` says so).

Times: ``--from``/``--to`` windows and the metrics' time axis are seconds from the first
message of the log. For simulator logs that is the simulated time itself (it starts at 0).

Signals: the log's tick fields keep their names, the ones of ``tmrctl.hil.sim.SIGNALS``
(the vocabulary of ``tmrctl.firmware.signals``: ``x``/``y``/``phi`` the controller's
estimate, ``x_true``/``y_true``/``phi_true`` the truth, NaN in a robot's log), so that
``tmrctl.firmware.metrics.compute`` (the one metrics implementation) and
``tmrctl.host.analysis.figures`` work on them unchanged. Tracking is judged on
``signals.actual_path``: the TRUE pose when the log has one (simulator), otherwise the
controller's estimate (``LogRun.pose_source`` says which).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware import config as fw_config
from tmrctl.firmware import metrics as fw_metrics
from tmrctl.firmware import signals
from tmrctl.firmware.io.telemetry import FLAG_SATURATED, FLAG_SPEED_LIMITED
from tmrctl.host.log import scan as logscan
from tmrctl.host.log import schemas
from tmrctl.host.log.mcap_log import LOG_METADATA, segment_paths

SUPPORTED_SCHEMA_VERSIONS: tuple[int, ...] = (1, 2)  # 2 changed only tmrctl.Timing's cost
# fields: late_* and cost_total_p99_us are in both, cost_own/wire only in 2 (NaN in 1)
"""Schema versions (``tmrctl.log`` metadata ``schema_version``) this code reads."""

TICK_TOPIC = "/tick"
TICK_SCHEMA = "tmrctl.Tick"
TICK_COLUMNS: tuple[str, ...] = (
    "t", "x", "y", "phi", "x_d", "y_d", "phi_d", "w_l", "w_r", "w_l_ref", "w_r_ref",
    "T_l", "T_r", "s_l_hat", "s_r_hat", "s_l", "s_r", "x_true", "y_true", "phi_true",
    "flags", "supervisor",
)  # fmt: skip
"""The tick fields kept in memory (8 bytes each per tick: 176 B/tick, 53 MB for 10 min
at 500 Hz; phi_d for the cross-track metrics). Everything else stays on disk (export it
with --csv)."""

MAX_EVENTS = 10_000  # events kept in memory; the rest are only counted
_BLOCK = 8192  # ticks per numpy block while streaming


class LogError(Exception):
    """A log the tools cannot use; the message names the file and the problem."""


@dataclass
class LogRun:
    """One log (or a window of it), loaded."""

    path: Path
    paths: list[Path]
    metadata: dict[str, dict[str, Any]]
    schema_version: int | None
    scan: logscan.ScanStats
    t0: float  # log time of the log's first message, s
    window: tuple[float | None, float | None]  # --from / --to, s from t0
    ticks: dict[str, np.ndarray]
    events: list[dict[str, Any]] = field(default_factory=list)
    events_total: int = 0
    timing: dict[str, np.ndarray] = field(default_factory=dict)
    recorder: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)

    # ---------------------------------------------------------------- facts

    @property
    def truncated(self) -> list[str]:
        """One line per file that was cut off or damaged (empty: the log is whole)."""
        return self.scan.truncated

    @property
    def n_ticks(self) -> int:
        """Ticks in the window."""
        return len(self.ticks["t"])

    @property
    def has_true_pose(self) -> bool:
        """True if every tick of the window carries the true pose (simulator logs)."""
        return signals.has_truth(self.ticks)

    @property
    def pose_source(self) -> str:
        """"true" (simulator's true pose) or "estimate" (the controller's estimate): the
        pose the tracking metrics are judged on (signals.actual_path)."""
        return signals.path_source(self.ticks)

    @property
    def is_simulation(self) -> bool:
        """True for a simulator log (true pose and the simulator's run record)."""
        return self.has_true_pose and "terrain" in self.metadata.get("run", {})

    def label(self) -> str:
        """A short name for tables: the controller type, else the file name."""
        ctrl = self.section("controller").get("type")
        return str(ctrl).upper() if isinstance(ctrl, str) and ctrl else self.path.stem

    def section(self, name: str) -> dict[str, Any]:
        """A config section from the metadata (``config.<name>`` or ``<name>``), or {}."""
        return dict(self.metadata.get(f"config.{name}") or self.metadata.get(name) or {})

    def config_base(self) -> dict[str, dict[str, Any]]:
        """The config sections recorded in the log (unvalidated)."""
        return {s: self.section(s) for s in fw_config.SCHEMA if self.section(s)}

    def config(self, overrides: Iterable[str] = ()) -> fw_config.Config:
        """The recorded config, validated (as ``config.from_dict``), with ``--set``
        overrides; raises ConfigError."""
        return fw_config.load(base=self.config_base(), overrides=list(overrides))

    def metric_params(self) -> tuple[float, float, float]:
        """(torque_max, r, hold_speed) for metrics: from the recorded config, else the
        defaults (noted)."""
        d = fw_config.Config()
        robot, obs = self.section("robot"), self.section("observer")
        run = self.metadata.get("run", {})
        vals = []
        for key, src, default in (("torque_max", robot, d.robot.torque_max),
                                  ("r", robot, d.robot.r),
                                  ("hold_speed", obs, d.observer.hold_speed)):
            v = src.get(key, run.get(key) if key == "torque_max" else None)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                self._note(f"{key} not recorded in the log: metrics use the default {default}")
                v = default
            vals.append(float(v))
        return vals[0], vals[1], vals[2]

    # ------------------------------------------------------------- signals

    def signals(self) -> dict[str, np.ndarray]:
        """The window's signals by the names of tmrctl.hil.sim.SIGNALS (see module doc)."""
        c = self.ticks
        flags = np.nan_to_num(c["flags"], nan=0.0).astype(np.int64)
        return {
            "t": c["t"] - self.t0,
            **{k: c[k] for k in (*signals.ESTIMATE, *signals.TRUTH)},
            "x_d": c["x_d"], "y_d": c["y_d"], "phi_d": c["phi_d"],
            "w_l": c["w_l"], "w_r": c["w_r"], "w_l_ref": c["w_l_ref"], "w_r_ref": c["w_r_ref"],
            "T_l": c["T_l"], "T_r": c["T_r"],
            "s_l": c["s_l"], "s_r": c["s_r"], "s_l_hat": c["s_l_hat"], "s_r_hat": c["s_r_hat"],
            "sat": (flags & FLAG_SATURATED).astype(float),
            "speed_limited": ((flags & FLAG_SPEED_LIMITED) > 0).astype(float),
        }  # fmt: skip

    def runs(self) -> list[dict[str, Any]]:
        """The trajectory runs in the window: each stretch of ticks with a reference.

        Each: ``i0``, ``i1`` (tick indices, end exclusive), ``t_start``, ``t_end`` (s from
        t0), ``trajectory`` (from the service's ``start`` event; None when the log does
        not say), ``started_before`` (its start is not in the window: a rotated segment
        or a window that begins mid-run)."""
        if self.n_ticks == 0:
            return []
        c = self.ticks
        tracked = np.isfinite(c["x_d"]) & np.isfinite(c["y_d"])
        edges = np.diff(np.concatenate(([0], tracked.astype(np.int8), [0])))
        starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        t = c["t"] - self.t0
        begins = [(e["t"], e.get("reason") or None) for e in self.events
                  if e.get("kind") == "start"]
        out = []
        for i0, i1 in zip(starts, ends, strict=True):
            t0, t1 = float(t[i0]), float(t[i1 - 1])
            # the service publishes "start" in the tick before the reference appears
            name = next((n for te, n in reversed(begins) if t0 - 0.5 <= te <= t0 + 1e-3),
                        None)
            before = bool(i0 == 0 and name is None and not self.is_simulation)
            out.append({"i0": int(i0), "i1": int(i1), "t_start": t0, "t_end": t1,
                        "ticks": int(i1 - i0), "trajectory": name,
                        "started_before": before})
        return out

    def run_metrics(self, run: dict[str, Any]) -> dict[str, Any]:
        """The Table-3 metrics of one run of :meth:`runs`, time from its first tick."""
        sig = {k: v[run["i0"]:run["i1"]] for k, v in self.signals().items()}
        sig["t"] = sig["t"] - sig["t"][0]
        m = fw_metrics.compute(sig, *self.metric_params())
        m["ticks"] = run["ticks"]
        return m

    def metrics(self) -> dict[str, Any]:
        """The Table-3 metrics of the window, by tmrctl.firmware.metrics.compute, plus the
        recorded run facts (computation time, divergence) when the log has them. Over
        every tick with a reference: with several runs in the window this is the whole;
        :meth:`runs` and :meth:`run_metrics` give each run."""
        if self.n_ticks == 0:
            return {}
        sig = self.signals()
        tracked = np.isfinite(sig["x_d"]) & np.isfinite(sig["y_d"])
        if not tracked.any():
            self._note("no reference in the window (no trajectory ran): no metrics")
            return {}
        runs = self.runs()
        if runs and runs[0]["started_before"]:
            self._note(f"the run at the start of this window began before it (a rotated "
                       f"segment, or --from inside a run): its time counts from the first "
                       f"tick here, t={runs[0]['t_start']:.3f} s, and its metrics cover only "
                       f"this part")
        if not tracked.all():  # a robot log: idle ticks before / after a trajectory
            first = float(sig["t"][tracked][0])
            sig = {k: v[tracked] for k, v in sig.items()}
            sig["t"] = sig["t"] - first
            if len(runs) > 1:
                self._note(f"{len(runs)} runs in this log: the first table is over all "
                           f"{int(tracked.sum())} ticks with a reference (the whole), the "
                           f"runs table has each run")
            elif not runs[0]["started_before"]:
                self._note(f"metrics over the {int(tracked.sum())} ticks with a reference "
                           f"(a trajectory running), time counted from its start at "
                           f"t={first:.3f} s")
        m = fw_metrics.compute(sig, *self.metric_params())
        rec = self.metadata.get("metrics", {})
        whole = self.window == (None, None) and not self.truncated
        for key in ("wall_s", "diverged"):
            if key in rec and whole:
                m[key] = rec[key]
        m["pose_source"] = self.pose_source
        m["ticks"] = len(sig["t"])
        return m

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    # ------------------------------------------------------------- summary

    def tick_health(self) -> dict[str, Any]:
        """Tick period and missing ticks (time gaps)."""
        t = self.ticks["t"]
        out: dict[str, Any] = {"count": int(len(t))}
        if len(t) < 2:
            return out
        dt = np.diff(t)
        period = float(np.median(dt))
        out["period_s"] = period
        out["rate_hz"] = 1.0 / period if period > 0 else None
        if period > 0:
            late = dt > 1.5 * period
            out["time_gaps"] = int(late.sum())
            out["missing_ticks"] = int(np.round(dt[late] / period).sum() - late.sum())
            out["max_gap_s"] = float(dt.max())
        # (tick seq counts every telemetry record, ticks or not: records lost in transit
        # are the recorder's "gaps" in /recorder, not jumps of this seq)
        return out

    def supervisor_changes(self, limit: int = 200) -> list[dict[str, Any]]:
        """Changes of the tick's supervisor state code, with their times (s from t0)."""
        code = self.ticks["supervisor"]
        if len(code) == 0:
            return []
        idx = np.nonzero(np.diff(code) != 0)[0] + 1
        t = self.ticks["t"] - self.t0
        out = [{"t": float(t[0]), "from": None, "to": _int(code[0])}]
        out += [{"t": float(t[i]), "from": _int(code[i - 1]), "to": _int(code[i])}
                for i in idx[:limit]]
        return out

    def timing_summary(self) -> dict[str, Any] | None:
        """Loop lateness over the /timing snapshots, or None if the log has none."""
        tm = self.timing
        if not tm or len(tm.get("t", ())) == 0:
            return None
        out: dict[str, Any] = {"snapshots": int(len(tm["t"]))}
        for key in ("late_p50_us", "late_p99_us", "late_max_us", "cost_total_p99_us",
                    "cost_own_p50_us", "cost_wire_us"):  # own/wire: schema 2 logs only
            v = tm[key][np.isfinite(tm[key])]
            if len(v):
                out[key] = {"median": float(np.median(v)), "max": float(v.max())}
        ov, ti = tm["overruns"], tm["ticks"]
        if len(ov) and np.isfinite(ov[-1]):
            out["overruns"] = int(ov[-1])
            out["ticks"] = int(ti[-1]) if np.isfinite(ti[-1]) else None
        return out

    def summary(self) -> dict[str, Any]:
        """Everything the replay summary prints, JSON-able."""
        st = self.scan
        duration = ((st.last_ns - st.first_ns) / 1e9 if st.first_ns is not None
                    and st.last_ns is not None else 0.0)
        topics = {}
        for topic in sorted(st.counts):
            n = st.counts[topic]
            topics[topic] = {"schema": st.schemas.get(topic, ""), "count": n,
                             "rate_hz": (n - 1) / duration if duration > 0 and n > 1
                             else None}
        faults = [e for e in self.events if e.get("level", 0) >= 4]
        return {
            "file": str(self.path),
            "segments": [str(p) for p in self.paths],
            "bytes": sum(p.stat().st_size for p in self.paths if p.exists()),
            "schema_version": self.schema_version,
            "truncated": list(self.truncated),
            "window": {"from": self.window[0], "to": self.window[1]},
            "log_start_s": self.t0,
            "first_s": None if st.first_ns is None else st.first_ns / 1e9 - self.t0,
            "last_s": None if st.last_ns is None else st.last_ns / 1e9 - self.t0,
            "duration_s": duration,
            "topics": topics,
            "config": {s: self.section(s) for s in ("robot", "controller", "observer",
                                                    "estimator", "sensors", "sim",
                                                    "trajectory") if self.section(s)},
            "run": self.metadata.get("run", {}),
            "recorded_metrics": self.metadata.get("metrics", {}),
            "other_metadata": {k: v for k, v in self.metadata.items()
                               if not k.startswith("config.") and k not in
                               ("run", "metrics", *fw_config.SCHEMA)},
            "ticks": self.tick_health(),
            "pose_source": self.pose_source,
            "supervisor_changes": self.supervisor_changes(),
            "simulated": self.is_simulation,
            "events_total": self.events_total,
            "events": [e for e in self.events if e.get("kind") != "gnss_corrections"][:200],
            "corrections": correction_timeline(self.events),
            "faults": faults[:200],
            "timing": self.timing_summary(),
            "recorder": self.recorder,
            "notes": list(self.notes),
        }


def correction_timeline(events: list[dict[str, Any]]) -> dict[str, Any]:
    """The GNSS story of a log: receiver check and NTRIP state changes (events of kind
    gnss_config / corrections), and the correction age from the periodic
    gnss_corrections events ("age A s; ..." every status period)."""
    changes = [e for e in events if e.get("kind") in ("gnss_config", "corrections")][:200]
    ages = []
    for e in events:
        if e.get("kind") == "gnss_corrections":
            head = str(e.get("reason", "")).split(";", 1)[0]
            try:
                ages.append(float(head.removeprefix("age ").removesuffix(" s")))
            except ValueError:
                continue
    finite = [a for a in ages if math.isfinite(a)]
    return {"changes": changes, "samples": len(ages),
            "age_max_s": max(finite) if finite else None,
            "last": next((e["reason"] for e in reversed(events)
                          if e.get("kind") == "gnss_corrections"), None)}


def _int(v: float) -> int | None:
    return int(v) if math.isfinite(v) else None


def decode_metadata(raw: dict[str, dict[str, str]]) -> dict[str, dict[str, Any]]:
    """Metadata values are JSON-encoded strings (tmrctl writers) or plain strings: decode
    those that parse as JSON, keep the others as they are."""
    out: dict[str, dict[str, Any]] = {}
    for name, rec in raw.items():
        d: dict[str, Any] = {}
        for k, v in rec.items():
            try:
                d[k] = json.loads(v)
            except (ValueError, RecursionError):
                d[k] = v
        out[name] = d
    return out


def schema_version(meta: dict[str, dict[str, str]], path: Path) -> int | None:
    """The log's schema version, or None if it records none. Raises LogError for a
    version this tmrctl does not read (naming it)."""
    rec = meta.get(LOG_METADATA)
    if rec is None or "schema_version" not in rec:
        return None
    text = rec["schema_version"]
    try:
        v = int(text)
    except ValueError:
        raise LogError(f"{path}: schema_version {text!r} in its {LOG_METADATA} metadata "
                       "is not a number") from None
    if v not in SUPPORTED_SCHEMA_VERSIONS:
        readable = ", ".join(map(str, SUPPORTED_SCHEMA_VERSIONS))
        if v > max(SUPPORTED_SCHEMA_VERSIONS):
            hint = "it was written by a newer tmrctl: upgrade tmrctl to replay it"
        else:
            hint = "it was written by an older tmrctl: replay it with that release"
        raise LogError(f"{path}: log schema version {v} is not supported (this tmrctl "
                       f"reads schema version {readable}); {hint}")
    return v


def resolve(path: str | os.PathLike) -> list[Path]:
    """The files of a log: the file itself plus its rotated segments. Raises LogError."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not an MCAP log")
    if not p.is_file():  # a FIFO or a device would block the read or never end
        raise LogError(f"{p}: not a regular file, not an MCAP log")
    return segment_paths(p)


def load(
    path: str | os.PathLike,
    start: float | None = None,
    end: float | None = None,
    extra_topics: Iterable[str] | None = (),
    on_message: Callable[[str, str, int, Any], None] | None = None,
    on_start: Callable[[int], None] | None = None,
) -> LogRun:
    """Stream a log once and keep the window ``start <= t < end`` (s from the log's first
    message). ``on_message`` also receives every message of ``extra_topics`` (None: of
    every topic) for the CSV export; ``on_start`` first gets the log time (ns) of the
    log's first message. Raises LogError (not MCAP, not a tmrctl log,
    unsupported version)."""
    paths = resolve(path)
    try:
        head_meta, first_ns = logscan.head(paths[0])
        if on_start is not None:
            on_start(first_ns or 0)
    except logscan.NotMcapError as e:
        raise LogError(str(e)) from None
    except OSError as e:
        raise LogError(f"{paths[0]}: cannot read: {e.strerror or e}") from None
    version = schema_version(head_meta, paths[0])
    if start is not None and end is not None and end <= start:
        raise LogError(f"empty window: --to {end:g} is not after --from {start:g}")
    t0_ns = first_ns or 0
    start_ns = None if start is None else t0_ns + round(start * 1e9)
    end_ns = None if end is None else t0_ns + round(end * 1e9)
    extra = None if extra_topics is None else set(extra_topics)
    own = {TICK_TOPIC, "/events", "/timing", "/recorder"}
    wanted = None if extra is None else own | extra
    st = logscan.ScanStats()
    ticks = _TickColumns()
    events: list[dict[str, Any]] = []
    n_events = 0
    timing: dict[str, list[float]] = {k: [] for k in ("t", "ticks", "overruns", "late_p50_us",
                                                     "late_p99_us", "late_max_us",
                                                     "cost_total_p99_us", "cost_own_p50_us",
                                                     "cost_wire_us")}
    recorder = None
    try:
        for topic, schema, t_ns, msg in logscan.scan(paths, wanted, start_ns, end_ns, st):
            if on_message is not None and (extra is None or topic in extra):
                on_message(topic, schema, t_ns, msg)
            if not isinstance(msg, dict):
                continue
            if topic == TICK_TOPIC:
                if schema == TICK_SCHEMA:
                    ticks.add(msg)
            elif topic == "/events" and schema == "tmrctl.Event":
                n_events += 1
                if len(events) < MAX_EVENTS:
                    events.append({"t": t_ns / 1e9 - t0_ns / 1e9, **{
                        k: msg.get(k) for k in ("level", "kind", "from", "to", "reason")}})
            elif topic == "/timing" and schema == "tmrctl.Timing":
                for k, col in timing.items():
                    v = msg.get(k)
                    col.append(float(v) if isinstance(v, int | float) else math.nan)
            elif topic == "/recorder" and schema == "tmrctl.RecorderStats":
                recorder = msg
    except logscan.NotMcapError as e:
        raise LogError(str(e)) from None
    except OSError as e:
        raise LogError(f"{path}: cannot read: {e.strerror or e}") from None
    meta = decode_metadata(st.metadata or head_meta)
    notes: list[str] = []
    is_tmrctl = LOG_METADATA in st.metadata or any(
        s.startswith("tmrctl.") for s in st.schemas.values())
    if not is_tmrctl and not st.schemas and not st.metadata and st.truncated:
        # empty, header only, or damaged from the start: nothing at all to summarise
        why = "; ".join(line.split(": ", 1)[-1].split(";")[0] for line in st.truncated[:2])
        raise LogError(f"{paths[0]}: no messages could be read ({why})")
    if st.schemas.get(TICK_TOPIC) != TICK_SCHEMA:
        if not is_tmrctl and (st.schemas or not st.truncated):
            found = ", ".join(f"{t} ({s or 'no schema'})" for t, s in
                              sorted(st.schemas.items())[:8]) or "no topics"
            raise LogError(f"{paths[0]}: not a tmrctl log: it has {found}; the tmrctl tools "
                           f"need {TICK_TOPIC} messages of schema {TICK_SCHEMA}")
        notes.append(f"no {TICK_TOPIC} ({TICK_SCHEMA}) messages: no metrics or figures")
    if version is None and is_tmrctl:
        notes.append(f"no schema version recorded ({LOG_METADATA} metadata missing): "
                     f"read as version {schemas.SCHEMA_VERSION}")
    if st.bad_json:
        notes.append(f"{st.bad_json} messages were not valid JSON and were skipped")
    if n_events > len(events):
        notes.append(f"{n_events} events; the first {len(events)} are kept")
    cols = ticks.finish()
    if len(cols["t"]) == 0:
        notes.append("no ticks in the window")
    run = LogRun(
        path=Path(path), paths=paths, metadata=meta, schema_version=version, scan=st,
        t0=t0_ns / 1e9, window=(start, end), ticks=cols, events=events,
        events_total=n_events,
        timing={k: np.asarray(v, dtype=float) for k, v in timing.items()} if timing["t"]
        else {},
        recorder=recorder, notes=notes)
    if not run.has_true_pose and len(cols["t"]):
        notes.append("no true pose in this log (robot log): tracking metrics use the "
                     "controller's pose estimate")
    if len(cols["t"]) and not np.isfinite(cols["s_l"]).any():
        notes.append("no true slip in this log: the slip estimate error is not computed")
    return run


class _TickColumns:
    """Accumulates tick messages into numpy blocks (bounded temporary memory)."""

    def __init__(self) -> None:
        self.rows: list[list[Any]] = []
        self.blocks: list[np.ndarray] = []

    def add(self, msg: dict[str, Any]) -> None:
        get = msg.get
        self.rows.append([get(k) for k in TICK_COLUMNS])
        if len(self.rows) >= _BLOCK:
            self._flush()

    def _flush(self) -> None:
        if not self.rows:
            return
        try:
            block = np.array(self.rows, dtype=float)  # None (JSON null) becomes NaN
        except (TypeError, ValueError):  # a field of the wrong type: NaN that row's value
            block = np.array([[_num(v) for v in r] for r in self.rows], dtype=float)
        self.blocks.append(block)
        self.rows = []

    def finish(self) -> dict[str, np.ndarray]:
        self._flush()
        blocks, self.blocks = self.blocks, []
        if not blocks:
            return {k: np.empty(0) for k in TICK_COLUMNS}
        # column by column: peak memory is the blocks plus one copy, not two
        return {k: np.concatenate([b[:, i] for b in blocks]) for i, k in enumerate(TICK_COLUMNS)}


def _num(v: Any) -> float:
    if isinstance(v, int | float) and not isinstance(v, bool):
        return float(v)
    return math.nan
