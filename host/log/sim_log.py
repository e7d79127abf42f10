"""Write a simulator run to MCAP: every tick as tmrctl.Tick, poses for Foxglove."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware import config
from tmrctl.firmware.config import Config
from tmrctl.host.log import schemas
from tmrctl.host.log.mcap_log import McapLog

POSE_EVERY_S = 0.02  # poses for the 3D panel at 50 Hz


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def write(path: Path, sig: dict[str, np.ndarray], cfg: Config, info: dict[str, Any],
          metrics: dict[str, Any]) -> Path:
    """Write one run; returns the path written."""
    meta = {f"config.{sec}": {k: json.dumps(v) for k, v in body.items()}
            for sec, body in config.as_dict(cfg).items()}
    inputs = info.get("inputs")
    meta["run"] = {k: json.dumps(v) for k, v in info.items() if k != "inputs"}
    meta["metrics"] = {k: json.dumps(v) for k, v in metrics.items()}
    t = sig["t"]
    n = len(t)
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    pose_every = max(1, int(round(POSE_EVERY_S / dt)))
    cols = {k: sig[k].tolist() for k in sig}
    cols.setdefault("speed_limited", [0.0] * n)
    est = {"x": "x_hat", "y": "y_hat", "phi": "phi_hat"}
    tick_fields = ("x_d", "y_d", "phi_d", "v_d", "w_d", "e_x", "e_y", "e_phi", "w_l", "w_r",
                   "w_l_ref", "w_r_ref", "T_l", "T_r", "s_l_hat", "s_r_hat", "s_l", "s_r")
    with McapLog(path, metadata=meta) as log:
        for i in range(n):
            ti = cols["t"][i]
            msg: dict[str, Any] = {"t": ti, "seq": i, "supervisor": 0,
                                   "flags": int(cols["sat"][i])
                                   | (8 if cols["speed_limited"][i] > 0.5 else 0)}
            for k, src in est.items():
                msg[k] = _num(cols[src][i])
            for k in tick_fields:
                msg[k] = _num(cols[k][i])
            msg["x_true"], msg["y_true"], msg["phi_true"] = (
                cols["x"][i], cols["y"][i], cols["phi"][i])
            log.write("/tick", "tmrctl.Tick", ti, msg)
            if inputs is not None:
                log.write("/input", "tmrctl.StepInput", ti, inputs[i])
            if i % pose_every == 0:
                log.write("/pose", "foxglove.PoseInFrame", ti, schemas.pose_in_frame(
                    ti, cols["x_hat"][i], cols["y_hat"][i], cols["phi_hat"][i]))
                log.write("/true_pose", "foxglove.PoseInFrame", ti, schemas.pose_in_frame(
                    ti, cols["x"][i], cols["y"][i], cols["phi"][i]))
                log.write("/reference_pose", "foxglove.PoseInFrame", ti,
                          schemas.pose_in_frame(ti, cols["x_d"][i], cols["y_d"][i],
                                                cols["phi_d"][i]))
                log.write("/tf", "foxglove.FrameTransform", ti, schemas.frame_transform(
                    ti, "world", "base_link", cols["x"][i], cols["y"][i], cols["phi"][i]))
    return path
