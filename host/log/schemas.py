"""Every message schema tmrctl writes to its logs, named and versioned, in one place.

All messages are JSON (MCAP message encoding "json") described by JSON Schema (MCAP schema
encoding "jsonschema"). Our own messages are named ``tmrctl.<Name>``; for what Foxglove
can draw we use its well-known schemas (``foxglove.PoseInFrame`` ...) with exactly the
field names Foxglove expects; their timestamps are ``{"sec", "nsec"}`` objects.

Versioning: ``SCHEMA_VERSION`` is written to every log's metadata. Adding an optional
field keeps the version; renaming, removing or changing the meaning or unit of a field,
or adding a required one, bumps the version of that schema (``VERSIONS``) and
``SCHEMA_VERSION``. A reader checks ``SCHEMA_VERSION`` from the log's metadata.

The builders at the end (``pose_in_frame`` ...) make Foxglove messages from plain numbers,
so that the recorder, the simulator and the replay tool write the same thing.
"""

from __future__ import annotations

import json
import math
from typing import Any

SCHEMA_VERSION = 2  # 2: tmrctl.Timing v2 (the wire/own split of the tick cost)
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"], "description": "null when not finite"}
_INT = {"type": "integer"}
_STR = {"type": "string"}

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_VECTOR3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM},
}
_QUATERNION = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
}
_POSE = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
}
_LEVEL = {
    "title": "foxglove.LogLevel",
    "oneOf": [
        {"title": n, "const": i}
        for i, n in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
    ],
}


def _obj(title: str, desc: str, props: dict, required: list[str] | None = None) -> dict:
    schema: dict[str, Any] = {
        "title": title,
        "description": desc,
        "type": "object",
        "properties": props,
    }
    if required is not None:
        schema["required"] = required
    return schema


_TICK_REQUIRED_FLOATS = (
    "x", "y", "phi", "x_d", "y_d", "phi_d", "v_d", "w_d", "e_x", "e_y", "e_phi",
    "w_l", "w_r", "w_l_ref", "w_r_ref", "T_l", "T_r", "s_l_hat", "s_r_hat",
)  # fmt: skip
_TICK_SIM_ONLY = ("s_l", "s_r", "x_true", "y_true", "phi_true")

TICK = _obj(
    "tmrctl.Tick",
    "One control tick. SI units, radians, world frame ENU (REP-103). Units: x,y m; "
    "phi rad; v_d m/s; w_d rad/s; w_* sprocket speeds rad/s; T_* N m; s_* slip ratios.",
    {
        "t": {"type": "number", "description": "loop time, s"},
        "seq": {"type": "integer", "description": "telemetry sequence number"},
        **{name: _NUM_OR_NULL for name in _TICK_REQUIRED_FLOATS},
        **{name: {"type": "number", "description": "simulator only"} for name in _TICK_SIM_ONLY},
        "supervisor": {"type": "integer", "description": "supervisor state code"},
        "flags": {"type": "integer", "description": "loop flag bits"},
    },
    ["t", *_TICK_REQUIRED_FLOATS, "supervisor", "flags"],
)

_TIMING_FLOATS = (
    "period_s", "late_p50_us", "late_p99_us", "late_max_us", "cost_read_us",
    "cost_update_us", "cost_write_us", "cost_wire_us", "cost_own_p50_us", "cost_own_p99_us",
    "cost_total_p50_us", "cost_total_p99_us",
)  # fmt: skip
TIMING = _obj(
    "tmrctl.Timing",
    "Loop timing since start, us: wake-up lateness; medians of the read, update and write "
    "stages and of the wait on the PLC link (wire); the tick's own work (stages - wire) "
    "and its total (stages), p50 and p99.",
    {
        "t": _NUM,
        "ticks": _INT,
        "overruns": _INT,
        **{name: _NUM_OR_NULL for name in _TIMING_FLOATS},
    },
    ["t", "ticks", "overruns", *_TIMING_FLOATS],
)

EVENT = _obj(
    "tmrctl.Event",
    "Something the loop or the supervisor reports: a state change or a fault.",
    {
        "t": _NUM,
        "level": {"type": "integer", "description": "foxglove.LogLevel number"},
        "kind": _STR,
        "from": {"type": "string", "description": "state before (may be empty)"},
        "to": {"type": "string", "description": "state after (may be empty)"},
        "reason": _STR,
    },
    ["t", "level", "kind", "from", "to", "reason"],
)

_DIRECTION = {"type": "string", "enum": ["rx", "tx"], "description": "rx: from the device"}
RAW_PLC = _obj(
    "tmrctl.RawPlc",
    "A data block exchanged with the PLC.",
    {
        "t": _NUM,
        "direction": _DIRECTION,
        "address": {"type": "integer", "description": "channel-specific (DB / offset)"},
        "data": {"type": "string", "description": "the bytes, hex"},
        "truncated": {"type": "boolean"},
    },
    ["t", "direction", "data"],
)
RAW_CAN = _obj(
    "tmrctl.RawCan",
    "One CAN frame.",
    {
        "t": _NUM,
        "direction": _DIRECTION,
        "id": {"type": "integer", "description": "arbitration id"},
        "data": {"type": "string", "description": "payload, hex"},
    },
    ["t", "id", "data"],
)
RAW_NMEA = _obj(
    "tmrctl.RawNmea",
    "One NMEA sentence as received from the GNSS receiver.",
    {"t": _NUM, "direction": _DIRECTION, "sentence": _STR},
    ["t", "sentence"],
)
RECORDER_STATS = _obj(
    "tmrctl.RecorderStats",
    "The recorder's accounting: received + sender_dropped + gaps + skipped_before_start "
    "= records published (up to the last record received).",
    {
        "t": _NUM,
        "received": _INT,
        "gaps": {"type": "integer", "description": "records lost in transit"},
        "sender_dropped": {"type": "integer", "description": "dropped by the publisher"},
        "bad": {"type": "integer", "description": "undecodable or unwritable records"},
        "restarts": {"type": "integer", "description": "publisher restarts seen"},
        "skipped_before_start": {"type": "integer", "description": "seq of the first record"},
        "datagrams": _INT,
        "by_type": {"type": "object", "additionalProperties": _INT},
    },
    ["t", "received", "gaps", "sender_dropped", "bad"],
)

POSE_IN_FRAME = _obj(
    "foxglove.PoseInFrame",
    "A timestamped pose for an object or reference frame in 3D space",
    {"timestamp": _TIME, "frame_id": _STR, "pose": _POSE},
)
FRAME_TRANSFORM = _obj(
    "foxglove.FrameTransform",
    "A transform between two reference frames in 3D space",
    {
        "timestamp": _TIME,
        "parent_frame_id": _STR,
        "child_frame_id": _STR,
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
)
LOCATION_FIX = _obj(
    "foxglove.LocationFix",
    "A navigation satellite fix for any Global Navigation Satellite System",
    {
        "timestamp": _TIME,
        "frame_id": _STR,
        "latitude": {"type": "number", "description": "degrees"},
        "longitude": {"type": "number", "description": "degrees"},
        "altitude": {"type": "number", "description": "m"},
        "position_covariance": {
            "type": "array",
            "items": _NUM,
            "minItems": 9,
            "maxItems": 9,
            "description": "m^2, ENU, row-major",
        },
        "position_covariance_type": {
            "title": "foxglove.PositionCovarianceType",
            "oneOf": [
                {"title": n, "const": i}
                for i, n in enumerate(("UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN", "KNOWN"))
            ],
        },
    },
)
LOG = _obj(
    "foxglove.Log",
    "A log message",
    {
        "timestamp": _TIME,
        "level": _LEVEL,
        "message": _STR,
        "name": _STR,
        "file": _STR,
        "line": {"type": "integer", "minimum": 0},
    },
)

_NUM_NULL_ANY = {"type": ["number", "null"]}
STEP_INPUT = _obj(
    "tmrctl.StepInput",
    "Everything one firmware control step (tmrctl.firmware.control.step.ControlStack.step) read, "
    "so that a run can be recomputed exactly: time and dt (s), sprocket angles (rad), gyro "
    "(rad/s or null), the card-clock step of the angles' sample (theta_dt s: 0 none new "
    "this tick, null unknown), the GNSS fix delivered this tick (fix true: fix_t s, ENU m, "
    "m/s, heading rad or null, fix_std its own 1-sigma horizontal error m or null), and in "
    "ideal-sensing simulation the true state used instead.",
    {**{name: ({"type": "boolean"} if name in ("fix", "ideal") else _NUM_NULL_ANY)
     for name in ("t", "dt", "theta_l", "theta_r", "gyro", "fix", "fix_t", "fix_e", "fix_n",
                  "fix_ve", "fix_vn", "fix_heading", "ideal", "x", "y", "phi", "w_l", "w_r",
                  "v_x", "w", "theta_dt", "fix_std")},
     # written by the robot service only: what it did with its controller this tick
     "running": {"type": "boolean"}, "start": {"type": "boolean"},
     "heading0": _NUM_NULL_ANY, "T_ctl_l": _NUM_NULL_ANY, "T_ctl_r": _NUM_NULL_ANY},
    ["t", "dt", "theta_l", "theta_r", "fix", "ideal"],
)

SCHEMAS: dict[str, dict] = {
    s["title"]: s
    for s in (
        TICK, TIMING, EVENT, RAW_PLC, RAW_CAN, RAW_NMEA, RECORDER_STATS, STEP_INPUT,
        POSE_IN_FRAME, FRAME_TRANSFORM, LOCATION_FIX, LOG,
    )
}  # fmt: skip
"""Schema name -> JSON schema. The name is what the MCAP schema record carries."""

VERSIONS: dict[str, int] = {name: 1 for name in SCHEMAS} | {"tmrctl.Timing": 2}
"""Schema name -> version of that schema (Foxglove's are theirs, pinned at 1 here)."""


def schema_bytes(name: str) -> bytes:
    """The JSON schema of ``name`` as stored in an MCAP schema record. Raises ValueError."""
    try:
        schema = SCHEMAS[name]
    except KeyError:
        raise ValueError(f"unknown schema {name!r}; known: {', '.join(sorted(SCHEMAS))}") from None
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()


# ------------------------------------------------------------------ validation


def validate(name: str, msg: Any) -> list[str]:
    """Problems of ``msg`` against schema ``name`` (empty list: valid).

    Covers the subset of JSON Schema used here: type, properties, required, enum, const,
    oneOf, items, minItems, maxItems, minimum, maximum, additionalProperties.
    """
    if name not in SCHEMAS:
        raise ValueError(f"unknown schema {name!r}")
    problems: list[str] = []
    _check(SCHEMAS[name], msg, name, problems)
    return problems


_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def _check(schema: dict, value: Any, where: str, problems: list[str]) -> None:
    if "oneOf" in schema:
        if sum(not _sub(s, value) for s in schema["oneOf"]) != 1:
            problems.append(f"{where}: {value!r} matches none or several of oneOf")
        return
    if "const" in schema and value != schema["const"]:
        problems.append(f"{where}: {value!r} != {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        problems.append(f"{where}: {value!r} not in {schema['enum']}")
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_TYPES[t](value) for t in types):
            problems.append(f"{where}: {value!r} is not {'/'.join(types)}")
            return
    if isinstance(value, int | float) and not isinstance(value, bool):
        if not math.isfinite(value):
            problems.append(f"{where}: {value!r} is not finite (not valid JSON)")
        if "minimum" in schema and value < schema["minimum"]:
            problems.append(f"{where}: {value} < {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            problems.append(f"{where}: {value} > {schema['maximum']}")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", ()):
            if key not in value:
                problems.append(f"{where}: missing {key!r}")
        extra = schema.get("additionalProperties")
        for key, item in value.items():
            if key in props:
                _check(props[key], item, f"{where}.{key}", problems)
            elif isinstance(extra, dict):
                _check(extra, item, f"{where}.{key}", problems)
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            problems.append(f"{where}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            problems.append(f"{where}: more than {schema['maxItems']} items")
        if "items" in schema:
            for i, item in enumerate(value):
                _check(schema["items"], item, f"{where}[{i}]", problems)


def _sub(schema: dict, value: Any) -> list[str]:
    problems: list[str] = []
    _check(schema, value, "", problems)
    return problems


# ------------------------------------------------------------------ builders


def foxglove_time(t: float) -> dict[str, int]:
    """Float seconds -> Foxglove time ``{"sec", "nsec"}``. Raises ValueError if t < 0."""
    if not t >= 0.0 or math.isinf(t):
        raise ValueError(f"time {t!r} s is not a finite non-negative number")
    sec, nsec = divmod(round(t * 1e9), 1_000_000_000)
    return {"sec": int(sec), "nsec": int(nsec)}


def yaw_quaternion(phi: float) -> dict[str, float]:
    """Rotation by ``phi`` rad about z (REP-103) as a foxglove.Quaternion."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * phi), "w": math.cos(0.5 * phi)}


def pose_in_frame(
    t: float, x: float, y: float, phi: float, frame_id: str = "world", z: float = 0.0
) -> dict:
    """A foxglove.PoseInFrame of a planar pose (x, y in m, heading phi in rad)."""
    return {
        "timestamp": foxglove_time(t),
        "frame_id": frame_id,
        "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quaternion(phi)},
    }


def frame_transform(
    t: float, parent: str, child: str, x: float, y: float, phi: float, z: float = 0.0
) -> dict:
    """A foxglove.FrameTransform placing ``child`` at a planar pose in ``parent``."""
    return {
        "timestamp": foxglove_time(t),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": x, "y": y, "z": z},
        "rotation": yaw_quaternion(phi),
    }


def location_fix(
    t: float,
    latitude: float,
    longitude: float,
    altitude: float,
    covariance_enu: tuple[float, float, float] | None = None,
    frame_id: str = "gnss",
) -> dict:
    """A foxglove.LocationFix (degrees, m); ``covariance_enu`` is the diagonal in m^2."""
    cov = [0.0] * 9
    kind = 0
    if covariance_enu is not None:
        cov[0], cov[4], cov[8] = (float(c) for c in covariance_enu)
        kind = 2
    return {
        "timestamp": foxglove_time(t),
        "frame_id": frame_id,
        "latitude": latitude,
        "longitude": longitude,
        "altitude": altitude,
        "position_covariance": cov,
        "position_covariance_type": kind,
    }


def log_message(t: float, level: int, message: str, name: str = "tmrctl") -> dict:
    """A foxglove.Log; ``level`` is a foxglove.LogLevel number (1 DEBUG .. 5 FATAL)."""
    level = level if 0 <= level <= 5 else 0
    return {
        "timestamp": foxglove_time(t),
        "level": level,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }


def finite_or_none(value: float) -> float | None:
    """``value`` if finite, else None (JSON has no NaN or infinity)."""
    return value if math.isfinite(value) else None
