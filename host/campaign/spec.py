"""Campaign specs: a base config, distributions over any config key, controller variants and
a campaign seed; and the reproducible draw of each run.

A run's draw and noise seed come from the campaign seed and the run's index alone
(``numpy.random.SeedSequence(seed, spawn_key=(run,))``), so run K gives the same result
wherever and whenever it runs, on a laptop or on any worker of a cluster.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tmrctl.firmware import config

MAX_RUNS = 10_000_000
MAX_SPEC_BYTES = 1_000_000
DIST_KINDS = ("uniform", "loguniform", "normal", "choice", "grid")
CONTROLLER_GAIN_SECTIONS = ("controller",)


class SpecError(ValueError):
    """A campaign spec that cannot run; one line per problem."""


@dataclass(frozen=True)
class Distribution:
    """How one config key is drawn. ``grid`` keys are not drawn: runs cycle through the
    Cartesian product of every grid key's values, by run index."""

    key: str
    kind: str
    lo: float | None = None
    hi: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple[Any, ...] = ()

    def draw(self, rng: np.random.Generator) -> Any:
        if self.kind == "uniform":
            return float(rng.uniform(self.lo, self.hi))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.lo), math.log(self.hi))))
        if self.kind == "normal":
            v = float(rng.normal(self.mean, self.std))
            lo = -math.inf if self.lo is None else self.lo
            hi = math.inf if self.hi is None else self.hi
            return min(max(v, lo), hi)
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        raise AssertionError(self.kind)


@dataclass(frozen=True)
class Variant:
    """One controller or gain set, run on every draw."""

    name: str
    sets: Mapping[str, Any]


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign spec."""

    base: Mapping[str, Mapping[str, Any]]
    vary: tuple[Distribution, ...]
    variants: tuple[Variant, ...]
    runs: int
    seed: int
    batch_size: int | None
    """Runs per task; None: sized by the campaign for the engine and the workers."""
    text: str = field(repr=False, default="")

    @property
    def digest(self) -> str:
        """Identifies what the spec computes (runs excluded: --runs may extend it)."""
        body = repr((sorted((s, sorted(k.items())) for s, k in self.base.items()),
                     self.vary, self.variants, self.seed))
        return hashlib.sha256(body.encode()).hexdigest()[:16]

    @property
    def grid(self) -> list[tuple[Any, ...]]:
        keys = [d for d in self.vary if d.kind == "grid"]
        return list(itertools.product(*(d.values for d in keys))) if keys else [()]

    def draw(self, run: int) -> tuple[int, dict[str, Any]]:
        """The noise seed and the drawn values of run ``run``."""
        ss = np.random.SeedSequence(self.seed, spawn_key=(run,))
        seed = int(ss.generate_state(1, np.uint32)[0]) & 0x7FFFFFFF
        rng = np.random.default_rng(ss)
        values: dict[str, Any] = {}
        grid_keys = [d for d in self.vary if d.kind == "grid"]
        if grid_keys:
            point = self.grid[run % len(self.grid)]
            values.update({d.key: v for d, v in zip(grid_keys, point, strict=True)})
        for d in self.vary:
            if d.kind != "grid":
                values[d.key] = d.draw(rng)
        return seed, values

    def config(self, run: int, variant: str) -> config.Config:
        """The full validated config of one run of one variant."""
        var = next((v for v in self.variants if v.name == variant), None)
        if var is None:
            raise SpecError(f"no variant {variant!r}; the spec has "
                            + ", ".join(v.name for v in self.variants))
        seed, values = self.draw(run)
        try:
            return config.replace(config.load(base=self.base),
                                  {**var.sets, **values, "sim.seed": seed}, "campaign")
        except config.ConfigError as e:
            raise SpecError(f"run {run} ({variant}): {e.problems[0]}") from None

    def items(self) -> list[tuple[int, str]]:
        """Every (run, variant) pair, in a fixed order."""
        return [(r, v.name) for r in range(self.runs) for v in self.variants]

    def with_runs(self, runs: int) -> CampaignSpec:
        _check_runs(runs)
        return CampaignSpec(self.base, self.vary, self.variants, runs, self.seed,
                            self.batch_size, self.text)


def _check_runs(runs: Any) -> int:
    if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= MAX_RUNS:
        raise SpecError(f"campaign.runs: got {runs!r}; allowed: a whole number in "
                        f"[1, {MAX_RUNS}]")
    return runs


def _schema_key(name: Any, where: str) -> config.Key:
    if not isinstance(name, str) or "." not in name:
        raise SpecError(f"{where}: {name!r} is not a section.key name")
    section, key = name.split(".", 1)
    spec = config.SCHEMA.get(section, {}).get(key)
    if spec is None:
        raise SpecError(f"{where}: unknown key {name}")
    return spec


def _number(body: Mapping[str, Any], field_name: str, where: str,
            required: bool = True) -> float | None:
    v = body.get(field_name)
    if v is None and not required:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SpecError(f"{where}.{field_name}: got {v!r}; allowed: a finite number")
    return float(v)


def _check_value(key: str, value: Any, where: str) -> None:
    section, name = key.split(".", 1)
    try:
        config.load(base={section: {name: value}})
    except config.ConfigError as e:
        raise SpecError(f"{where}: {e.problems[0]}") from None


def _distribution(key: str, body: Any) -> Distribution:
    where = f"vary.{key!r}"
    spec = _schema_key(key, where)
    if not isinstance(body, Mapping):
        raise SpecError(f"{where}: must be a table such as "
                        "{ dist = \"uniform\", lo = 1, hi = 2 }")
    kind = body.get("dist")
    if kind not in DIST_KINDS:
        raise SpecError(f"{where}.dist: got {kind!r}; allowed: " + ", ".join(DIST_KINDS))
    known = {"uniform": {"lo", "hi"}, "loguniform": {"lo", "hi"},
             "normal": {"mean", "std", "lo", "hi"}, "choice": {"values"},
             "grid": {"values"}}[kind] | {"dist"}
    extra = sorted(set(body) - known)
    if extra:
        raise SpecError(f"{where}: unknown field {extra[0]!r} for dist {kind!r}; allowed: "
                        + ", ".join(sorted(known)))
    numeric = isinstance(spec.default, int | float) and not isinstance(spec.default, bool)
    if kind in ("choice", "grid"):
        values = body.get("values")
        if not isinstance(values, list) or not values or len(values) > 10_000:
            raise SpecError(f"{where}.values: must be a non-empty list (at most 10000)")
        for v in values:
            _check_value(key, v, where)
        return Distribution(key, kind, values=tuple(values))
    if not numeric or isinstance(spec.default, int):
        raise SpecError(f"{where}: dist {kind!r} needs a real-valued key; {key} is "
                        f"{spec.allowed()} (use choice or grid)")
    if kind == "normal":
        mean, std = _number(body, "mean", where), _number(body, "std", where)
        lo, hi = _number(body, "lo", where, False), _number(body, "hi", where, False)
        if std is None or std <= 0:
            raise SpecError(f"{where}.std: got {std!r}; allowed: a number > 0")
        lo = spec.lo if lo is None else lo
        hi = spec.hi if hi is None else hi
        if lo is None or hi is None:
            raise SpecError(f"{where}: a normal over {key} needs clip bounds lo and hi")
    else:
        lo, hi = _number(body, "lo", where), _number(body, "hi", where)
        mean = std = None
    assert lo is not None and hi is not None
    if not lo < hi:
        raise SpecError(f"{where}: empty range [{lo:g}, {hi:g}]")
    if kind == "loguniform" and lo <= 0:
        raise SpecError(f"{where}: loguniform needs lo > 0, got {lo:g}")
    if (spec.lo is not None and lo < spec.lo) or (spec.hi is not None and hi > spec.hi):
        raise SpecError(f"{where}: range [{lo:g}, {hi:g}] leaves the key's allowed range: "
                        f"{spec.allowed()}")
    return Distribution(key, kind, lo, hi, mean, std)


def _variants(camp: Mapping[str, Any], data: Mapping[str, Any]) -> tuple[Variant, ...]:
    out: list[Variant] = []
    for ctl in camp.get("controllers", []):
        if ctl not in config.SCHEMA["controller"]["type"].choices:
            raise SpecError(f"campaign.controllers: got {ctl!r}; allowed: "
                            + ", ".join(config.SCHEMA["controller"]["type"].choices))
        out.append(Variant(ctl.upper(), {"controller.type": ctl}))
    raw = data.get("variant", [])
    if not isinstance(raw, list):
        raise SpecError("variant: must be an array of tables ([[variant]])")
    for i, body in enumerate(raw):
        where = f"variant[{i}]"
        if not isinstance(body, Mapping) or not isinstance(body.get("name"), str) \
                or not body["name"].strip() or len(body["name"]) > 64:
            raise SpecError(f"{where}: needs a name (a string of 1 to 64 characters)")
        sets = body.get("set", {})
        if not isinstance(sets, Mapping):
            raise SpecError(f"{where}.set: must be a table of \"section.key\" = value")
        extra = sorted(set(body) - {"name", "set"})
        if extra:
            raise SpecError(f"{where}: unknown field {extra[0]!r}; allowed: name, set")
        for key, value in sets.items():
            _schema_key(key, f"{where}.set")
            _check_value(key, value, f"{where}.set")
        out.append(Variant(body["name"], dict(sets)))
    if not out:
        out.append(Variant("SMC", {"controller.type": "smc"}))
    names = [v.name for v in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise SpecError(f"variant name {dup!r} is used twice")
    return tuple(out)


def parse(text: str, origin: str = "spec", extra_tables: tuple[str, ...] = ()
          ) -> CampaignSpec:
    """Validate a campaign spec from its TOML text; raises SpecError naming the problem.
    ``extra_tables`` are top-level tables another tool reads (tune's [tune])."""
    if len(text.encode("utf-8", "surrogatepass")) > MAX_SPEC_BYTES:
        raise SpecError(f"{origin}: larger than {MAX_SPEC_BYTES} bytes")
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError, ValueError) as e:
        raise SpecError(f"{origin}: not valid TOML: {str(e).splitlines()[0]}") from None
    tables = ("campaign", "base", "vary", "variant", *extra_tables)
    unknown = sorted(set(data) - set(tables))
    if unknown:
        raise SpecError(f"{origin}: unknown table [{unknown[0]}]; allowed: "
                        + ", ".join(tables))
    camp = data.get("campaign", {})
    if not isinstance(camp, Mapping):
        raise SpecError("campaign: must be a table")
    extra = sorted(set(camp) - {"runs", "seed", "controllers", "batch_size"})
    if extra:
        raise SpecError(f"campaign: unknown field {extra[0]!r}; allowed: runs, seed, "
                        "controllers, batch_size")
    runs = _check_runs(camp.get("runs", 100))
    seed = camp.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise SpecError(f"campaign.seed: got {seed!r}; allowed: a whole number >= 0")
    batch = camp.get("batch_size")
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int)
                              or not 1 <= batch <= 10_000):
        raise SpecError(f"campaign.batch_size: got {batch!r}; allowed: 1 to 10000")
    if not isinstance(camp.get("controllers", []), list):
        raise SpecError("campaign.controllers: must be a list such as [\"smc\", \"pid\"]")
    base = data.get("base", {})
    if not isinstance(base, Mapping):
        raise SpecError("base: must be a table of config sections")
    try:
        config.load(base=base)
    except config.ConfigError as e:
        raise SpecError(f"base: {e.problems[0]}") from None
    vary = data.get("vary", {})
    if not isinstance(vary, Mapping):
        raise SpecError("vary: must be a table of \"section.key\" = { dist = ... }")
    dists = tuple(_distribution(k, v) for k, v in vary.items())
    variants = _variants(camp, data)
    varied = {d.key for d in dists}
    for v in variants:
        both = sorted(varied & set(v.sets))
        if both:
            raise SpecError(f"variant {v.name!r} sets {both[0]}, which vary also draws")
    spec = CampaignSpec({s: dict(k) for s, k in base.items()}, dists, variants, runs, seed,
                        batch, text)
    if len(spec.grid) > MAX_RUNS:
        raise SpecError("vary: the grid has more than 10 million points")
    # build one scenario per variant so a spec that cannot run fails before anything starts
    from tmrctl.hil import sim

    for v in variants:
        try:
            sim.build(spec.config(0, v.name))
        except sim.ScenarioError as e:
            raise SpecError(f"variant {v.name!r}: {e}") from None
    return spec


def read_text(path: str | Path) -> str:
    """A spec file's text; refuses what is not a small UTF-8 regular file."""
    p = Path(path)
    try:
        if not p.is_file():
            raise SpecError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
        if p.stat().st_size > MAX_SPEC_BYTES:
            raise SpecError(f"{p}: larger than {MAX_SPEC_BYTES} bytes")
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise SpecError(f"{p}: not UTF-8 text") from None
    except OSError as e:
        raise SpecError(f"{p}: cannot read: {e.strerror}") from None
    return text


def load(path: str | Path) -> CampaignSpec:
    """Read and validate a spec file."""
    return parse(read_text(path), str(path))


EXAMPLE = """\
# A tmrctl campaign: every run draws its values from [vary], on top of [base], and is run
# once for each variant. Run it with: tmrctl campaign this.toml --out runs/campaign
[campaign]
runs = 40                      # draws; each is run once per variant
seed = 2026                    # run K's draw and noise seed come from (seed, K) alone
controllers = ["smc", "pid"]   # variants run side by side on the same draws
# batch_size = 50              # runs per task (default: sized for the engine and workers)

[base]                         # any section and key of `tmrctl config keys`
sim = { trajectory = "figure8", sensing = "rtk" }

[vary]                         # "section.key" = a distribution
"sim.terrain" = { dist = "choice", values = ["asphalt", "lawn", "dry_sand", "wet_clay"] }
"robot.m" = { dist = "uniform", lo = 13.0, hi = 19.6 }          # mass +/- 20 %
"sensors.gnss_noise" = { dist = "loguniform", lo = 0.005, hi = 0.02 }
# other kinds: { dist = "normal", mean = 0.0, std = 0.05, lo = -0.1, hi = 0.1 } (clipped),
# { dist = "grid", values = [200.0, 500.0] } (runs cycle through every grid point)

# A named gain set, run beside the controllers above:
# [[variant]]
# name = "SMC-soft"
# set = { "controller.type" = "smc", "controller.lambda1" = 2.0 }
"""
