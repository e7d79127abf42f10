"""Write a simulator run to MCAP: every tick as tmrctl.Tick (and, when recorded, its
tmrctl.StepInput), poses for Foxglove.

The messages are built from whole columns (the run's arrays) and encoded with
``mcap_log.encode_json``; a non-finite number is written as null, as JSON has none.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from itertools import repeat
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware import config, signals
from tmrctl.firmware.config import Config
from tmrctl.host.log import schemas
from tmrctl.host.log.mcap_log import McapLog, encode_json

POSE_EVERY_S = 0.02  # poses for the 3D panel at 50 Hz
TICK_FIELDS = (*signals.ESTIMATE, "x_d", "y_d", "phi_d", "v_d", "w_d", "e_x", "e_y",
               "e_phi", *signals.SPROCKET, "w_l_ref", "w_r_ref", "T_l", "T_r",
               *signals.SLIP_ESTIMATE, *signals.SLIP_TRUE, *signals.TRUTH)
"""The signals a tmrctl.Tick carries, under the simulator's own names (the one vocabulary
of tmrctl.firmware.signals: x, y, phi the estimate, *_true the truth)."""


def _tick_messages(sig: dict[str, np.ndarray]) -> list[bytes]:
    """One encoded tmrctl.Tick per tick: the signals of TICK_FIELDS, the saturation and
    speed-limit flags."""
    n = len(sig["t"])
    sat = np.asarray(sig["sat"], dtype=float).astype(np.int64)
    lim = sig.get("speed_limited")
    flags = sat | (np.where(np.asarray(lim) > 0.5, 8, 0) if lim is not None else 0)
    keys = ("t", "seq", "supervisor", "flags", *TICK_FIELDS)
    cols = [sig["t"].tolist(), range(n), repeat(0, n), flags.tolist(),
            *(sig[k].tolist() for k in TICK_FIELDS)]
    return [encode_json(dict(zip(keys, row))) for row in zip(*cols)]  # noqa: B905


def _input_messages(inputs: dict[str, list[Any]]) -> list[bytes]:
    """One encoded tmrctl.StepInput per tick, from the columns of sim.input_columns."""
    names = list(inputs)
    return [encode_json(dict(zip(names, row))) for row in zip(*inputs.values())]  # noqa: B905


def write(path: Path, sig: dict[str, np.ndarray], cfg: Config, info: dict[str, Any],
          metrics: dict[str, Any]) -> Path:
    """Write one run; returns the path written. ``info["inputs"]``, if there, holds every
    tick's step input as columns (tmrctl.hil.sim.input_columns)."""
    meta = {f"config.{sec}": {k: json.dumps(v) for k, v in body.items()}
            for sec, body in config.as_dict(cfg).items()}
    inputs = info.get("inputs")
    meta["run"] = {k: json.dumps(v) for k, v in info.items() if k != "inputs"}
    meta["metrics"] = {k: json.dumps(v) for k, v in metrics.items()}
    t = sig["t"]
    n = len(t)
    if inputs is not None and any(len(c) != n for c in inputs.values()):
        raise ValueError(f"inputs: {min(map(len, inputs.values()))} ticks for {n} signals")
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    pose_every = max(1, int(round(POSE_EVERY_S / dt)))
    ticks = _tick_messages(sig)
    steps = _input_messages(inputs) if inputs is not None else None
    tl = t.tolist()
    poses = {}  # tick index -> the four Foxglove messages of that tick
    for i in range(0, n, pose_every):
        ti = tl[i]
        poses[i] = (
            encode_json(schemas.pose_in_frame(ti, sig["x"][i], sig["y"][i], sig["phi"][i])),
            encode_json(schemas.pose_in_frame(ti, sig["x_true"][i], sig["y_true"][i],
                                              sig["phi_true"][i])),
            encode_json(schemas.pose_in_frame(ti, sig["x_d"][i], sig["y_d"][i],
                                              sig["phi_d"][i])),
            encode_json(schemas.frame_transform(ti, "world", "base_link", sig["x_true"][i],
                                                sig["y_true"][i], sig["phi_true"][i])))
    def records() -> Iterator[tuple[str, str, float, bytes]]:
        for i in range(n):
            ti = tl[i]
            yield "/tick", "tmrctl.Tick", ti, ticks[i]
            if steps is not None:
                yield "/input", "tmrctl.StepInput", ti, steps[i]
            p = poses.get(i)
            if p is not None:
                yield "/pose", "foxglove.PoseInFrame", ti, p[0]
                yield "/true_pose", "foxglove.PoseInFrame", ti, p[1]
                yield "/reference_pose", "foxglove.PoseInFrame", ti, p[2]
                yield "/tf", "foxglove.FrameTransform", ti, p[3]

    with McapLog(path, metadata=meta) as log:
        log.write_many(records())
    return path
