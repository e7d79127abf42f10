"""Terrains: Wong/Janosi shear parameters, rolling and turning resistance.

Presets are order-of-magnitude values (docs/model.md); a custom terrain is a TOML file
with a [terrain] table of the same keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

from tmrctl.firmware.config import MAX_TOML_BYTES, parse_toml, read_bounded


class TerrainError(ValueError):
    """A terrain could not be loaded; the message names the problem."""


@dataclass(frozen=True)
class Terrain:
    """Ground parameters. mu: peak shear (traction) coefficient; K: Janosi shear
    deformation modulus (m); mu_roll: rolling resistance coefficient (eq 10); mu_t:
    lateral (turning) resistance coefficient (eq 12); slope: grade as a fraction (rise
    over run, 0.10 = 10 %), the ground rising toward world +x (east); the terrain plant
    applies gravity's component along the robot's heading to the hull (docs/model.md)."""

    name: str
    mu: float
    K: float
    mu_roll: float
    mu_t: float
    slope: float = 0.0


PRESETS: dict[str, Terrain] = {
    "asphalt": Terrain("asphalt", 0.80, 0.005, 0.03, 0.70),
    "lawn": Terrain("lawn", 0.60, 0.030, 0.07, 0.50),
    "dry_sand": Terrain("dry_sand", 0.55, 0.025, 0.12, 0.55),
    "wet_clay": Terrain("wet_clay", 0.40, 0.012, 0.09, 0.35),
    # lawn on a 10 % grade rising toward east: the bench's holding test (brakes, ARMED)
    "lawn_slope10": Terrain("lawn_slope10", 0.60, 0.030, 0.07, 0.50, slope=0.10),
    # heavy slip, as in the paper's field experiment: soft soil shears a long way before
    # it holds (K 5 cm), low peak traction and high rolling resistance
    "mud": Terrain("mud", 0.40, 0.035, 0.10, 0.40),
}

_RANGES = {"mu": (0.05, 2.0), "K": (1e-4, 0.5), "mu_roll": (0.0, 0.5), "mu_t": (0.05, 2.0),
           "slope": (-1.0, 1.0)}
_OPTIONAL = {"slope": 0.0}


def load(name_or_file: str) -> Terrain:
    """A preset by name, or a custom terrain from a TOML file."""
    if name_or_file in PRESETS:
        return PRESETS[name_or_file]
    path = Path(name_or_file)
    if not path.suffix == ".toml" and not path.exists():
        raise TerrainError(f"unknown terrain {name_or_file!r}; presets: "
                           + ", ".join(PRESETS) + ", or a .toml file")
    try:
        data = parse_toml(read_bounded(path, MAX_TOML_BYTES + 1), str(path))
    except FileNotFoundError:
        raise TerrainError(f"{path}: no such terrain file") from None
    except OSError as e:
        raise TerrainError(f"{path}: cannot read: {e.strerror or e}") from None
    except ValueError as e:  # not UTF-8, not TOML, too deep, too large
        raise TerrainError(str(e)) from None
    body = data.get("terrain", data)
    if not isinstance(body, dict):
        raise TerrainError(f"{path}: [terrain] must be a table")
    problems = []
    vals: dict[str, float] = {}
    for f in fields(Terrain):
        if f.name == "name":
            continue
        lo, hi = _RANGES[f.name]
        v = body.get(f.name, _OPTIONAL.get(f.name))
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) \
                or not lo <= v <= hi:
            problems.append(f"{path}: terrain.{f.name}: got {v!r}; allowed: a number in "
                            f"[{lo:g}, {hi:g}]")
        else:
            vals[f.name] = float(v)
    unknown = set(body) - {f.name for f in fields(Terrain)}
    if unknown:
        problems.append(f"{path}: unknown terrain keys: {', '.join(sorted(unknown))}")
    if problems:
        raise TerrainError("\n".join(problems))
    return Terrain(name=str(body.get("name", path.stem)), **vals)
