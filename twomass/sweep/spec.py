"""The sweep spec file: what a robustness sweep runs, validated like ``--config``.

::

    [sweep]
    name = "delay-robustness"                         # becomes sweeps/<name>/ in the archive
    controllers = ["fo", "hinf"]
    protocols = ["tracking"]                          # and/or "disturbance"
    delay_factors = { start = 0.5, stop = 2.5, num = 41 }   # or a list of factors tau / tau_n
    draws = 50                                        # per grid point; draw 0 is the nominal twin
    seed = 0
    [sweep.uncertainty]                               # on the twin's truth, relative to nominal
    k   = { dist = "normal",  rel_std = 0.05 }
    eta = { dist = "uniform", rel = 0.20 }
    [sweep.verdict]                                   # optional: the stability criterion (docs/design.md)
    window_s = 4.0
    decay_ratio = 0.95
    floor_mm = 0.05
    limit_fraction = 0.01

Every problem (a missing or unknown key, a wrong type, a negative spread, a
zero count, an unknown distribution, ...) raises :class:`~twomass.errors.ConfigError`
with a one-line message naming the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import MAX_SEED, Config, PlantParams, SimParams
from ..config.load import read_toml
from ..design import CONTROLLERS
from ..errors import ConfigError
from ..experiments import PROTOCOLS
from .criterion import VERDICT_VERSION, VerdictCriterion

__all__ = [
    "DISTRIBUTIONS",
    "MAX_DRAWS",
    "MAX_GRID",
    "MAX_POINTS",
    "UNCERTAIN_KEYS",
    "SweepSpec",
    "Uncertainty",
    "VerdictCriterion",
    "load_spec",
    "parse_spec",
]

MAX_DRAWS = 100_000     # Monte Carlo draws per grid point
MAX_GRID = 10_000       # delay factors in the grid
MAX_POINTS = 10_000_000  # runs in one sweep (sanity bound: a typo must not queue a year of work)

DISTRIBUTIONS = {"normal": "rel_std", "uniform": "rel"}
"""Distribution name -> its spread key: ``normal``: ``x (1 + rel_std z)``, ``z ~ N(0, 1)``;
``uniform``: ``x (1 + rel u)``, ``u ~ U(-1, 1)``."""

_PLANT_KEYS = tuple(f.name for f in dataclasses.fields(PlantParams))
_SIM_KEYS = tuple(f.name for f in dataclasses.fields(SimParams) if f.name != "plant")
UNCERTAIN_KEYS = _PLANT_KEYS + _SIM_KEYS
"""Keys of the twin's truth a sweep may draw: every ``[plant]`` key (applied as ``[sim.plant]``) and every
``[sim]`` key; ``u_ss_coeffs`` scales the whole holding-voltage polynomial by one factor."""


@dataclass(frozen=True)
class Uncertainty:
    """A relative spread of one truth parameter: ``dist`` (normal or uniform) and ``spread`` (rel_std or rel) [-]."""

    key: str
    dist: str
    spread: float

    def to_dict(self) -> dict[str, Any]:
        return {"dist": self.dist, DISTRIBUTIONS[self.dist]: self.spread}


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec (see the module docstring)."""

    name: str
    controllers: tuple[str, ...]
    protocols: tuple[str, ...]
    delay_factors: tuple[float, ...]
    draws: int
    seed: int
    uncertainty: tuple[Uncertainty, ...]
    verdict: VerdictCriterion
    source: str = dataclasses.field(default="", compare=False)

    @property
    def n_points(self) -> int:
        return len(self.controllers) * len(self.protocols) * len(self.delay_factors) * self.draws

    def to_dict(self) -> dict[str, Any]:
        """The spec as data (what ``spec.json`` holds and the digest covers)."""
        return {
            "name": self.name,
            "controllers": list(self.controllers),
            "protocols": list(self.protocols),
            "delay_factors": [float(f) for f in self.delay_factors],
            "draws": self.draws,
            "seed": self.seed,
            "uncertainty": {u.key: u.to_dict() for u in self.uncertainty},
            "verdict": self.verdict.to_dict(),
        }

    def digest(self, cfg: Config) -> str:
        """sha256 (16 hex digits) of the spec and of the configuration that shapes its runs."""
        from ..evaluate.metrics import METRICS_VERSION

        blob = json.dumps({"spec": self.to_dict(), "config": cfg.digest(), "metrics": METRICS_VERSION,
                           "verdict": VERDICT_VERSION}, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _err(where: str, problem: str) -> ConfigError:
    return ConfigError(f"sweep spec: '{where}' {problem}")


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(where, f"must be a number, got {v!r}")
    if not math.isfinite(float(v)):
        raise _err(where, f"must be finite, got {v!r}")
    return float(v)


def _integer(v: Any, where: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(where, f"must be an integer, got {v!r}")
    if not lo <= v <= hi:
        raise _err(where, f"must lie in {lo}..{hi}, got {v}")
    return int(v)


def _names(v: Any, where: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    if not isinstance(v, list) or not v:
        raise _err(where, f"must be a non-empty list of {', '.join(allowed)}, got {v!r}")
    out: list[str] = []
    for i, x in enumerate(v):
        if x not in allowed:
            raise _err(f"{where}[{i}]", f"must be one of {', '.join(allowed)}, got {x!r}")
        if x in out:
            raise _err(where, f"lists {x!r} twice")
        out.append(x)
    return tuple(out)


def _check_keys(table: dict[str, Any], where: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    for key in table:
        if key not in required + optional:
            raise ConfigError(f"sweep spec: unknown key '{where}{key}'")
    for key in required:
        if key not in table:
            raise ConfigError(f"sweep spec: missing key '{where}{key}'")


def _delay_factors(v: Any) -> tuple[float, ...]:
    where = "sweep.delay_factors"
    if isinstance(v, dict):
        _check_keys(v, where + ".", ("start", "stop", "num"))
        start, stop = _number(v["start"], where + ".start"), _number(v["stop"], where + ".stop")
        num = _integer(v["num"], where + ".num", 1, MAX_GRID)
        if num > 1 and not start < stop:
            raise _err(where, f"needs start < stop, got start = {start:g}, stop = {stop:g}")
        if num == 1 and start != stop:
            raise _err(where, "with num = 1 needs start = stop")
        import numpy as np

        factors = tuple(float(f) for f in np.linspace(start, stop, num))
    elif isinstance(v, list):
        if not v:
            raise _err(where, "must not be empty")
        if len(v) > MAX_GRID:
            raise _err(where, f"has {len(v)} entries (at most {MAX_GRID})")
        factors = tuple(_number(x, f"{where}[{i}]") for i, x in enumerate(v))
    else:
        raise _err(where, f"must be a list or a table {{ start, stop, num }}, got {v!r}")
    for i, f in enumerate(factors):
        if not f > 0:
            raise _err(f"{where}[{i}]", f"must be > 0, got {f:g}")
    keys = [f"{f:.10g}" for f in factors]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise _err(where, f"lists the delay factor {dup} twice")
    return factors


def _uncertainty(v: Any) -> tuple[Uncertainty, ...]:
    where = "sweep.uncertainty"
    if not isinstance(v, dict):
        raise _err(where, "must be a table")
    out = []
    for key in sorted(v):
        w = f"{where}.{key}"
        if key not in UNCERTAIN_KEYS:
            raise ConfigError(f"sweep spec: unknown key '{w}' (the twin's truth has {', '.join(UNCERTAIN_KEYS)})")
        entry = v[key]
        if not isinstance(entry, dict):
            raise _err(w, f"must be a table {{ dist = \"normal\", rel_std = ... }} or {{ dist = \"uniform\", rel = ... }}, got {entry!r}")
        if "dist" not in entry:
            raise ConfigError(f"sweep spec: missing key '{w}.dist'")
        dist = entry["dist"]
        if dist not in DISTRIBUTIONS:
            raise _err(w + ".dist", f"must be one of {', '.join(DISTRIBUTIONS)}, got {dist!r}")
        spread_key = DISTRIBUTIONS[dist]
        _check_keys(entry, w + ".", ("dist", spread_key))
        spread = _number(entry[spread_key], f"{w}.{spread_key}")
        if spread < 0:
            raise _err(f"{w}.{spread_key}", f"must be >= 0, got {spread:g}")
        out.append(Uncertainty(key=key, dist=dist, spread=spread))
    return tuple(out)


def _verdict(v: Any) -> VerdictCriterion:
    where = "sweep.verdict"
    if not isinstance(v, dict):
        raise _err(where, "must be a table")
    fields = tuple(f.name for f in dataclasses.fields(VerdictCriterion))
    _check_keys(v, where + ".", (), fields)
    kw = {k: _number(x, f"{where}.{k}") for k, x in v.items()}
    crit = VerdictCriterion(**kw)
    if not crit.window_s > 0:
        raise _err(where + ".window_s", f"must be > 0, got {crit.window_s:g}")
    if not crit.decay_ratio > 0:
        raise _err(where + ".decay_ratio", f"must be > 0, got {crit.decay_ratio:g}")
    if not crit.floor_mm >= 0:
        raise _err(where + ".floor_mm", f"must be >= 0, got {crit.floor_mm:g}")
    if not 0 < crit.limit_fraction <= 1:
        raise _err(where + ".limit_fraction", f"must lie in (0, 1], got {crit.limit_fraction:g}")
    return crit


def parse_spec(data: dict[str, Any], source: str = "") -> SweepSpec:
    """Validate the parsed TOML of a spec file.

    Raises
    ------
    ConfigError
        One line naming the offending key.
    """
    from ..archive.ids import check_name
    from ..errors import InputError

    _check_keys(data, "", ("sweep",))
    s = data["sweep"]
    if not isinstance(s, dict):
        raise _err("sweep", "must be a table")
    _check_keys(s, "sweep.", ("name", "controllers", "protocols", "delay_factors", "draws", "seed"), ("uncertainty", "verdict"))
    name = s["name"]
    try:
        check_name("sweep", name)
    except InputError:
        raise _err("sweep.name", f"must be lowercase letters, digits and '-' (at most 40), got {name!r}") from None
    draws = _integer(s["draws"], "sweep.draws", 1, MAX_DRAWS)
    seed = _integer(s["seed"], "sweep.seed", 0, MAX_SEED - draws)  # draw j uses seed + 1 + j
    spec = SweepSpec(
        name=name,
        controllers=_names(s["controllers"], "sweep.controllers", CONTROLLERS),
        protocols=_names(s["protocols"], "sweep.protocols", PROTOCOLS),
        delay_factors=_delay_factors(s["delay_factors"]),
        draws=draws,
        seed=seed,
        uncertainty=_uncertainty(s.get("uncertainty", {})),
        verdict=_verdict(s.get("verdict", {})),
        source=source,
    )
    if spec.n_points > MAX_POINTS:
        raise ConfigError(f"sweep spec: {spec.n_points} runs (controllers x protocols x delay factors x draws) exceed {MAX_POINTS}")
    return spec


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a spec file (TOML).

    Raises
    ------
    ConfigError
        A missing, unreadable or malformed file, or an invalid spec.
    """
    p = Path(path)
    data = read_toml(p, "sweep spec")
    return parse_spec(data, source=str(p))
