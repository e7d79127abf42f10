"""Export chosen topics of a log as CSV files, one per topic, streamed (``--csv``).

Columns: ``log_time_s`` (s from the log's first message), then the message fields with
nested objects flattened by dots (``pose.position.x``) and arrays by index
(``position_covariance.0``). For a schema tmrctl knows (``tmrctl.host.log.schemas``) the
columns come from the schema, so optional fields get a column too; otherwise from the
first message. Missing values are empty cells; JSON null is empty too.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import IO, Any

from tmrctl.host.log import schemas


def flatten(msg: Any, prefix: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    """A nested JSON value as {dotted.path: scalar}."""
    out = {} if out is None else out
    items = msg.items() if isinstance(msg, dict) else enumerate(msg)
    for k, v in items:
        if isinstance(v, dict | list):
            flatten(v, f"{prefix}{k}.", out)
        else:
            out[f"{prefix}{k}"] = v
    return out


def schema_columns(schema: dict, prefix: str = "") -> list[str]:
    """The flattened field names a JSON schema describes (objects only; arrays of a fixed
    length by index)."""
    cols: list[str] = []
    for name, sub in schema.get("properties", {}).items():
        if sub.get("type") == "object" or "properties" in sub:
            cols += schema_columns(sub, f"{prefix}{name}.")
        elif sub.get("type") == "array" and sub.get("maxItems") == sub.get("minItems") \
                and sub.get("maxItems"):
            cols += [f"{prefix}{name}.{i}" for i in range(sub["maxItems"])]
        else:
            cols.append(f"{prefix}{name}")
    return cols


def file_name(topic: str) -> str:
    """``/raw/can`` -> ``raw_can.csv``."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", topic.strip("/")) or "root"
    return f"{stem}.csv"


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, dict | list):
        return json.dumps(v, separators=(",", ":"))
    return v


class CsvExport:
    """Streams messages of ``topics`` ("all" for every topic) into ``out_dir``."""

    def __init__(self, out_dir: str | Path, topics: list[str], t0_ns: int = 0) -> None:
        self.out_dir = Path(out_dir)
        self.all = topics == ["all"]
        self.topics = set() if self.all else set(topics)
        self.t0_ns = t0_ns
        self._files: dict[str, tuple[IO[str], Any, list[str]]] = {}
        self.rows: dict[str, int] = {}
        self.extra_fields: dict[str, set[str]] = {}

    def wants(self, topic: str) -> bool:
        """True if this export takes ``topic``."""
        return self.all or topic in self.topics

    def write(self, topic: str, schema: str, t_ns: int, msg: Any) -> None:
        """Append one message."""
        if not self.wants(topic):
            return
        flat = flatten(msg) if isinstance(msg, dict) else {"value": msg}
        entry = self._files.get(topic)
        if entry is None:
            known = schemas.SCHEMAS.get(schema)
            cols = schema_columns(known) if known is not None else list(flat)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            f = open(self.out_dir / file_name(topic), "w", newline="")  # noqa: SIM115
            w = csv.writer(f)
            w.writerow(["log_time_s", *cols])
            entry = self._files[topic] = (f, w, cols)
            self.rows[topic] = 0
        _, w, cols = entry
        extra = flat.keys() - set(cols)
        if extra:
            self.extra_fields.setdefault(topic, set()).update(extra)
        w.writerow([repr((t_ns - self.t0_ns) / 1e9), *(_cell(flat.get(c)) for c in cols)])
        self.rows[topic] += 1

    def close(self) -> dict[str, Path]:
        """Close every file; returns topic -> CSV path."""
        out = {}
        for topic, (f, _, _) in self._files.items():
            f.close()
            out[topic] = Path(f.name)
        self._files = {}
        return out
