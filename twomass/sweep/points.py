"""The sweep's points: a deterministic list, each with a stable key, its own seed and its own truth.

A point is one run: ``(protocol, controller, delay factor, draw)``.  Its key is
``"<protocol>/<controller>/<delay factor to 10 digits>/<draw>"``.

* **Seeds.**  Draw ``j`` uses seed ``seed + 1 + j``: it is repetition ``j + 1``
  of ``twomass run --seed <seed>`` (which gives repetition ``i`` the seed
  ``seed + i``).  So the nominal point of a sweep with ``draws = 1`` is
  exactly ``twomass run <protocol> --controller C --delay F --seed <seed> --reps 1``,
  and every controller and delay factor sees the same noise (and, for the
  disturbance protocol, the same disturbance) at draw ``j``.
* **Truths.**  Draw 0 is the nominal twin.  Draw ``j >= 1`` draws each uncertain
  key from its own generator ``default_rng([seed, j, crc32(key)])``: the draws
  depend on nothing but ``(seed, j, key)`` -- not on batching, worker count or
  the other keys -- and the same draw is the same plant at every grid point and
  for both controllers (common random numbers: the comparison is paired).
"""

from __future__ import annotations

import dataclasses
import hashlib
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import Config, PlantParams, SimParams
from ..errors import ConfigError
from .spec import SweepSpec, Uncertainty

__all__ = ["Batch", "Point", "check_draws", "draw_truth", "make_batches", "missing", "point_key", "sweep_points", "truth_columns", "truth_config"]


def point_key(protocol: str, controller: str, delay_factor: float, draw: int) -> str:
    """The stable key of a point."""
    return f"{protocol}/{controller}/{delay_factor:.10g}/{int(draw)}"


@dataclass(frozen=True)
class Point:
    """One run of a sweep: ``index`` is its place in the spec's order, ``seed`` its noise/disturbance seed."""

    index: int
    protocol: str
    controller: str
    delay_factor: float
    draw: int
    seed: int

    @property
    def key(self) -> str:
        return point_key(self.protocol, self.controller, self.delay_factor, self.draw)


def sweep_points(spec: SweepSpec) -> list[Point]:
    """Every point of ``spec`` in order: protocols x controllers x delay factors x draws."""
    out: list[Point] = []
    for proto in spec.protocols:
        for ctrl in spec.controllers:
            for f in spec.delay_factors:
                for j in range(spec.draws):
                    out.append(Point(len(out), proto, ctrl, float(f), j, spec.seed + 1 + j))
    return out


def truth_columns(spec: SweepSpec) -> list[str]:
    """Column names of the drawn truth values in ``points.parquet``: ``truth_<key>``."""
    return [f"truth_{u.key}" for u in spec.uncertainty]


def _nominal(cfg: Config, key: str) -> float:
    if key == "u_ss_coeffs":
        return 1.0  # a scale of the whole polynomial
    if key in {f.name for f in dataclasses.fields(PlantParams)}:
        return float(getattr(cfg.sim_plant, key))
    return float(getattr(cfg.sim, key))


def _relative(u: Uncertainty, seed: int, draw: int) -> float:
    rng = np.random.default_rng([seed, draw, zlib.crc32(u.key.encode())])
    if u.dist == "normal":
        return float(u.spread * rng.standard_normal())
    return float(u.spread * rng.uniform(-1.0, 1.0))


def draw_truth(spec: SweepSpec, cfg: Config, draw: int) -> dict[str, float]:
    """The truth values of draw ``draw`` for every uncertain key (draw 0: the nominal twin).

    ``u_ss_coeffs`` is reported as the scale of the polynomial [-]; every other key in its unit.
    """
    out = {}
    for u in spec.uncertainty:
        nominal = _nominal(cfg, u.key)
        out[u.key] = nominal if draw == 0 else nominal * (1.0 + _relative(u, spec.seed, draw))
    return out


def _check_value(cls: type, key: str, value: float, where: str, draw: int) -> None:
    f = next(f for f in dataclasses.fields(cls) if f.name == key)
    for check in f.metadata.get("checks", ()):
        problem = check(value)
        if problem:
            raise ConfigError(f"sweep spec: draw {draw} gives {key} = {value:.6g} ('{where}' {problem}); "
                              f"lower the spread in [sweep.uncertainty]")


def truth_config(cfg: Config, truth: Mapping[str, float], draw: int = 0) -> Config:
    """``cfg`` with the twin's truth replaced by ``truth`` (``[plant]`` keys go to ``[sim.plant]``).

    The model side (what the controllers and the plans are built from) is untouched.

    Raises
    ------
    ConfigError
        If a drawn value is outside the key's range (e.g. a spring constant <= 0).
    """
    plant_keys = {f.name for f in dataclasses.fields(PlantParams)}
    plant = dict(cfg.sim.plant)
    sim: dict[str, Any] = {}
    for key, value in truth.items():
        if key in plant_keys:
            _check_value(PlantParams, key, value, f"sim.plant.{key}", draw)
            plant[key] = float(value)
        elif key == "u_ss_coeffs":
            if not value > 0:
                raise ConfigError(f"sweep spec: draw {draw} scales u_ss_coeffs by {value:.6g} (must be > 0); lower the spread")
            sim[key] = tuple(float(value) * c for c in cfg.sim.u_ss_coeffs)
        else:
            _check_value(SimParams, key, value, f"sim.{key}", draw)
            sim[key] = float(value)
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, plant=dict(sorted(plant.items())), **sim))


def check_draws(spec: SweepSpec, cfg: Config) -> None:
    """Draw every truth once and refuse the spec if one is outside its key's range (before anything runs)."""
    for j in range(1, spec.draws if spec.uncertainty else 1):
        truth_config(cfg, draw_truth(spec, cfg, j), j)


@dataclass(frozen=True)
class Batch:
    """One task: points of one ``(protocol, controller)``, grouped by delay factor (each group runs as lanes).

    ``batch_id`` is derived from the keys it holds, so a retried task writes the same chunk.
    """

    protocol: str
    controller: str
    groups: tuple[tuple[float, tuple[Point, ...]], ...]

    @property
    def points(self) -> list[Point]:
        return [p for _, ps in self.groups for p in ps]

    @property
    def batch_id(self) -> str:
        h = hashlib.sha256("\n".join(p.key for p in self.points).encode()).hexdigest()
        return h[:20]

    def __len__(self) -> int:
        return sum(len(ps) for _, ps in self.groups)


def make_batches(points: Iterable[Point], lanes: int, points_per_task: int) -> list[Batch]:
    """Cut ``points`` into tasks of about ``points_per_task`` points.

    Points of one ``(protocol, controller)`` are taken in blocks of ``lanes`` draws; a task holds one
    such block at consecutive delay factors, so each of its delay groups runs as up to ``lanes`` lanes
    and the per-draw work (the twin's discretisation, a disturbance) is shared by its delays.
    """
    if lanes < 1 or points_per_task < 1:
        raise ValueError("lanes and points_per_task must be >= 1")
    by_cell: dict[tuple[str, str, int], dict[float, list[Point]]] = {}
    for p in points:
        cell = by_cell.setdefault((p.protocol, p.controller, p.draw // lanes), {})
        cell.setdefault(p.delay_factor, []).append(p)
    out: list[Batch] = []
    for (proto, ctrl, _block), groups in by_cell.items():
        cur: list[tuple[float, tuple[Point, ...]]] = []
        n = 0
        for f, ps in groups.items():
            if cur and n + len(ps) > points_per_task:
                out.append(Batch(proto, ctrl, tuple(cur)))
                cur, n = [], 0
            cur.append((f, tuple(ps)))
            n += len(ps)
        if cur:
            out.append(Batch(proto, ctrl, tuple(cur)))
    return out


def missing(points: Sequence[Point], done: set[str]) -> list[Point]:
    """The points whose key is not in ``done``."""
    return [p for p in points if p.key not in done]
